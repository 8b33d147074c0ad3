"""The PSO under the paper's settings on standard test functions, and its ask/tell contract."""

import numpy as np
import pytest

from rtforce.core.config import PsoConfig
from rtforce.pso import ParticleSwarm

BOX = np.array([[-5.12, 5.12]] * 3)


def sphere(x):
    return np.sum((x - 1.5) ** 2, axis=1)


def rastrigin(x):
    return 30.0 + np.sum(x**2 - 10.0 * np.cos(2 * np.pi * x), axis=1)


def _run(function, iterations, seed):
    swarm = ParticleSwarm(BOX, PsoConfig(iterations=iterations), seed=seed)
    while not swarm.done:
        swarm.tell(function(swarm.ask()))
    return swarm


@pytest.mark.parametrize("seed", range(5))
def test_sphere_minimum_is_found(seed):
    """24 particles, c1 = c2 = 2.1, inertia 0.9 -> 0.6 and v_max = range/2: only the budget grows."""
    swarm = _run(sphere, 300, seed)
    np.testing.assert_allclose(swarm.best_position, [1.5, 1.5, 1.5], atol=1e-3)


def test_sphere_within_the_papers_budget_gets_close():
    swarm = _run(sphere, 20, 0)
    assert swarm.best_fitness < 0.5


def test_rastrigin_global_minimum_is_found_by_most_seeds():
    best = [_run(rastrigin, 300, seed).best_fitness for seed in range(10)]
    assert sum(b < 0.05 for b in best) >= 7, best


def test_history_never_increases_and_has_one_entry_per_iteration():
    swarm = _run(rastrigin, 20, 1)
    assert len(swarm.history) == 20
    assert np.all(np.diff(swarm.history) <= 0)


def test_same_seed_same_swarm():
    a, b = _run(rastrigin, 5, 7), _run(rastrigin, 5, 7)
    np.testing.assert_array_equal(a.positions, b.positions)


def test_inertia_is_linear_from_start_to_end():
    swarm = ParticleSwarm(BOX, PsoConfig(), seed=0)
    weights = []
    while not swarm.done:
        weights.append(swarm.inertia())
        swarm.tell(sphere(swarm.ask()))
    np.testing.assert_allclose(weights, np.linspace(0.9, 0.6, 20))


def test_positions_stay_inside_the_box_and_velocity_is_clamped():
    swarm = ParticleSwarm(BOX, PsoConfig(), seed=3)
    while not swarm.done:
        positions = swarm.ask()
        assert np.all(positions >= BOX[:, 0]) and np.all(positions <= BOX[:, 1])
        assert np.all(np.abs(swarm.velocities) <= swarm.v_max + 1e-12)
        swarm.tell(rastrigin(positions))


def test_tell_checks_the_shape_and_ask_stops_when_done():
    swarm = ParticleSwarm(BOX, PsoConfig(iterations=1), seed=0)
    with pytest.raises(ValueError):
        swarm.tell(np.zeros(3))
    swarm.tell(sphere(swarm.ask()))
    with pytest.raises(RuntimeError):
        swarm.ask()


def test_nan_fitness_never_becomes_the_best():
    swarm = ParticleSwarm(BOX, PsoConfig(iterations=2), seed=0)
    scores = sphere(swarm.ask())
    scores[0] = np.nan
    swarm.tell(scores)
    assert np.isfinite(swarm.best_fitness)
