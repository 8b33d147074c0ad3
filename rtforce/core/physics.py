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

import hashlib
import json
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from rtforce.core.jit import njit

if TYPE_CHECKING:
    from rtforce.core.config import Config

__all__ = [
    "PLANT_MODELS",
    "DiscretePlant",
    "MotorParameters",
    "batched_expm",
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
_EXPM_NORM_LIMIT = 2.0**64  # batched_expm: beyond it, NaN
_DISCRETIZATIONS = "discretizations"  # the folder of _stored_expm, in the compile cache's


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
    phi = _stored_expm(augmented * ts)
    return DiscretePlant(ad=phi[:n, :n].copy(), bd=phi[:n, n].copy(), ts=ts, motor=replace(motor))


def _stored_expm(matrix: np.ndarray) -> np.ndarray:
    """``scipy.linalg.expm(matrix)``, kept in the compile cache's folder (``discretizations/``).

    The motor is stiff (``table1``'s electrical pole is near -2e10 rad/s), where scipy's
    structure-aware Pade approximant is 100 times more accurate than :func:`batched_expm`; but
    importing scipy.linalg is half of a warm ``rtforce simulate``, which discretizes the same
    motor at the same rate every time. So the answer is computed once and read back, bit for
    bit (JSON keeps a float's shortest exact repr), keyed on the matrix's exact entries. A store
    that cannot be read or written means scipy computes it, never an error.
    """
    from rtforce.core.jit import data_folder, write_atomically

    key = hashlib.sha256(json.dumps([list(matrix.shape), matrix.ravel().tolist()]).encode()).hexdigest()[:32]
    folder = data_folder(_DISCRETIZATIONS)
    path = None if folder is None else folder / f"{key}.json"
    try:
        if path is not None:
            stored = np.array(json.loads(path.read_text()), dtype=float)
            if stored.shape == matrix.shape and np.all(np.isfinite(stored)):
                return stored
    except (OSError, ValueError, TypeError):
        pass  # not stored yet, or unreadable: computed below
    from scipy.linalg import expm

    phi = expm(matrix)
    if path is not None and np.all(np.isfinite(phi)):
        write_atomically(path, json.dumps(phi.tolist()))
    return phi


def batched_expm(m: np.ndarray, order: int = 14) -> np.ndarray:
    """expm of each stacked matrix (n, k, k): Taylor series after scaling by 2^-s, then s squarings.

    Each row gets its own s (norm of the scaled row <= 1/2, so the order-14 remainder is < 1e-17
    relative); NaN rows stay NaN, and so does a row whose norm exceeds 2^64 (a mass of 1e-300 kg:
    the 1000 squarings it would take leave no correct digit). About 20x faster than
    ``scipy.linalg.expm`` on stacks of 3x3, and agrees with it to 1e-13 relative or better where
    the matrix is not stiff (the impedance filter's: tests/test_plant.py). The impedance filter
    and the swarm screen use it, not scipy's: importing scipy.linalg is half of a warm
    ``rtforce simulate`` (docs/performance.md).
    """
    norm = np.max(np.sum(np.abs(m), axis=2), axis=1)
    finite = np.isfinite(norm) & (norm <= _EXPM_NORM_LIMIT)
    squarings = np.zeros(len(m), dtype=int)
    squarings[finite] = np.maximum(0, np.ceil(np.log2(np.maximum(norm[finite], 1e-300) * 2.0))).astype(int)
    scaled = m * np.ldexp(1.0, -squarings)[:, None, None]
    scaled[~finite] = 0.0  # answered NaN below: no overflow on the way
    eye = np.broadcast_to(np.eye(m.shape[-1]), m.shape)
    result, term = eye.copy(), eye.copy()
    for k in range(1, order + 1):
        term = term @ scaled / k
        result = result + term
    for step in range(int(squarings.max(initial=0))):
        more = squarings > step
        result[more] = result[more] @ result[more]
    result[~finite] = np.nan
    return result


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
