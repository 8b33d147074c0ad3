"""The discrete plant against scipy's continuous model of eq. (8)."""

import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg
import scipy.signal as sig

from rtforce.core.physics import PLANT_MODELS, batched_expm, discretize, motor_parameters
from rtforce.laws import impedance_coefficients

EQ8_DEN = [3.944e-10, 8.6448e-6, 0.0433, 0.0]


def test_eq8_parameters_reproduce_the_printed_transfer_function():
    num, den = motor_parameters("eq8").transfer_function(1000.0)
    np.testing.assert_allclose(num, [31.4], rtol=1e-12)
    np.testing.assert_allclose(den[:3], EQ8_DEN[:3], rtol=1e-3)  # the paper prints 4-5 digits
    assert den[3] == 0.0


def test_eq8_poles_match_the_notes():
    _, den = motor_parameters("eq8").transfer_function(1000.0)
    poles = np.sort(np.roots(den).real)
    np.testing.assert_allclose(poles, [-1.42e4, -7.70e3, 0.0], rtol=0.01, atol=1e-9)


@pytest.mark.parametrize("model", sorted(PLANT_MODELS))
@pytest.mark.parametrize("ts", [1e-3, 2.5e-4])
def test_discrete_step_matches_scipy_continuous_step(model, ts):
    """Relative error <= 1e-6 at every sample instant (after the first, where both are ~0)."""
    motor = motor_parameters(model)
    num, den = motor.transfer_function(1000.0)
    t = np.arange(2000) * ts
    _, expected = sig.step((num, den), T=t)
    plant = discretize(motor, ts)
    x = np.zeros(3)
    force = np.empty(len(t))
    for k in range(len(t)):
        force[k] = 1000.0 * x[0]
        x = plant.step(x, 1.0)
    rel = np.abs(force[1:] - expected[1:]) / np.abs(expected[1:])
    assert rel.max() <= 1e-6
    assert abs(force[0]) < 1e-12


def test_printed_eq8_denominator_itself_matches_within_its_digits():
    """Our eq8 realisation equals the printed eq. (8) to the digits the paper gives."""
    t = np.arange(1000) * 1e-3
    _, printed = sig.step(([31.4], EQ8_DEN), T=t)
    num, den = motor_parameters("eq8").transfer_function(1000.0)
    _, ours = sig.step((num, den), T=t)
    assert np.max(np.abs(ours[1:] - printed[1:]) / np.abs(printed[1:])) < 1e-9


def test_unknown_model_names_the_valid_ones():
    with pytest.raises(ValueError, match="eq8"):
        motor_parameters("eq9")


def test_sample_time_must_be_positive():
    with pytest.raises(ValueError):
        discretize(motor_parameters("eq8"), 0.0)


def test_batched_expm_matches_scipy() -> None:
    rng = np.random.default_rng(3)
    stack = rng.normal(size=(200, 3, 3)) * rng.choice([1e-3, 1.0, 50.0], size=(200, 1, 1))
    expected = scipy.linalg.expm(stack)
    assert np.allclose(batched_expm(stack), expected, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("model", sorted(PLANT_MODELS))
def test_the_plant_is_discretized_by_scipys_expm_and_read_back_bit_for_bit(model, tmp_path):
    """The stiff motor (table1's pole near -2e10 rad/s) needs scipy's expm; a later process reads
    the stored answer, the same bits, without importing scipy.linalg."""
    code = (
        "import sys\nfrom rtforce.core.physics import discretize, motor_parameters\n"
        f"plant = discretize(motor_parameters({model!r}), 1e-3)\n"
        "print(plant.ad.tobytes().hex() + plant.bd.tobytes().hex(), 'scipy.linalg' in sys.modules)"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    env.pop("RTFORCE_NUMBA_CACHE", None)
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            for _ in range(2)]  # fmt: skip
    (first, computed), (second, read_back) = (run.stdout.split() for run in runs)
    assert (computed, read_back) == ("True", "False")
    a, bu = motor_parameters(model).state_space()
    augmented = np.zeros((4, 4))
    augmented[:3, :3], augmented[:3, 3] = a, bu
    phi = scipy.linalg.expm(augmented * 1e-3)
    assert first == second == phi[:3, :3].tobytes().hex() + phi[:3, 3].tobytes().hex()


@pytest.mark.parametrize(
    "gains", [(0.01, 0.1, 9.263), (0.01, 3.0, 61.1), (13.3, 2.9, 478.6), (0.01, 0.1, 500.0)]
)
def test_the_impedance_filter_equals_scipys_expm(gains):
    """The PSO box's corners included (M = 0.01 with B = 500: B/M = 5e4 per second)."""
    mass, spring, damper = gains
    ts = 1e-3
    aug = np.array([[0.0, 1.0, 0.0], [-spring / mass, -damper / mass, 1.0 / mass], [0.0, 0.0, 0.0]])
    phi = scipy.linalg.expm(aug * ts)
    expected = [phi[0, 0], phi[0, 1], phi[1, 0], phi[1, 1], phi[0, 2], phi[1, 2]]
    np.testing.assert_allclose(
        impedance_coefficients(mass, spring, damper, ts), expected, rtol=1e-11, atol=1e-17
    )
