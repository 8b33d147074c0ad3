"""Fitness (paper eq. 3-5) and tracking metrics of force traces, vectorized over particles.

All metrics use the force error e = reference - measured force (N), sample by sample.
The same functions score the offline simulator, the HIL runs and the supervisor's windows; the
band excursion is the safety monitor's own measure (:func:`rtforce.safety_monitor.band_excursion_step`),
so a run whose ``max_excursion_beyond_band_after_entry`` exceeds ``[safety] band_excursion`` is one
the live loop stops.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from rtforce.core.config import Config
from rtforce.core.jit import njit
from rtforce.laws import MODE_ADAPTIVE, MODE_BANG_DOWN, MODE_BANG_UP, MODE_SAFE
from rtforce.safety_monitor import excursions_after_entry, max_excursion_after_entry

__all__ = [
    "beyond_band_after_entry",
    "fitness",
    "metrics_to_json",
    "reversals_after_entry",
    "tracking_metrics",
    "tracking_metrics_of",
]

SETTLING_FRACTION = 0.02  # settling band: 2 % of the step size
# a reversal is a move of at least this much against the force's last direction (N): ten times
# the sensor noise of 0.02 N, so that noise alone does not count
REVERSAL_HYSTERESIS = 0.2


class _Traces(Protocol):
    force: np.ndarray
    mode: np.ndarray
    reference: np.ndarray
    diverged: np.ndarray
    ts: float


def fitness(error: np.ndarray, w1: float, w2: float) -> np.ndarray:
    """w1 * ISE + w2 * SD along the last axis; ISE = sum e^2 (eq. 4), SD per eq. (3)."""
    ise = np.sum(error**2, axis=-1)
    mean = np.mean(error, axis=-1)
    sd = np.sqrt(np.maximum(np.mean(error**2, axis=-1) - mean**2, 0.0))
    return w1 * ise + w2 * sd


def _segments(reference: np.ndarray) -> list[tuple[int, int]]:
    starts = np.concatenate(([0], np.flatnonzero(np.diff(reference) != 0.0) + 1))
    ends = np.concatenate((starts[1:], [len(reference)]))
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def beyond_band_after_entry(abs_error: np.ndarray, reference: np.ndarray, band: float) -> np.ndarray:
    """True where |e| is beyond ``band`` (or not finite) after the first in-band sample of its
    reference segment: the band excursions, per row of ``abs_error`` (particles x samples)."""
    return excursions_after_entry(abs_error, reference, band) > 0.0


@njit
def _zigzag(force: np.ndarray, active: np.ndarray, hysteresis: float, out: np.ndarray) -> None:
    """Mark where each row's force turns by >= ``hysteresis`` (N) while ``active``; in place."""
    for p in range(force.shape[0]):
        direction = 0
        extreme = np.nan
        for k in range(force.shape[1]):
            f = force[p, k]
            if not active[p, k] or not np.isfinite(f):
                direction = 0
                extreme = np.nan
                continue
            if not np.isfinite(extreme):
                extreme = f
            elif direction >= 0 and f <= extreme - hysteresis:
                out[p, k] = direction > 0
                direction, extreme = -1, f
            elif direction <= 0 and f >= extreme + hysteresis:
                out[p, k] = direction < 0
                direction, extreme = 1, f
            elif (direction > 0 and f > extreme) or (direction < 0 and f < extreme):
                extreme = f


def reversals_after_entry(
    force: np.ndarray, reference: np.ndarray, band: float, hysteresis: float = REVERSAL_HYSTERESIS
) -> np.ndarray:
    """Boolean (particles, samples): the force reverses direction on a plateau after entering the
    band (a turn of at least ``hysteresis`` N against the last direction; each plateau alone)."""
    force = np.atleast_2d(force)
    abs_error = np.abs(reference[None, :] - force)
    active = np.zeros(force.shape, dtype=np.bool_)
    for start, end in _segments(reference):
        active[:, start:end] = np.maximum.accumulate(abs_error[:, start:end] <= band, axis=1)
    marks = np.zeros(force.shape, dtype=np.bool_)
    _zigzag(np.ascontiguousarray(force, dtype=np.float64), active, hysteresis, marks)
    return marks


