"""Offline tuning: the paper's PSO over (M, K, B), each iteration's swarm simulated in one batch."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtforce.metrics import tracking_metrics
from rtforce.pso import ParticleSwarm, bounds_of
from rtforce.simulate import LoopState, simulate_swarm, swarm_fitness
from rtforce.system import ControlSystem

__all__ = [
    "REPEATED_CANDIDATES",
    "REPEATED_NOTE",
    "Certify",
    "Screen",
    "TuneResult",
    "certificate_source",
    "distinct_best",
    "fitness_note",
    "repeated_candidates",
    "repeated_fitness",
    "score_repeated",
    "tune_offline",
]

Gains = tuple[float, float, float]

# A screen takes the swarm's positions (particles x 3) and returns which may be applied; the
# stability gate is one. A screened-out particle is scored with the configured penalty.
Screen = Callable[[np.ndarray], np.ndarray]
# A certify takes one gain set (M, K, B) and returns the gate's verdict (with ``accepted`` and
# ``to_json()``, and ``certificate_source`` where it has one): solved only for the gains
# tune_offline is about to return, or read back from the certificate store and re-checked.
Certify = Callable[[tuple[float, float, float]], Any]
Progress = Callable[[int, int, float], None]


_FITNESS_NOTES = {
    "chained": (
        "windows chained: each window after the first starts where the previous particle's left the "
        "loop, as in the paper's online learning, so best_fitness scores the best gains after another "
        "particle's window; rtforce simulate starts from rest and can score the same gains differently"
    ),
    "from_rest": (
        "windows from rest: each particle's window starts from rest, as rtforce simulate does, so "
        "best_fitness is what rtforce simulate reports for the same gains and configuration"
    ),
}


def fitness_note(evaluation: str) -> str:
    """Why a tuned fitness does (chained) or does not (from_rest) differ from ``simulate``'s."""
    return _FITNESS_NOTES[evaluation]


REPEATED_CANDIDATES = 8  # the swarm's best distinct particles re-scored window after window
REPEATED_NOTE = (
    "repeated_fitness: the best gains run window after window of their own, as a loop runs fixed "
    "gains (the second of two windows from rest); best_repeated: the best of the swarm's best "
    "distinct particles scored that way, the fitness a loop running those gains reproduces"
)


@dataclass
class TuneResult:
    best: tuple[float, float, float]
    best_fitness: float
    history: list[float]
    evaluations: int
    rejected: int
    wall_s: float
    positions: list[np.ndarray] = field(default_factory=list, repr=False)
    fitness: list[np.ndarray] = field(default_factory=list, repr=False)
    evaluation: str = "chained"  # [pso] evaluation: "chained" or "from_rest"
    certificate: dict | None = None  # the verdict that certified ``best`` (None: not certified)
    # where its matrices came from: "solved" now, or "stored, re-verified" (rtforce.stability.store)
    certificate_source: str | None = None
    certified_rank: int = 0  # 0: the swarm's best was certified; n: the n-th runner-up was
    repeated_fitness: float | None = None  # ``best`` window after window of its own (score_repeated)
    best_repeated: dict | None = None  # the best distinct particle by that score (score_repeated)

    def to_json(self) -> dict:
        mass, spring, damper = self.best
        return {
            "best": {"mass": mass, "spring": spring, "damper": damper},
            "best_fitness": self.best_fitness,
            "evaluation": self.evaluation,
            "fitness_note": fitness_note(self.evaluation),
            "history": self.history,
            "evaluations": self.evaluations,
            "rejected": self.rejected,
            "wall_s": self.wall_s,
            "certificate": self.certificate,
            "certificate_source": self.certificate_source,
            "certified_rank": self.certified_rank,
            "repeated_fitness": self.repeated_fitness,
            "best_repeated": self.best_repeated,
            "repeated_note": REPEATED_NOTE,
        }


