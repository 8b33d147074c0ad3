"""The discrete plant against scipy's continuous model of eq. (8)."""

import numpy as np
import pytest
import scipy.signal as sig

from rtforce.core.physics import PLANT_MODELS, discretize, motor_parameters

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