def _mode_switches(mode: np.ndarray) -> np.ndarray:
    """Changes between the adaptive law and bang-bang (safe cycles are skipped over)."""
    switches = np.zeros(mode.shape[0], dtype=np.int64)
    for p in range(mode.shape[0]):
        row = mode[p][(mode[p] >= MODE_ADAPTIVE) & (mode[p] < MODE_SAFE)]
        switches[p] = np.count_nonzero(np.diff(row != MODE_ADAPTIVE))
    return switches


def _step_response(force: np.ndarray, reference: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Overshoot (%) over all steps, and settling time (s) of the largest step."""
    segments = _segments(reference)
    overshoot = np.zeros(force.shape[0])
    settling = np.full(force.shape[0], np.nan)
    largest = 0.0
    for start, end in segments[1:] if len(segments) > 1 else []:
        step = reference[start] - reference[start - 1]
        seg = force[:, start:end]
        signed = np.where(np.isfinite(seg), (seg - reference[start]) * np.sign(step), np.inf)
        overshoot = np.maximum(overshoot, np.max(signed, axis=1) / abs(step) * 100.0)
        if abs(step) > largest:
            largest = abs(step)
            outside = np.abs(seg - reference[start]) > SETTLING_FRACTION * abs(step)
            outside |= ~np.isfinite(seg)
            last_out = np.where(outside.any(axis=1), seg.shape[1] - np.argmax(outside[:, ::-1], axis=1), 0)
            settling = np.where(last_out < seg.shape[1], last_out * ts, np.nan)
    return overshoot, settling


def tracking_metrics_of(
    force: np.ndarray,
    reference: np.ndarray,
    mode: np.ndarray,
    ts: float,
    config: Config,
    diverged: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Metrics per row of ``force`` (particles x samples) against one ``reference`` trace."""
    force = np.atleast_2d(force)
    mode = np.atleast_2d(mode)
    if diverged is None:
        diverged = ~np.all(np.isfinite(force), axis=1)
    error = reference[None, :] - force
    finite_error = np.where(np.isfinite(error), error, 0.0)
    band = config.hybrid.band
    abs_error = np.abs(error)
    w1, w2 = config.fitness.w1, config.fitness.w2
    ise = np.sum(finite_error**2, axis=1)
    sd = np.sqrt(np.maximum(np.mean(finite_error**2, axis=1) - np.mean(finite_error, axis=1) ** 2, 0.0))
    score = np.where(diverged, config.fitness.penalty, fitness(finite_error, w1, w2))
    overshoot, settling = _step_response(force, reference, ts)
    bang = (mode == MODE_BANG_UP) | (mode == MODE_BANG_DOWN)
    return {
        "ise": ise,
        "sd": sd,
        "fitness": score,
        "max_abs_error": np.max(np.where(np.isfinite(abs_error), abs_error, np.inf), axis=1),
        "max_excursion_beyond_band_after_entry": max_excursion_after_entry(abs_error, reference, band),
        "time_outside_band_s": np.sum(~(abs_error <= band), axis=1) * ts,
        "overshoot_pct": overshoot,
        "settling_time_s": settling,
        "final_error": error[:, -1],
        "bang_bang_fraction": np.mean(bang, axis=1),
        "mode_switches": _mode_switches(mode),
        "force_reversals_after_entry": np.sum(reversals_after_entry(force, reference, band), axis=1),
        "samples": np.full(force.shape[0], force.shape[1]),
        "stable": ~diverged,
    }


def tracking_metrics(traces: _Traces, config: Config) -> dict[str, np.ndarray]:
    """Metrics of simulated (or recorded) traces."""
    return tracking_metrics_of(
        traces.force, traces.reference, traces.mode, traces.ts, config, traces.diverged
    )


def metrics_to_json(metrics: dict[str, Any]) -> dict[str, Any]:
    """One particle's metrics as plain JSON values: NaN and infinity become null."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        if isinstance(value, np.bool_ | bool):
            out[key] = bool(value)
        elif isinstance(value, np.integer | int):
            out[key] = int(value)
        else:
            number = float(value)
            out[key] = number if math.isfinite(number) else None
    return out
