"""The hybrid layer holds the band for any particle; without it the paper's violations appear."""

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.laws import MODE_ADAPTIVE, MODE_BANG_DOWN, MODE_BANG_UP
from rtforce.metrics import tracking_metrics
from rtforce.simulate import simulate_swarm
from rtforce.system import build_system

EXCURSION_BOUND = 0.25  # N beyond the band, after entry (issue 2)


@pytest.fixture(scope="module")
def particles() -> np.ndarray:
    rng = np.random.default_rng(2026)
    n = 1000
    return np.column_stack([rng.uniform(0.01, 20, n), rng.uniform(0.01, 20, n), rng.uniform(1, 700, n)])


def _metrics(config: Config, particles: np.ndarray, *, hybrid: bool) -> dict:
    system = build_system(config, hybrid=hybrid)
    return tracking_metrics(simulate_swarm(system, particles), config)


def test_band_holds_with_the_layer_and_breaks_without(particles):
    config = Config()
    on = _metrics(config, particles, hybrid=True)
    off = _metrics(config, particles, hybrid=False)
    assert on["stable"].all()
    assert np.max(on["max_excursion_beyond_band_after_entry"]) <= EXCURSION_BOUND
    violated = (off["max_excursion_beyond_band_after_entry"] > EXCURSION_BOUND) | ~off["stable"]
    assert violated.mean() > 0.1, "without the layer, many random particles must leave the band"


@pytest.mark.parametrize(
    "section, values",
    [
        ("sensor", {"force_noise_std": 0.05, "force_resolution": 1e-3, "seed": 3}),
        # the predictor keeps the nominal 1000 N/rad while the spring is 30 % stiffer
        ("plant", {"k_env_schedule": ((0.05, 1300.0),)}),
        ("plant", {"model": "table1"}),
        ("loop", {"rate_hz": 4000.0}),
    ],
)
def test_band_holds_under_noise_mismatch_and_other_rates(particles, section, values):
    config = Config().with_values(section, **values)
    on = _metrics(config, particles[:300], hybrid=True)
    assert np.max(on["max_excursion_beyond_band_after_entry"]) <= EXCURSION_BOUND


def test_a_plain_threshold_switch_is_not_enough(particles):
    """With no prediction margin and a full-voltage bang-bang, the band is not held."""
    config = Config().with_values("hybrid", margin=0.0, bang_bang_voltage=12.0)
    on = _metrics(config, particles[:200], hybrid=True)
    assert np.max(on["max_excursion_beyond_band_after_entry"]) > EXCURSION_BOUND


def test_bang_bang_pushes_toward_the_band():
    config = Config()
    system = build_system(config)
    traces = simulate_swarm(system, np.array([[20.0, 0.01, 1.0]]))
    error = traces.reference - traces.force[0]
    mode = traces.mode[0]
    up, down = mode == MODE_BANG_UP, mode == MODE_BANG_DOWN
    assert up.any() and down.any()
    assert np.all(traces.command[0][up] > 0) and np.all(traces.command[0][down] < 0)
    outside = np.abs(error) > config.hybrid.band
    # outside the band the command always pushes the force back toward the reference
    assert np.all(np.sign(traces.command[0][outside]) == np.sign(error[outside]))
    assert np.all(mode[outside] != MODE_ADAPTIVE)
