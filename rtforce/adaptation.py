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

After a re-tune (and, with ``refine_after_recall``, a recall), once the new gains have run one
window (their measured fitness is the incumbent's), the online PSO refines them on the loop for
``refine_windows`` windows: a small swarm in a box around the new gains, one particle per window,
each certified over the running gains' interval before it reaches the loop (the hybrid layer
holding the band while it runs):

- ``refine_started``: the swarm, its box and the incumbent's measured fitness;
- ``refine_trial``: a certified particle runs the next window (``refused``: particles tried before
  it whose certificate was refused); ``refine_refused``: none of this boundary's tries was
  certified, the incumbent runs the window;
- ``refined``: the particle's measured window beat the incumbent's: it is the incumbent now, and
  remembered; ``refine_kept``: it did not, the incumbent stays;
- ``refine_finished``: the windows are spent (``reason: done``) or the environment changed
  (``reason: change_detected``); the incumbent runs the next window.

Gains reach the loop only with a certificate for an interval that contains the estimate that
chose them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtforce.core.config import PsoConfig
from rtforce.gain_memory import GainMemory, MemoryEntry
from rtforce.pso import ParticleSwarm, bounds_of

__all__ = [
    "AdaptationSettings",
    "Adapter",
    "Certifier",
    "Refinement",
    "Retuner",
    "refinement_box",
    "window_estimate",
]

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
    refine_windows: int = 0  # windows of online PSO after a re-tune ([adapt] refine_windows; 0: off)
    refine_spread: float = 0.25  # the refining swarm's box: re-tuned gains x (1 -/+ this), in bounds
    refine_after_recall: bool = False  # refine recalled gains too ([adapt] refine_after_recall)
    refine_particles: int = 4  # the refining swarm's size (at most refine_windows, at least 2)
    refine_tries: int = 2  # certificates per window boundary before the incumbent runs the window
    pso: PsoConfig = field(default_factory=PsoConfig)  # the gains' bounds and the swarm's coefficients


@dataclass
class Refinement:
    """The online PSO around the incumbent: one particle per window, scored by what the loop measured."""

    swarm: ParticleSwarm
    windows_left: int
    positions: np.ndarray  # this iteration's particles
    scores: np.ndarray  # their measured fitness (inf: refused or not run)
    index: int = 0  # the next particle of ``positions`` to try
    trial: MemoryEntry | None = None  # the certified particle in the loop this window

    def next_position(self) -> Gains | None:
        """The next particle to try (the swarm moves on once an iteration's are used), or None."""
        if self.index >= len(self.positions):
            self.swarm.tell(self.scores)
            if self.swarm.done:
                return None
            self.positions, self.index = self.swarm.ask(), 0
            self.scores = np.full(len(self.positions), np.inf)
        self.index += 1
        return tuple(float(v) for v in self.positions[self.index - 1])  # type: ignore[return-value]

    def score(self, fitness: float) -> None:
        """The measured fitness of the particle last tried (NaN counts as the worst)."""
        self.scores[self.index - 1] = fitness if math.isfinite(fitness) else math.inf


