"""The simulator's linear closed loop against an independent python-control model.

python-control discretizes the blocks itself (ZOH), connects them with ``feedback`` and
simulates with ``forced_response``. Agreement is required within 1e-6 relative to the peak force.
"""

import control
import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.core.physics import motor_parameters
from rtforce.simulate import simulate_swarm
from rtforce.system import build_system

TS = 1e-3
K_ENV = 1000.0


def _reference_closed_loop(mass: float, spring: float, damper: float, kp: float, ki: float):
    a, b = motor_parameters("eq8").state_space()
    plant = control.sample_system(control.ss(a, b.reshape(3, 1), [[K_ENV, 0, 0]], [[0]]), TS, "zoh")
    z = control.tf([1, 0], [1], TS)
    impedance = control.sample_system(control.tf([1], [mass, damper, spring]), TS, "zoh") * z
    pi = control.tf([kp, ki * TS - kp], [1, -1], TS)  # Kp + Ki*ts/(z-1)
    delay = control.tf([1], [1, 0], TS)
    forward = control.ss(pi * delay) * plant  # ep -> F
    # ep = impedance*(r - F) - F/k_env  ->  F = forward * (impedance r - (impedance + 1/k) F)
    loop = control.feedback(forward, control.ss(impedance + 1.0 / K_ENV))
    return control.ss(loop * control.ss(impedance))


@pytest.mark.parametrize("gains", [(0.01, 0.1, 9.263), (2.0, 5.0, 300.0), (0.5, 15.0, 40.0)])
def test_linear_loop_matches_python_control(gains):
    # the linear loop: no saturation, no quantization of the wire, no bang-bang
    config = (
        Config()
        .with_values("drive", voltage_limit=30.0, command_resolution=0.0)  # the frame's most
        .with_values("sensor", force_resolution=0.0, position_resolution=0.0)
    )
    system = build_system(config, hybrid=False)
    traces = simulate_swarm(system, np.array([gains]))
    assert not traces.diverged[0]
    assert np.max(np.abs(traces.command)) < 10.0  # the linear regime: the 30 V limit never reached
    closed = _reference_closed_loop(*gains, kp=config.pi.kp, ki=config.pi.ki)
    n = traces.force.shape[1]
    response = control.forced_response(closed, T=np.arange(n) * TS, U=traces.reference)
    expected = np.asarray(response.outputs).ravel()
    peak = np.max(np.abs(expected))
    assert np.max(np.abs(traces.force[0] - expected)) <= 1e-6 * peak
