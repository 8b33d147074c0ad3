"""Particle Swarm Optimization as an ask/tell optimizer (inertia-weight PSO, Shi & Eberhart).

The swarm never evaluates anything itself: ``ask()`` gives the positions of one iteration,
the caller scores them (offline in one batch, or online one particle per evaluation window)
and hands the scores back with ``tell()``. Seeded, and it keeps the best fitness per iteration.
"""

from __future__ import annotations

import numpy as np

from rtforce.core.config import PsoConfig

__all__ = ["ParticleSwarm", "bounds_of"]


def bounds_of(config: PsoConfig) -> np.ndarray:
    """Search ranges as rows (low, high) for (mass, spring, damper)."""
    return np.array([config.mass, config.spring, config.damper], dtype=float)


class ParticleSwarm:
    """Minimizes a fitness over a box; velocity clamped to range / divisor per dimension."""

    def __init__(self, bounds: np.ndarray, config: PsoConfig, seed: int | None = None) -> None:
        self.bounds = np.asarray(bounds, dtype=float)
        if (
            self.bounds.ndim != 2
            or self.bounds.shape[1] != 2
            or np.any(self.bounds[:, 0] >= self.bounds[:, 1])
        ):
            raise ValueError("bounds must be rows (low, high) with low < high")
        self.config = config
        self._rng = np.random.default_rng(config.seed if seed is None else seed)
        low, high = self.bounds[:, 0], self.bounds[:, 1]
        self.v_max = (high - low) / config.velocity_divisor
        n, d = config.particles, len(self.bounds)
        self.positions = self._rng.uniform(low, high, size=(n, d))
        self.velocities = self._rng.uniform(-self.v_max, self.v_max, size=(n, d))
        self.personal_best = self.positions.copy()
        self.personal_best_fitness = np.full(n, np.inf)
        self.best_position = self.positions[0].copy()
        self.best_fitness = np.inf
        self.history: list[float] = []
        self.iteration = 0

    @property
    def done(self) -> bool:
        return self.iteration >= self.config.iterations

    def inertia(self) -> float:
        """Inertia weight, linear from inertia_start (first iteration) to inertia_end (last)."""
        c = self.config
        if c.iterations == 1:
            return c.inertia_start
        return c.inertia_start + (c.inertia_end - c.inertia_start) * self.iteration / (c.iterations - 1)

    def ask(self) -> np.ndarray:
        """Positions to evaluate in this iteration (a copy: particles x dimensions)."""
        if self.done:
            raise RuntimeError("the swarm has finished its iterations")
        return self.positions.copy()

    def tell(self, fitness: np.ndarray) -> None:
        """Scores of the positions from ``ask()``; updates the bests and moves the swarm."""
        fitness = np.asarray(fitness, dtype=float)
        if fitness.shape != (len(self.positions),):
            raise ValueError(f"expected {len(self.positions)} fitness values, got shape {fitness.shape}")
        fitness = np.where(np.isnan(fitness), np.inf, fitness)
        improved = fitness < self.personal_best_fitness
        self.personal_best[improved] = self.positions[improved]
        self.personal_best_fitness[improved] = fitness[improved]
        leader = int(np.argmin(self.personal_best_fitness))
        if self.personal_best_fitness[leader] < self.best_fitness:
            self.best_fitness = float(self.personal_best_fitness[leader])
            self.best_position = self.personal_best[leader].copy()
        self.history.append(self.best_fitness)
        self._move()
        self.iteration += 1

    def _move(self) -> None:
        c = self.config
        r1 = self._rng.random(self.positions.shape)
        r2 = self._rng.random(self.positions.shape)
        self.velocities = (
            self.inertia() * self.velocities
            + c.c1 * r1 * (self.personal_best - self.positions)
            + c.c2 * r2 * (self.best_position - self.positions)
        )
        np.clip(self.velocities, -self.v_max, self.v_max, out=self.velocities)
        self.positions = np.clip(self.positions + self.velocities, self.bounds[:, 0], self.bounds[:, 1])
