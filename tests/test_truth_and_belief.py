"""The controller side reads [model], never [plant]'s spring: that is the emulator's truth."""

import dataclasses

import numpy as np
import pytest

from rtforce.certify import certification_conditions
from rtforce.control_loop import ControlLoop
from rtforce.core.config import Config
from rtforce.protocol import Segment
from rtforce.simulate import simulate_swarm
from rtforce.stability import StabilityGate, make_gate_screen
from rtforce.system import build_system

PAPER_OPTIMUM = (0.01, 0.1, 9.263)
# the motor's own model is the drive's, shared by both sides; every stiffness key is the truth
SHARED_PLANT_KEYS = {"model"}


class _PoisonedPlant:
    """Stands in for [plant]: any read but the motor model fails the test."""

    def __init__(self, plant) -> None:
        self._plant = plant

    def __getattr__(self, name: str):
        if name in SHARED_PLANT_KEYS:
            return getattr(self._plant, name)
        raise AssertionError(f"the controller side read [plant] {name}")


def _poisoned(config: Config) -> Config:
    return dataclasses.replace(config, plant=_PoisonedPlant(config.plant))


def test_the_poison_trips_on_a_stiffness_read():
    with pytest.raises(AssertionError, match=r"\[plant\] k_env"):
        _ = _poisoned(Config()).plant.k_env


def test_the_control_loop_runs_without_reading_the_plant():
    config = _poisoned(Config())
    system = build_system(config)
    loop = ControlLoop(system, PAPER_OPTIMUM)
    loop.begin(Segment("run", PAPER_OPTIMUM, 400, 0))
    theta = 0.0
    for _ in range(400):  # a spring of 3000 N/rad the controller is not told about
        u, _mode = loop.cycle(3000.0 * theta, theta, True)
        theta += 7.25e-4 * u
    result = loop.finish()
    assert np.all(np.isfinite(result.command))
    assert result.k_estimate[-1] == pytest.approx(3000.0, rel=0.05)


def test_the_gate_and_the_certificate_conditions_read_the_model_only():
    config = _poisoned(Config())
    assert StabilityGate(config).check(*PAPER_OPTIMUM, cross_check=False).accepted
    assert make_gate_screen(config)(np.array([PAPER_OPTIMUM])).tolist() == [True]
    assert certification_conditions(config)["k_env"] == 1000.0


def test_the_simulators_plant_side_follows_the_truth():
    """Same [model], another true spring: another force trace."""
    traces = {}
    for k_true in (1000.0, 3000.0):
        system = build_system(Config().with_values("plant", k_env=k_true))
        traces[k_true] = simulate_swarm(system, np.array([PAPER_OPTIMUM]), 0.5)
    assert not np.allclose(traces[1000.0].force, traces[3000.0].force)
    assert traces[3000.0].k_estimate[0, -1] == pytest.approx(3000.0, rel=0.01)
