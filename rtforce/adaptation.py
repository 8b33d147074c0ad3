"""Re-adaptation: when the environment changes, find certified gains for it (pure, no I/O).

An :class:`Adapter` is told what each evaluation window measured: the stiffness estimate early in
the window (:meth:`Adapter.observe`, as soon as the force has loaded the spring) and, when the
window ends, the estimate, its standard deviation and the window's fitness
(:meth:`Adapter.window_finished`). It answers with events and, at the window boundary, the gains
of the next window:

- ``change_detected``: the estimate left the running gains' certified interval, or their fitness
  drifted more than ``drift`` above the best they scored in that environment;
- ``recalled``: the gain memory holds gains certified over an interval containing the estimate;
- ``retuned``: else the model-based re-tune (the caller's :data:`Retuner`, e.g. the offline PSO
  simulating the estimated spring) found gains and the certifier (:data:`Certifier`) certified
  them over an interval around the estimate (narrowed when refused); they are remembered;
- ``retune_refused``: no candidate could be certified; the running gains stay;
- ``gains_applied``: at the next window boundary the new gains go to the loop.

Gains reach the loop only with a certificate for an interval that contains the estimate that
chose them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtforce.gain_memory import GainMemory, MemoryEntry

__all__ = ["AdaptationSettings", "Adapter", "Certifier", "Retuner", "window_estimate"]

Gains = tuple[float, float, float]
# k_estimate (N/rad) -> candidate gains, best first, each with its model-based fitness
Retuner = Callable[[float], Sequence[tuple[Gains, float]]]
# (gains, k_lo, k_hi) -> the interval verdict's JSON (IntervalVerdict.to_json())
Certifier = Callable[[Gains, float, float], dict[str, Any]]


LOADED_FORCE = 2.0  # N; samples at least this loaded carry the stiffness estimate's spread
SPREAD_SAMPLES = 200  # the last this many loaded samples of a window give the spread


def window_estimate(k_estimate: np.ndarray, force: np.ndarray) -> tuple[float, float]:
    """A finished window's stiffness estimate (its last value, N/rad) and its uncertainty: the
    standard deviation of the estimate over the window's last loaded samples (NaN if too few).
    The same measured traces on the offline simulator and on the live loop give the same figures."""
    k_end = float(k_estimate[-1]) if len(k_estimate) else math.nan
    loaded = np.asarray(k_estimate)[np.abs(np.asarray(force)) >= LOADED_FORCE][-SPREAD_SAMPLES:]
    loaded = loaded[np.isfinite(loaded)]
    std = float(np.std(loaded)) if len(loaded) >= 10 else math.nan
    return k_end, std


@dataclass(frozen=True)
class AdaptationSettings:
    """How the adapter decides (relative widths are shares of the estimate)."""

    interval_width: float = 0.25  # certify [k (1 - w), k (1 + w)], clipped to the envelope
    min_interval_width: float = 0.03  # narrowest try before a candidate is given up
    uncertainty_sigmas: float = 3.0  # the interval is at least this many estimate std wide each side
    drift: float = 0.30  # fitness this share above the entry's best in its environment = drift
    candidates: int = 4  # re-tune candidates tried, best first, before refusing
    envelope: tuple[float, float] = (200.0, 5000.0)  # N/rad ([model] k_env_range)


@dataclass
class Adapter:
    """The running gains, their certificate, the gain memory and what the adapter decided."""

    memory: GainMemory
    retune: Retuner
    certify: Certifier
    running: MemoryEntry | None = None
    settings: AdaptationSettings = field(default_factory=AdaptationSettings)
    pending: MemoryEntry | None = None
    best_fitness: dict[float, float] = field(default_factory=dict)  # k_tuned of an entry -> best

    @property
    def gains(self) -> Gains:
        """The gains in the loop now (after :meth:`begin`)."""
        if self.running is None:
            raise RuntimeError("the adapter has not begun")
        return self.running.gains

    def begin(self, initial: Gains, k_prior: float, t: float = 0.0) -> list[dict[str, Any]]:
        """The first gains, for the prior stiffness ``k_prior`` (N/rad): recalled from memory,
        else ``initial`` certified around it, else re-tuned for it; RuntimeError if none is
        certified."""
        entry = self.memory.recall(k_prior)
        if entry is not None:
            self.pending = entry
            events = [{"t": t, "kind": "recalled", "k_estimate": k_prior, **_entry_fields(entry)}]
        else:
            verdict = self._certified_around(initial, k_prior, math.nan)
            if verdict is not None:
                self.pending = MemoryEntry.from_verdict(verdict, k_prior, math.inf, source="initial")
                self.memory.remember(self.pending)
                events = [{"t": t, "kind": "certified", "k_estimate": k_prior, **_entry_fields(self.pending)}]
            else:
                events = self._resolve(t, k_prior, math.nan, recall=False)
        if self.pending is None:
            raise RuntimeError(f"no gains certified around the prior k_env = {k_prior:g} N/rad")
        return [*events, self._apply(t)]

    def _apply(self, t: float) -> dict[str, Any]:
        assert self.pending is not None
        self.running, self.pending = self.pending, None
        return {
            "t": t,
            "kind": "gains_applied",
            "gains": list(self.running.gains),
            "interval": [self.running.k_lo, self.running.k_hi],
        }

    def observe(self, t: float, k_estimate: float, k_std: float = math.nan) -> list[dict[str, Any]]:
        """The estimate ``k_estimate`` (N/rad) at ``t`` (s): events; new gains wait for the boundary."""
        running = self.running
        if running is None or self.pending is not None or not math.isfinite(k_estimate):
            return []
        if running.covers(k_estimate):
            return []
        event = {
            "t": t,
            "kind": "change_detected",
            "reason": "estimate_outside_interval",
            "k_estimate": k_estimate,
            "interval": [running.k_lo, running.k_hi],
        }
        return [event, *self._resolve(t, k_estimate, k_std, recall=True)]

    def window_finished(
        self, t_end: float, k_estimate: float, k_std: float, fitness: float
    ) -> list[dict[str, Any]]:
        """The window ending at ``t_end`` (s): its end estimate and std (N/rad) and its fitness.
        Returns the events; :attr:`gains` are then the next window's."""
        events = self.observe(t_end, k_estimate, k_std)
        if self.running is not None and self.pending is None and math.isfinite(fitness):
            events += self._check_drift(t_end, k_estimate, k_std, fitness)
        if self.pending is not None:
            events.append(self._apply(t_end))
        return events

    def _check_drift(self, t: float, k_estimate: float, k_std: float, fitness: float) -> list[dict]:
        assert self.running is not None
        key = self.running.k_tuned
        best = self.best_fitness.get(key, math.inf)
        self.best_fitness[key] = min(best, fitness)
        if not (math.isfinite(best) and fitness > (1.0 + self.settings.drift) * best):
            return []
        self.best_fitness.pop(key)  # the environment changed: its best so far no longer applies
        event = {
            "t": t,
            "kind": "change_detected",
            "reason": "fitness_drift",
            "fitness": fitness,
            "best_fitness": best,
            "k_estimate": k_estimate,
        }
        return [event, *self._resolve(t, k_estimate, k_std, recall=False)]

    def _resolve(self, t: float, k: float, k_std: float, *, recall: bool) -> list[dict[str, Any]]:
        """Recall or re-tune for the estimate ``k``; sets :attr:`pending` when gains were found."""
        entry = self.memory.recall(k) if recall else None
        if entry is not None:
            self.pending = entry
            return [{"t": t, "kind": "recalled", "k_estimate": k, **_entry_fields(entry)}]
        candidates = list(self.retune(k))
        for gains, fitness in candidates[: self.settings.candidates]:
            verdict = self._certified_around(gains, k, k_std)
            if verdict is not None:
                entry = MemoryEntry.from_verdict(verdict, k, fitness, source="adaptation")
                self.memory.remember(entry)
                self.pending = entry
                return [{"t": t, "kind": "retuned", "k_estimate": k, **_entry_fields(entry)}]
        return [{"t": t, "kind": "retune_refused", "k_estimate": k, "candidates": len(candidates)}]

    def _certified_around(self, gains: Gains, k: float, k_std: float) -> dict[str, Any] | None:
        """The accepted verdict over the widest interval tried around ``k``, or None."""
        lo_env, hi_env = self.settings.envelope
        spread = self.settings.uncertainty_sigmas * k_std / k if math.isfinite(k_std) and k > 0 else 0.0
        width = max(self.settings.interval_width, spread)
        while width >= self.settings.min_interval_width:
            lo, hi = max(k * (1.0 - width), lo_env), min(k * (1.0 + width), hi_env)
            if lo <= k <= hi and lo < hi:
                verdict = self.certify(gains, lo, hi)
                if verdict.get("accepted") is True and verdict["k_lo"] <= k <= verdict["k_hi"]:
                    return verdict
            width /= 2.0
        return None


def _entry_fields(entry: MemoryEntry) -> dict[str, Any]:
    return {
        "gains": list(entry.gains),
        "interval": [entry.k_lo, entry.k_hi],
        "k_tuned": entry.k_tuned,
        "fitness": entry.fitness,
        "p_digest": entry.certificate.get("p_digest"),
    }
