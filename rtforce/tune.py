"""Offline tuning: the paper's PSO over (M, K, B), each iteration's swarm simulated in one batch."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rtforce.pso import ParticleSwarm, bounds_of
from rtforce.simulate import LoopState, swarm_fitness
from rtforce.system import ControlSystem

__all__ = ["Screen", "TuneResult", "fitness_note", "tune_offline"]

# A screen takes the swarm's positions (particles x 3) and returns which may be applied; the
# stability gate is one. A screened-out particle is scored with the configured penalty.
Screen = Callable[[np.ndarray], np.ndarray]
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
        }


def tune_offline(
    system: ControlSystem,
    *,
    seed: int | None = None,
    screen: Screen | None = None,
    progress: Progress | None = None,
) -> TuneResult:
    """Run the whole PSO offline; ``progress(iteration, iterations, best_fitness)`` per iteration.

    With ``[pso] evaluation = "chained"`` (default) the windows run back to back from the state
    the previous one left, exactly as an online learning period without settling; a screened-out
    particle takes no window. With ``"from_rest"`` each particle's window starts from rest
    (online, the supervisor lets the loop settle under the incumbent gains first), as ``simulate``.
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
    result.history = [float(h) for h in swarm.history]
    result.wall_s = time.perf_counter() - start
    return result