def tune_offline(
    system: ControlSystem,
    *,
    seed: int | None = None,
    screen: Screen | None = None,
    progress: Progress | None = None,
    certify: Certify | None = None,
    max_certificates: int = 64,
) -> TuneResult:
    """Run the whole PSO offline; ``progress(iteration, iterations, best_fitness)`` per iteration.

    With ``[pso] evaluation = "chained"`` (default) the windows run back to back from the state
    the previous one left, exactly as an online learning period without settling; a screened-out
    particle takes no window. With ``"from_rest"`` each particle's window starts from rest
    (online, the supervisor lets the loop settle under the incumbent gains first), as ``simulate``.

    With ``certify``, the result is the best-scoring evaluated particle whose certificate is
    accepted: the swarm's best first, then the runners-up in order of fitness (at most
    ``max_certificates`` solves); when none is, ``best`` is the swarm's best and ``certificate`` None.
    """
    pso_config = system.config.pso
    swarm = ParticleSwarm(bounds_of(pso_config), pso_config, seed=seed)
    start = time.perf_counter()
    result = TuneResult((0.0, 0.0, 0.0), np.inf, [], 0, 0, 0.0, evaluation=pso_config.evaluation)
    online = LoopState() if pso_config.evaluation == "chained" else None
    windows = 0
    while not swarm.done:
        positions = swarm.ask()
        allowed = np.ones(len(positions), dtype=bool) if screen is None else np.asarray(screen(positions))
        scores = np.full(len(positions), system.config.fitness.penalty)
        if allowed.any():
            first = windows * system.window_samples
            scores[allowed] = swarm_fitness(system, positions[allowed], chained=online, start_sample=first)
            windows += int(np.count_nonzero(allowed))
        swarm.tell(scores)
        result.evaluations += len(positions)
        result.rejected += int(np.count_nonzero(~allowed))
        result.positions.append(positions)
        result.fitness.append(scores)
        if progress is not None:
            progress(swarm.iteration, pso_config.iterations, swarm.best_fitness)
    result.best = tuple(float(v) for v in swarm.best_position)
    result.best_fitness = float(swarm.best_fitness)
    if certify is not None:
        _certify_best(result, certify, max_certificates, system.config.fitness.penalty)
    result.history = [float(h) for h in swarm.history]
    result.wall_s = time.perf_counter() - start
    return result


def _certify_best(result: TuneResult, certify: Certify, limit: int, penalty: float) -> None:
    """Replace ``result.best`` by the best-scoring evaluated particle that ``certify`` accepts."""
    positions = np.concatenate(result.positions)
    scores = np.concatenate(result.fitness)
    order = np.argsort(scores, kind="stable")  # ties: the first evaluated first
    tried: set[tuple[float, float, float]] = set()
    for index in order:
        if not scores[index] < penalty or len(tried) >= limit:
            return
        gains = tuple(float(v) for v in positions[index])
        if gains in tried:
            continue
        tried.add(gains)
        verdict = certify(gains)
        if verdict.accepted:
            result.best, result.best_fitness = gains, float(scores[index])
            result.certificate = verdict.to_json()
            result.certificate_source = certificate_source(verdict)
            result.certified_rank = len(tried) - 1
            return


def repeated_fitness(system: ControlSystem, gains: Gains) -> float:
    """Fitness of ``gains`` as a loop running them scores: the second of two back-to-back windows
    of their own from rest (the first settles the chain; a chained PSO score instead follows another
    particle's window)."""
    state = LoopState()
    simulate_swarm(system, np.array([gains]), chained=state)
    second = simulate_swarm(system, np.array([gains]), chained=state, start_sample=system.window_samples)
    return float(tracking_metrics(second, system.config)["fitness"][0])


def distinct_best(result: TuneResult, count: int, penalty: float = np.inf) -> list[Gains]:
    """``result.best``, then the evaluated particles best first by their PSO score (below
    ``penalty``), without repeats: at most ``count`` gain sets."""
    positions = np.concatenate(result.positions) if result.positions else np.empty((0, 3))
    scores = np.concatenate(result.fitness) if result.fitness else np.empty(0)
    distinct: list[Gains] = [result.best]
    for index in np.argsort(scores, kind="stable"):
        if len(distinct) >= count or not scores[index] < penalty:
            break
        gains = tuple(float(v) for v in positions[index])
        if gains not in distinct:
            distinct.append(gains)  # type: ignore[arg-type]
    return distinct[:count]


def repeated_candidates(
    system: ControlSystem, result: TuneResult, count: int = REPEATED_CANDIDATES
) -> list[tuple[Gains, float]]:
    """The swarm's ``count`` best distinct particles with their :func:`repeated_fitness`, best first
    by it (ties: the better PSO score first)."""
    penalty = system.config.fitness.penalty
    scored = [(gains, repeated_fitness(system, gains)) for gains in distinct_best(result, count, penalty)]
    return sorted(scored, key=lambda item: item[1])


def score_repeated(
    system: ControlSystem,
    result: TuneResult,
    certify: Certify | None = None,
    count: int = REPEATED_CANDIDATES,
) -> None:
    """Set ``result.repeated_fitness`` (``result.best`` scored as a loop runs it) and
    ``result.best_repeated``: of the swarm's ``count`` best distinct particles, the best by that
    score (with ``certify``: the best whose certificate is accepted; None if none is)."""
    candidates = repeated_candidates(system, result, count)
    result.repeated_fitness = next(fitness for gains, fitness in candidates if gains == result.best)
    for gains, fitness in candidates:
        verdict = None if certify is None else certify(gains)
        if verdict is not None and not verdict.accepted:
            continue
        mass, spring, damper = gains
        result.best_repeated = {
            "mass": mass,
            "spring": spring,
            "damper": damper,
            "repeated_fitness": fitness,
            "certificate": None if verdict is None else verdict.to_json(),
            "certificate_source": None if verdict is None else certificate_source(verdict),
        }
        return


def certificate_source(verdict: Any) -> str:
    """Where a verdict's certificate came from: its ``certificate_source``, else "solved"."""
    return str(getattr(verdict, "certificate_source", "solved"))
