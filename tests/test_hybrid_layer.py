"""The hybrid layer holds the band for any particle; without it the paper's violations appear."""

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.laws import MODE_ADAPTIVE, MODE_BANG_DOWN, MODE_BANG_UP, layer_stiffness, new_state
from rtforce.metrics import reversals_after_entry, tracking_metrics
from rtforce.simulate import simulate_swarm
from rtforce.system import build_system

EXCURSION_BOUND = 0.25  # N beyond the band, after entry (issue 2)
ALLOWED_EXTRA_REVERSALS = 2  # per 0.5 s, over the same particle without the layer (issue 13)


@pytest.fixture(scope="module")
def particles() -> np.ndarray:
    rng = np.random.default_rng(2026)
    n = 1000
    return np.column_stack([rng.uniform(0.01, 20, n), rng.uniform(0.01, 20, n), rng.uniform(1, 700, n)])


def _metrics(config: Config, particles: np.ndarray, *, hybrid: bool) -> dict:
    system = build_system(config, hybrid=hybrid)
    return tracking_metrics(simulate_swarm(system, particles), config)


@pytest.mark.slow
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
        # the spring turns 30 % stiffer under load, unknown to the controller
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


def _true_spring(k_true: float, noise: float = 0.02) -> Config:
    """The controller keeps its prior of 1000 N/rad; the spring is ``k_true``."""
    return Config().with_values("plant", k_env=k_true).with_values("sensor", force_noise_std=noise, seed=4)


@pytest.mark.parametrize("k_true", [200.0, 5000.0])
def test_band_holds_for_a_spring_the_controller_does_not_know(particles, k_true):
    on = _metrics(_true_spring(k_true), particles[:300], hybrid=True)
    assert on["stable"].all()
    assert np.max(on["max_excursion_beyond_band_after_entry"]) <= EXCURSION_BOUND


def _most_reversals_in_half_a_second(marks: np.ndarray) -> np.ndarray:
    counts = np.cumsum(marks, axis=1)
    width = 500  # samples at 1 kHz
    return np.max(counts[:, width:] - counts[:, :-width], axis=1)


@pytest.mark.parametrize("k_true", [300.0, 3000.0])
def test_the_layer_does_not_hammer_a_particle_stable_on_its_own(particles, k_true):
    """Three windows from rest: a particle that holds the force smoothly alone still does with the
    layer (at most two more reversals in any 0.5 s on a plateau after entry)."""
    config = _true_spring(k_true)
    runs = {}
    for hybrid in (True, False):
        traces = simulate_swarm(build_system(config, hybrid=hybrid), particles[:200], 6.0)
        runs[hybrid] = traces
    alone = ~runs[False].diverged
    marks = {h: reversals_after_entry(t.force, t.reference, config.hybrid.band) for h, t in runs.items()}
    extra = _most_reversals_in_half_a_second(marks[True]) - _most_reversals_in_half_a_second(marks[False])
    assert alone.sum() > 150
    assert np.max(extra[alone]) <= ALLOWED_EXTRA_REVERSALS


def test_reversals_count_hammering_not_noise_or_a_smooth_rise():
    """The metric's own negative control: a 20 Hz oscillation across the band counts, noise does not."""
    t = np.arange(2000) * 1e-3
    reference = np.full(t.size, 10.0)
    rng = np.random.default_rng(0)
    smooth = 10.0 - 1.5 * np.exp(-t / 0.3) + rng.normal(0.0, 0.02, t.size)
    hammer = 10.0 + 1.75 * np.sin(2 * np.pi * 20.0 * t) + rng.normal(0.0, 0.02, t.size)
    marks = reversals_after_entry(np.vstack([smooth, hammer]), reference, band=2.0)
    assert marks[0].sum() == 0
    assert 75 <= marks[1].sum() <= 81  # two turns per period, 40 periods


def test_the_layer_assumes_the_stiffest_spring_before_any_data():
    system = build_system(Config())
    assert layer_stiffness(new_state(), system.loop) == Config().model.k_env_range[1]


def test_simulate_json_reports_the_estimate_and_the_switching(tmp_path):
    import json

    from rtforce.cli.main import main

    out = tmp_path / "sim.json"
    config = tmp_path / "stiff.toml"
    config.write_text("[plant]\nk_env = 3000.0\n[sensor]\nforce_noise_std = 0.02\n")
    assert main(["simulate", "--gains", "0.01,0.1,9.263", "--config", str(config), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["k_env_estimate"] == pytest.approx(3000.0, rel=0.05)
    assert result["mode_switches"] >= 2 and result["force_reversals_after_entry"] >= 0
    assert result["max_excursion_beyond_band_after_entry"] <= EXCURSION_BOUND
