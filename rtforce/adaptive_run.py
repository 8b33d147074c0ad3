"""``rtforce simulate --adapt``: the adapter against the offline simulator, windows back to back.

The plant side reads ``[plant]`` (the true spring and its ``k_env_schedule``); the controller
side, the adapter and its re-tuner read only ``[model]`` and what the loop measured. Windows are
chained (each starts where the previous one left plant and controller), the stiffness estimate
carried across them in the controller state. In each window the adapter sees the estimate
:data:`DETECT_AFTER_S` into it (the profile has loaded the spring by then) and, at its end, the
estimate, its uncertainty and the window's fitness (:mod:`rtforce.adaptation`).

The re-tuner is the compiled offline PSO (:func:`rtforce.tune.tune_offline`) over a configuration
whose ``[model] k_env`` is the estimate; inside the tuner, and only there, the simulator's plant is
that belief too (``[plant] k_env`` = the estimate, no schedule). The certifier is the interval gate.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtforce.adaptation import AdaptationSettings, Adapter, window_estimate
from rtforce.core.config import Config
from rtforce.gain_memory import GainMemory
from rtforce.metrics import tracking_metrics_of
from rtforce.simulate import LoopState, SwarmTraces, k_env_samples, simulate_swarm
from rtforce.system import build_system
from rtforce.tune import REPEATED_CANDIDATES, repeated_candidates, tune_offline

__all__ = [
    "DETECT_AFTER_S",
    "AdaptiveRun",
    "adaptation_settings",
    "belief_config",
    "build_adapter",
    "json_ready",
    "run_adaptive",
    "window_record",
]

DETECT_AFTER_S = 0.5  # s into a window at which the adapter first looks at the estimate

Gains = tuple[float, float, float]


@dataclass
class AdaptiveRun:
    """What ``simulate --adapt`` reports: per window, the events, and the whole trace."""

    windows: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    traces: SwarmTraces | None = None
    k_true: np.ndarray | None = None
    memory: GainMemory = field(default_factory=GainMemory)

    def to_json(self) -> dict[str, Any]:
        final = self.windows[-1]["k_estimate"] if self.windows else None
        return {"k_env_estimate": final, "windows": self.windows, "events": json_ready(self.events)}


def json_ready(value: Any) -> Any:
    """JSON-ready: non-finite floats become None."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


def belief_config(config: Config, k_env: float) -> Config:
    """``config`` as the re-tuner sees the world: the spring is ``k_env`` (N/rad), clipped to the
    envelope, for the controller's model and for the tuner's simulated plant alike."""
    lo, hi = config.model.k_env_range
    k = min(max(float(k_env), lo), hi)
    return dataclasses.replace(
        config,
        plant=dataclasses.replace(config.plant, k_env=k, k_env_schedule=()),
        model=dataclasses.replace(config.model, k_env=k),
    )


Candidates = list[tuple[Gains, float]]


def model_based_retuner(config: Config, seed: int | None = None) -> Callable[[float], Candidates]:
    """The re-tuner: the offline PSO at the estimated spring. Its best particles (distinct) are
    re-scored as the loop runs gains, a window after a window of their own (from rest), and
    returned best first by that score (:func:`rtforce.tune.repeated_candidates`): a chained PSO
    score follows another particle's window, so it can favour gains that only do well after
    someone else's."""

    def retune(k_estimate: float) -> Candidates:
        belief = build_system(belief_config(config, k_estimate))
        return repeated_candidates(belief, tune_offline(belief, seed=seed), REPEATED_CANDIDATES)

    return retune


def interval_certifier(config: Config) -> Callable[[Gains, float, float], dict[str, Any]]:
    """The certifier: the interval gate's verdict JSON for gains over [k_lo, k_hi] N/rad."""
    from rtforce.stability.gate import StabilityGate

    gate = StabilityGate(config)
    return lambda gains, k_lo, k_hi: gate.check_interval(*gains, k_lo, k_hi).to_json()


def adaptation_settings(config: Config) -> AdaptationSettings:
    """The adapter's settings from ``[model] k_env_range``, ``[adapt]`` and ``[pso]``."""
    return AdaptationSettings(
        envelope=tuple(config.model.k_env_range),  # type: ignore[arg-type]
        refine_windows=config.adapt.refine_windows,
        refine_spread=config.adapt.refine_spread,
        refine_after_recall=config.adapt.refine_after_recall,
        drift=config.adapt.drift,
        pso=config.pso,
    )


