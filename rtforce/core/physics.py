"""PMDC motor pressing a spring: the physics of the actuator node.

States (SI units): x = [theta (rad), omega (rad/s), current (A)], input: armature voltage (V).

    J * omega' = Km * i - B * omega
    L * i'     = V - R * i - Ke * omega
    F          = k_env * theta            (the environment is a spring touching at theta = 0)

Two named parameter sets:

- ``eq8`` (default): the paper's eq. (8), Gf(s) = 31.4 / (3.944e-10 s^3 + 8.6448e-6 s^2 + 0.0433 s).
  Table 1 only reproduces it with L = 5.8e-3 H (not the printed 5.8e-9 H) and with the s coefficient
  0.0433 = B*R + Kb read as B*R + Km*Ke, i.e. an effective Ke = (0.0433 - B*R) / Km = 1.00127 V s/rad.
- ``table1``: the textbook motor with Table 1's values as printed (L = 5.8e-9 H, Ke = Kb = 0.0314).

The model is stiff (electrical/mechanical poles near -7.7e3 and -1.42e4 rad/s for eq8), so it is
discretized exactly: zero-order hold through the matrix exponential, never forward Euler.
:func:`plant_step` is that update compiled with numba, for the simulator and the drive firmware.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import expm

from rtforce.core.jit import njit

if TYPE_CHECKING:
    from rtforce.core.config import Config

__all__ = [
    "PLANT_MODELS",
    "DiscretePlant",
    "MotorParameters",
    "configured_plant",
    "discretize",
    "motor_parameters",
    "plant_step",
]

_R = 118.6  # ohm
_KM = 31.4e-3  # N m / A
_B = 0.1e-3  # N m s
_J = 6.8e-8  # kg m^2
_EQ8_S_COEFF = 0.0433  # s coefficient of eq. (8)


@dataclass(frozen=True)
class MotorParameters:
    """Electrical and mechanical constants of a PMDC motor (SI units)."""

    resistance: float  # ohm
    inductance: float  # H
    torque_constant: float  # N m / A
    back_emf_constant: float  # V s / rad
    viscous_friction: float  # N m s
    inertia: float  # kg m^2

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (A, B) for x = [theta, omega, current], u = voltage."""
        r, ind, km, ke = self.resistance, self.inductance, self.torque_constant, self.back_emf_constant
        b, j = self.viscous_friction, self.inertia
        a = np.array(
            [
                [0.0, 1.0, 0.0],
                [0.0, -b / j, km / j],
                [0.0, -ke / ind, -r / ind],
            ]
        )
        bu = np.array([0.0, 0.0, 1.0 / ind])
        return a, bu

    def transfer_function(self, k_env: float) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of F/V = k_env Km / (s (J L s^2 + (J R + B L) s + B R + Km Ke))."""
        r, ind, km, ke = self.resistance, self.inductance, self.torque_constant, self.back_emf_constant
        b, j = self.viscous_friction, self.inertia
        num = np.array([k_env * km])
        den = np.array([j * ind, j * r + b * ind, b * r + km * ke, 0.0])
        return num, den


PLANT_MODELS: dict[str, MotorParameters] = {
    "eq8": MotorParameters(
        resistance=_R,
        inductance=5.8e-3,
        torque_constant=_KM,
        back_emf_constant=(_EQ8_S_COEFF - _B * _R) / _KM,
        viscous_friction=_B,
        inertia=_J,
    ),
    "table1": MotorParameters(
        resistance=_R,
        inductance=5.8e-9,
        torque_constant=_KM,
        back_emf_constant=0.0314,
        viscous_friction=_B,
        inertia=_J,
    ),
}


def motor_parameters(model: str) -> MotorParameters:
    """The named parameter set; raises ValueError naming the valid ones."""
    try:
        return PLANT_MODELS[model]
    except KeyError:
        raise ValueError(f"unknown plant model {model!r}; choose one of {sorted(PLANT_MODELS)}") from None


@dataclass(frozen=True)
class DiscretePlant:
    """Exact ZOH discretization: x[k+1] = ad @ x[k] + bd * u[k]; theta = x[0]."""

    ad: np.ndarray
    bd: np.ndarray
    ts: float
    motor: MotorParameters

    def step(self, x: np.ndarray, voltage: float) -> np.ndarray:
        return self.ad @ x + self.bd * voltage

    def with_ts(self, ts: float) -> DiscretePlant:
        return discretize(self.motor, ts)


def discretize(motor: MotorParameters, ts: float) -> DiscretePlant:
    """Zero-order-hold discretization through the augmented matrix exponential."""
    if not ts > 0:
        raise ValueError(f"sample time must be positive, got {ts}")
    a, bu = motor.state_space()
    n = a.shape[0]
    augmented = np.zeros((n + 1, n + 1))
    augmented[:n, :n] = a
    augmented[:n, n] = bu
    phi = expm(augmented * ts)
    return DiscretePlant(ad=phi[:n, :n].copy(), bd=phi[:n, n].copy(), ts=ts, motor=replace(motor))


def configured_plant(config: Config) -> DiscretePlant:
    """The configuration's motor (``[plant] model``) discretized at the loop's sample time."""
    return discretize(motor_parameters(config.plant.model), config.loop.ts)


@njit
def plant_step(ad: np.ndarray, bd: np.ndarray, x: np.ndarray, voltage: float) -> None:
    """x <- ad @ x + bd * voltage, in place, in a fixed order: simulator and emulator agree bit for bit."""
    x0, x1, x2 = x[0], x[1], x[2]
    x[0] = ad[0, 0] * x0 + ad[0, 1] * x1 + ad[0, 2] * x2 + bd[0] * voltage
    x[1] = ad[1, 0] * x0 + ad[1, 1] * x1 + ad[1, 2] * x2 + bd[1] * voltage
    x[2] = ad[2, 0] * x0 + ad[2, 1] * x1 + ad[2, 2] * x2 + bd[2] * voltage