def refinement_box(gains: Gains, spread: float, bounds: np.ndarray) -> np.ndarray:
    """Rows (low, high): each gain x (1 -/+ ``spread``), clipped to ``bounds`` (rows low, high);
    ``spread`` > 0 and gains inside ``bounds`` give low < high."""
    centre = np.asarray(gains, dtype=float)
    low = np.maximum(centre * (1.0 - spread), bounds[:, 0])
    high = np.minimum(centre * (1.0 + spread), bounds[:, 1])
    return np.column_stack([low, high])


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
    seed: int = 0  # the refining swarms' seeds: seed, seed + 1, ... in the order they start
    refinement: Refinement | None = None
    refine_next: bool = False  # a re-tune's gains are applied: refine after their first window
    refinements: int = 0  # refining swarms started so far (the next one's seed offset)

    @property
    def gains(self) -> Gains:
        """The gains in the loop now (after :meth:`begin`): a refining particle's, else the incumbent's."""
        if self.running is None:
            raise RuntimeError("the adapter has not begun")
        if self.refinement is not None and self.refinement.trial is not None:
            return self.refinement.trial.gains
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
        trial = self.refinement is not None and self.refinement.trial is not None
        if self.running is not None and self.pending is None and trial:
            events += self._score_trial(t_end, fitness)
        elif self.running is not None and self.pending is None and math.isfinite(fitness):
            events += self._check_drift(t_end, k_estimate, k_std, fitness)
        if self.pending is not None:
            events.append(self._apply(t_end))
        elif self.refine_next or self.refinement is not None:
            events += self._refine_step(t_end)
        return events

    def _refine_step(self, t: float) -> list[dict[str, Any]]:
        """At a window boundary: start the refining swarm, or put its next certified particle in
        the loop, or finish it."""
        events = [self._start_refinement(t)] if self.refine_next else []
        refinement = self.refinement
        assert refinement is not None and self.running is not None
        if refinement.windows_left <= 0:
            return [*events, self._finish_refinement(t, "done")]
        for tried in range(self.settings.refine_tries):
            gains = refinement.next_position()
            if gains is None:
                return [*events, self._finish_refinement(t, "done")]
            verdict = self.certify(gains, self.running.k_lo, self.running.k_hi)
            if verdict.get("accepted") is True:
                trial = MemoryEntry.from_verdict(verdict, self.running.k_tuned, math.nan, source="refined")
                refinement.trial = trial
                return [*events, {"t": t, "kind": "refine_trial", "refused": tried, **_entry_fields(trial)}]
        refinement.windows_left -= 1  # the incumbent runs this window
        return [*events, {"t": t, "kind": "refine_refused", "tried": self.settings.refine_tries}]

    def _start_refinement(self, t: float) -> dict[str, Any]:
        assert self.running is not None
        settings, windows = self.settings, self.settings.refine_windows
        box = refinement_box(self.running.gains, settings.refine_spread, bounds_of(settings.pso))
        particles = max(2, min(settings.refine_particles, windows))
        # enough iterations for every window even if each boundary's tries are refused
        pso = dataclasses.replace(
            settings.pso, particles=particles, iterations=-(-windows * settings.refine_tries // particles)
        )
        swarm = ParticleSwarm(box, pso, seed=self.seed + self.refinements)
        self.refinements += 1
        self.refine_next = False
        self.refinement = Refinement(swarm, windows, swarm.ask(), np.full(particles, np.inf))
        return {
            "t": t,
            "kind": "refine_started",
            "gains": list(self.running.gains),
            "fitness": self.best_fitness.get(self.running.k_tuned, math.nan),
            "windows": windows,
            "particles": particles,
            "box": box.tolist(),
        }

    def _score_trial(self, t: float, fitness: float) -> list[dict[str, Any]]:
        """The refining particle's window is over: adopt it if it beat the incumbent's best window."""
        refinement, running = self.refinement, self.running
        assert refinement is not None and refinement.trial is not None and running is not None
        trial, refinement.trial = refinement.trial, None
        refinement.windows_left -= 1
        refinement.score(fitness)
        incumbent = self.best_fitness.get(running.k_tuned, math.inf)
        fields = {"fitness": fitness, "incumbent_fitness": incumbent}
        if not (math.isfinite(fitness) and fitness < incumbent):
            return [{"t": t, "kind": "refine_kept", **_entry_fields(trial), **fields}]
        self.running = dataclasses.replace(trial, fitness=fitness)
        self.memory.remember(self.running)
        self.best_fitness[running.k_tuned] = fitness
        return [{"t": t, "kind": "refined", **_entry_fields(self.running), **fields}]

    def _finish_refinement(self, t: float, reason: str) -> dict[str, Any]:
        assert self.running is not None
        self.refinement, self.refine_next = None, False
        return {
            "t": t,
            "kind": "refine_finished",
            "reason": reason,
            "gains": list(self.running.gains),
            "interval": [self.running.k_lo, self.running.k_hi],
            "fitness": self.best_fitness.get(self.running.k_tuned, math.nan),
        }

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

    def entry_around(self, gains: Gains, k: float, source: str) -> MemoryEntry | None:
        """``gains`` certified over the widest interval tried around ``k`` (N/rad), as a memory
        entry (not remembered); None when every interval is refused."""
        verdict = self._certified_around(gains, k, math.nan)
        return None if verdict is None else MemoryEntry.from_verdict(verdict, k, math.inf, source=source)

    def retune_for(self, t: float, k: float, k_std: float = math.nan) -> list[dict[str, Any]]:
        """Re-tune for the estimate ``k`` (N/rad) without recalling: the events (``retuned`` or
        ``retune_refused``); certified gains go into :attr:`pending` and the memory."""
        return self._resolve(t, k, k_std, recall=False)

    def _resolve(self, t: float, k: float, k_std: float, *, recall: bool) -> list[dict[str, Any]]:
        """Recall or re-tune for the estimate ``k``; sets :attr:`pending` when gains were found.
        A refinement under way stops (its environment is gone)."""
        events = [self._finish_refinement(t, "change_detected")] if self.refinement is not None else []
        self.refine_next = False
        entry = self.memory.recall(k) if recall else None
        if entry is not None:
            self.pending = entry
            self.refine_next = self.settings.refine_after_recall and self.settings.refine_windows > 0
            return [*events, {"t": t, "kind": "recalled", "k_estimate": k, **_entry_fields(entry)}]
        candidates = list(self.retune(k))
        for gains, fitness in candidates[: self.settings.candidates]:
            verdict = self._certified_around(gains, k, k_std)
            if verdict is not None:
                entry = MemoryEntry.from_verdict(verdict, k, fitness, source="adaptation")
                self.memory.remember(entry)
                self.pending = entry
                self.refine_next = self.settings.refine_windows > 0
                return [*events, {"t": t, "kind": "retuned", "k_estimate": k, **_entry_fields(entry)}]
        return [*events, {"t": t, "kind": "retune_refused", "k_estimate": k, "candidates": len(candidates)}]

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
