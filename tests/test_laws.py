"""The control laws one sample at a time: what the real-time loop calls."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtforce.core.config import Config
from rtforce.laws import (
    MODE_SAFE,
    S_INFLIGHT,
    S_INTEG,
    S_PENDING,
    S_PENDING_ON,
    S_X,
    S_Z1,
    S_Z2,
    controller_step,
    correct_in_flight,
    expect_pending,
    impedance_coefficients,
    impedance_step,
    new_state,
)
from rtforce.system import build_system

SYSTEM = build_system(Config())


def test_impedance_dc_gain_is_one_over_k():
    imp = impedance_coefficients(0.5, 4.0, 20.0, 1e-3)
    x = v = 0.0
    for _ in range(200_000):
        x, v = impedance_step(imp, x, v, 2.0)
    assert x == pytest.approx(2.0 / 4.0, rel=1e-6)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_impedance_rejects_bad_gains(bad):
    with pytest.raises(ValueError, match="mass"):
        impedance_coefficients(bad, 1.0, 1.0, 1e-3)


@settings(max_examples=200, deadline=None)
@given(
    force=st.floats(-50, 50),
    theta=st.floats(-0.05, 0.05),
    ref=st.floats(0, 20),
    integ=st.floats(-5, 5),
)
def test_compiled_step_equals_the_python_source(force, theta, ref, integ):
    imp = impedance_coefficients(0.01, 0.1, 9.263, 1e-3)
    compiled, interpreted = new_state(), new_state()
    compiled[S_INTEG] = interpreted[S_INTEG] = integ
    out_c = controller_step(compiled, imp, SYSTEM.loop, force, theta, ref, ref)
    out_p = controller_step.py_func(interpreted, imp, SYSTEM.loop, force, theta, ref, ref)
    assert out_c[1] == out_p[1]
    assert out_c[0] == pytest.approx(out_p[0], rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(compiled, interpreted, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("force, theta", [(math.nan, 0.0), (1.0, math.inf), (-math.inf, 0.0)])
def test_non_finite_measurement_gives_zero_volts_and_keeps_state(force, theta):
    state = new_state()
    state[S_X] = 0.123
    u, mode = controller_step(state, SYSTEM.impedance(0.01, 0.1, 9.263), SYSTEM.loop, force, theta, 5.0, 5.0)
    assert (u, mode) == (0.0, MODE_SAFE)
    assert state[S_X] == 0.123


def test_command_never_exceeds_the_voltage_limit():
    state = new_state()
    imp = SYSTEM.impedance(0.01, 20.0, 1.0)
    limit = SYSTEM.config.drive.voltage_limit
    for force in np.linspace(-100, 100, 401):
        u, _ = controller_step(state, imp, SYSTEM.loop, float(force), 0.0, 0.0, 0.0)
        assert abs(u) <= limit


def test_integrator_does_not_wind_up_in_saturation():
    """A persistent error held for 20 s: the PI output stays at the limit, not 700 V beyond it."""
    system = build_system(Config(), hybrid=False)
    state = new_state()
    imp = system.impedance(0.01, 20.0, 9.263)  # x_ref settles at e/K = 5 rad
    for _ in range(20_000):
        controller_step(state, imp, system.loop, 0.0, 0.0, 100.0, 100.0)
    u_pi = system.config.pi.kp * state[S_X] + state[S_INTEG]
    limit = system.config.drive.voltage_limit
    # back-calculation leaves an offset of Ki * e_p * tracking_time = 7 * 5 * 0.005 = 0.175 V
    assert u_pi == pytest.approx(limit + 0.175, abs=0.05)


def test_gain_switch_keeps_the_position_reference_continuous():
    """The filter state is physical (x, x'): new gains change x' smoothly, never jump x."""
    state = new_state()
    old, new = SYSTEM.impedance(0.01, 0.1, 9.263), SYSTEM.impedance(5.0, 10.0, 500.0)
    for _ in range(300):
        controller_step(state, old, SYSTEM.loop, 4.0, 0.004, 5.0, 5.0)
    before, velocity = state[S_X], state[S_X + 1]
    controller_step(state, new, SYSTEM.loop, 4.0, 0.004, 5.0, 5.0)
    assert abs(state[S_X] - before) <= 1.01 * abs(velocity) * SYSTEM.ts + 1e-9


def test_switch_back_from_bang_bang_is_bumpless():
    """At each bang-bang -> adaptive transition the command is no larger than the bang-bang one."""
    from rtforce.simulate import simulate_swarm

    rng = np.random.default_rng(5)
    gains = np.column_stack([rng.uniform(0.01, 20, 50), rng.uniform(0.01, 20, 50), rng.uniform(1, 700, 50)])
    traces = simulate_swarm(SYSTEM, gains)
    mode, command = traces.mode, traces.command
    release = (mode[:, :-1] != 0) & (mode[:, 1:] == 0)
    assert release.any()
    jumps = np.abs(command[:, 1:][release])
    assert np.max(jumps) <= SYSTEM.bang_bang_voltage + 1e-9


def test_a_corrected_in_flight_command_drives_the_prediction():
    """The predictor advances on the voltage the drive applies, not on the command sent."""
    imp = SYSTEM.impedance(0.01, 0.1, 9.263)
    sent, corrected = new_state(), new_state()
    for state in (sent, corrected):
        for _ in range(20):
            controller_step(state, imp, SYSTEM.loop, 4.0, 0.004, 5.0, 5.0)
    correct_in_flight(corrected, 0.0)  # the drive applied 0 V (the command was late)
    in_flight = sent[S_INFLIGHT]
    assert in_flight != 0.0
    controller_step(sent, imp, SYSTEM.loop, 4.0, 0.004, 5.0, 5.0)
    controller_step(corrected, imp, SYSTEM.loop, 4.0, 0.004, 5.0, 5.0)
    bd = SYSTEM.plant.bd  # the fast states' response to one sample of voltage
    difference = sent[S_Z1 : S_Z2 + 1] - corrected[S_Z1 : S_Z2 + 1]
    np.testing.assert_allclose(difference, bd[1:] * in_flight, rtol=1e-9)


def test_a_pending_command_is_allowed_for_in_one_step_only():
    """In the band with room to spare the layer's decision is the same; the flag is consumed."""
    imp = SYSTEM.impedance(0.01, 0.1, 9.263)
    plain, pending = new_state(), new_state()
    expect_pending(pending, 2.0)
    assert pending[S_PENDING_ON] == 1.0
    controller_step(plain, imp, SYSTEM.loop, 4.0, 0.004, 5.0, 5.0)
    controller_step(pending, imp, SYSTEM.loop, 4.0, 0.004, 5.0, 5.0)
    assert pending[S_PENDING_ON] == 0.0
    pending[S_PENDING] = plain[S_PENDING]  # the rest of the state is the same step's
    np.testing.assert_array_equal(plain, pending)
