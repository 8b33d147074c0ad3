"""The online stiffness estimate on the compiled simulator's traces, with sensor noise on."""

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.simulate import simulate_swarm
from rtforce.stiffness import (
    E_TRUSTED,
    ESTIMATOR_SIZE,
    estimator_parameters,
    stiffness_estimate,
    stiffness_update,
)
from rtforce.system import build_system

PAPER_OPTIMUM = (0.01, 0.1, 9.263)
NOISE = 0.02  # N, the sensor noise
TOLERANCE = 0.05  # relative, the goal
SETTLE = 200  # samples (0.2 s at 1 kHz) after the first |F| > 2 N
PARTICLES = np.array([PAPER_OPTIMUM, (1.0, 1.0, 50.0), (20.0, 20.0, 700.0), (10.2, 19.0, 101.8)])


def _traces(k_true: float, schedule=(), duration: float = 2.0, seed: int = 0):
    config = (
        Config()
        .with_values("plant", k_env=k_true, k_env_schedule=schedule)
        .with_values("sensor", force_noise_std=NOISE, seed=seed)
    )
    return simulate_swarm(build_system(config), PARTICLES, duration)


def _settled_after(traces, start: int, k_true: float, end: int | None = None) -> np.ndarray:
    """Per particle: within TOLERANCE of k_true from SETTLE samples after the first |F| > 2 N
    at or after ``start`` up to ``end`` (default: the end)."""
    ok = np.zeros(len(traces.force), dtype=bool)
    for p, (force, estimate) in enumerate(zip(traces.force, traces.k_estimate, strict=True)):
        loaded = np.flatnonzero(np.abs(force[start:]) > 2.0)
        assert loaded.size, "the trace never loads the spring"
        first = start + loaded[0]
        ok[p] = np.all(np.abs(estimate[first + SETTLE : end] / k_true - 1.0) <= TOLERANCE)
    return ok


@pytest.mark.parametrize("k_true", [200.0, 500.0, 1000.0, 3000.0, 5000.0])
def test_the_estimate_settles_within_5_percent_in_0_2_s(k_true):
    assert _settled_after(_traces(k_true), 0, k_true).all()


@pytest.mark.parametrize(
    "k_before, k_after", [(1000.0, 3000.0), (3000.0, 500.0), (200.0, 5000.0), (5000.0, 200.0)]
)
def test_a_change_of_spring_at_a_window_boundary_is_followed(k_before, k_after):
    traces = _traces(k_before, schedule=((2.0, k_after),), duration=4.0, seed=5)
    assert _settled_after(traces, 0, k_before, end=2000).all()  # it knew the first spring...
    assert _settled_after(traces, 2000, k_after).all()  # ...and learns the second


def test_a_change_under_load_is_followed():
    traces = _traces(1000.0, schedule=((0.5, 1500.0),), duration=2.0, seed=7)
    assert _settled_after(traces, 500, 1500.0).all()


def _feed(force: np.ndarray, theta: np.ndarray, params: np.ndarray, compiled: bool = True):
    update = stiffness_update if compiled else stiffness_update.py_func
    est = np.zeros(ESTIMATOR_SIZE)
    history = []
    for f, t in zip(force, theta, strict=True):
        update(est, params, f, t)
        history.append(stiffness_estimate(est, params))
    return est, history


def _params(noise: float = NOISE) -> np.ndarray:
    return estimator_parameters(
        ts=1e-3,
        memory=0.1,
        force_noise_std=noise,
        force_resolution=1e-4,
        position_resolution=1e-6,
        trust_rel_std=0.01,
        k_prior=1000.0,
    )


def test_the_compiled_estimator_is_the_interpreted_one():
    rng = np.random.default_rng(1)
    theta = np.concatenate([np.zeros(50), np.linspace(0.0, 0.01, 300), np.full(300, 0.01)])
    force = 2000.0 * theta + rng.normal(0.0, NOISE, theta.size)
    compiled, _ = _feed(force, theta, _params())
    interpreted, _ = _feed(force, theta, _params(), compiled=False)
    np.testing.assert_allclose(compiled, interpreted, rtol=1e-12, atol=0.0)


def test_noise_alone_is_never_trusted():
    """Negative control: no contact (theta at zero, the force pure noise) carries no stiffness."""
    rng = np.random.default_rng(2)
    force = rng.normal(0.0, NOISE, 3000)
    est, history = _feed(force, np.zeros(3000), _params())
    assert est[E_TRUSTED] == 0.0
    assert all(k == 1000.0 and not trusted for k, _var, trusted in history)  # the prior, untrusted


def test_trust_waits_for_enough_information():
    """The same ramp of contact: a noisier sensor is trusted later, and its variance is larger."""
    theta = np.linspace(0.0, 0.01, 400)
    rng = np.random.default_rng(3)

    def first_trusted(noise: float) -> tuple[int, float]:
        force = 1000.0 * theta + rng.normal(0.0, noise, theta.size)
        _, history = _feed(force, theta, _params(noise))
        trusted = [i for i, (_k, _var, ok) in enumerate(history) if ok]
        return trusted[0], history[-1][1]

    quiet, quiet_var = first_trusted(0.02)
    noisy, noisy_var = first_trusted(0.5)
    assert noisy > quiet and noisy_var > 10.0 * quiet_var