def build_adapter(
    config: Config,
    memory: GainMemory,
    *,
    settings: AdaptationSettings | None = None,
    seed: int | None = None,
) -> tuple[Adapter, list[dict[str, Any]]]:
    """The adapter with the model-based re-tuner and the interval gate, begun at the prior
    ``[model] k_env`` with ``[gains] initial``; and its first events. Its refining swarms
    (``[adapt]``) are seeded from ``seed`` (default ``[pso] seed``)."""
    settings = settings or adaptation_settings(config)
    retune, certify = model_based_retuner(config, seed), interval_certifier(config)
    refine_seed = config.pso.seed if seed is None else seed
    adapter = Adapter(memory, retune, certify, None, settings, seed=refine_seed)
    events = adapter.begin(tuple(config.gains.initial), config.model.k_env)  # type: ignore[arg-type]
    return adapter, events


def adapt_window(
    adapter: Adapter,
    config: Config,
    index: int,
    gains: Gains,
    window: dict[str, np.ndarray],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Tell ``adapter`` what window ``index`` (run with ``gains``) measured: ``window`` holds its
    ``force``, ``reference``, ``mode`` and ``k_estimate`` traces. Returns its record (without
    ``k_true``, which only the plant side knows) and the events. Offline and live loop alike."""
    ts, length = config.loop.ts, config.reference.window
    t_start = index * length
    metrics = tracking_metrics_of(window["force"], window["reference"], window["mode"], ts, config)
    fitness = float(metrics["fitness"][0])
    detect = min(round(DETECT_AFTER_S / ts), len(window["k_estimate"]) - 1)
    events = adapter.observe(t_start + DETECT_AFTER_S, float(window["k_estimate"][detect]))
    k_end, std = window_estimate(window["k_estimate"], window["force"])
    events += adapter.window_finished(t_start + length, k_end, std, fitness)
    record = {
        "t_start": t_start,
        "k_estimate": k_end,
        "k_estimate_std": std,
        "gains": list(gains),
        "fitness": fitness,
        "max_excursion_beyond_band_after_entry": float(metrics["max_excursion_beyond_band_after_entry"][0]),
    }
    return record, events


def window_record(record: dict[str, Any], k_true: float) -> dict[str, Any]:
    """A window's JSON record, with the true stiffness at its start in the documented key order."""
    return json_ready({"t_start": record["t_start"], "k_true": k_true, **record})


def run_adaptive(
    config: Config,
    duration: float,
    *,
    memory: GainMemory | None = None,
    settings: AdaptationSettings | None = None,
    seed: int | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> AdaptiveRun:
    """Run whole windows back to back for ``duration`` s (rounded down, at least one window)."""
    system = build_system(config)
    run = AdaptiveRun(memory=memory if memory is not None else GainMemory())
    adapter, run.events = build_adapter(config, run.memory, settings=settings, seed=seed)
    samples = system.window_samples
    count = max(int(duration / config.reference.window + 1e-9), 1)
    state, pieces = LoopState(), []
    for index in range(count):
        gains = adapter.gains
        traces = simulate_swarm(system, np.array([gains]), chained=state, start_sample=index * samples)
        pieces.append(traces)
        window = {
            "force": traces.force[0],
            "reference": traces.reference,
            "mode": traces.mode[0],
            "k_estimate": traces.k_estimate[0],
        }
        record, events = adapt_window(adapter, config, index, gains, window)
        record = window_record(record, float(k_env_samples(system, 1, index * samples)[0]))
        run.windows.append(record)
        run.events += events
        if progress is not None:
            progress(record)
    run.traces = _joined(pieces)
    run.k_true = k_env_samples(system, run.traces.force.shape[1])
    return run


def _joined(pieces: list[SwarmTraces]) -> SwarmTraces:
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in pieces], axis=-1)

    diverged = np.any([p.diverged for p in pieces], axis=0)
    return SwarmTraces(
        cat("force"), cat("command"), cat("mode"), cat("reference"), diverged, pieces[0].ts, cat("k_estimate")
    )
