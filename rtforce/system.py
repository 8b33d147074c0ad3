"""From a Config to the numbers the laws and the plant need: one place, used by every runner.

The controller's side reads ``[model]`` (the spring it assumes and the envelope it promises),
never ``[plant]``'s stiffness, which is the emulator's truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtforce.core.config import Config
from rtforce.core.physics import DiscretePlant, configured_plant
from rtforce.laws import impedance_coefficients, loop_parameters
from rtforce.stiffness import estimator_parameters

__all__ = ["ControlSystem", "bang_bang_voltage", "build_system"]


def bang_bang_voltage(config: Config, plant: DiscretePlant, k_env: float | None = None) -> float:
    """The configured bang-bang magnitude, or "auto": one sample moves the force by band/2.

    At 1 kHz a full 12 V moves the force about 8.7 N per sample at 1000 N/rad, far more than the
    band; the automatic value is sized to the loop rate, the band and the spring ``k_env`` (N/rad,
    default ``[model] k_env``) instead (about 1.4 V at 1 kHz and 1000 N/rad). In the loop the
    automatic magnitude follows the layer's stiffness sample by sample (:mod:`rtforce.laws`).
    """
    value = config.hybrid.bang_bang_voltage
    if value != "auto":
        return float(value)
    spring = config.model.k_env if k_env is None else k_env
    per_volt = spring * _steady_increment_per_volt(plant)
    return min((config.hybrid.band / 2.0) / per_volt, config.drive.voltage_limit)


def _steady_increment_per_volt(plant: DiscretePlant) -> float:
    """Theta increment per sample under a constant 1 V, once the fast states have settled."""
    af, bf = plant.ad[1:, 1:], plant.bd[1:]
    z_steady = np.linalg.solve(np.eye(2) - af, bf)
    return float(plant.ad[0, 1:] @ z_steady + plant.bd[0])


@dataclass(frozen=True)
class ControlSystem:
    """Everything numeric that follows from a Config."""

    config: Config
    plant: DiscretePlant
    loop: np.ndarray
    bang_bang_voltage: float

    @property
    def ts(self) -> float:
        return self.config.loop.ts

    @property
    def window_samples(self) -> int:
        return round(self.config.reference.window / self.ts)

    @property
    def force_per_volt(self) -> float:
        """Force change per sample under 1 V at the assumed spring, fast states settled (N/V)."""
        return self.config.model.k_env * _steady_increment_per_volt(self.plant)

    @property
    def softest_force_per_volt(self) -> float:
        """Force change per sample under 1 V at the softest spring of the envelope (N/V): the
        least a command can be sure to move the force, whatever the spring turns out to be."""
        return self.config.model.k_env_range[0] * _steady_increment_per_volt(self.plant)

    def impedance(self, mass: float, spring: float, damper: float) -> np.ndarray:
        return impedance_coefficients(mass, spring, damper, self.ts)


def build_system(config: Config, *, hybrid: bool | None = None) -> ControlSystem:
    """Discretize the plant at the loop rate and pack the loop parameters."""
    ts = config.loop.ts
    plant = configured_plant(config)
    vbb = bang_bang_voltage(config, plant)
    model, sensor = config.model, config.sensor
    estimator = estimator_parameters(
        ts=ts,
        memory=model.estimator_memory,
        force_noise_std=sensor.force_noise_std,
        force_resolution=sensor.force_resolution,
        position_resolution=sensor.position_resolution,
        trust_rel_std=model.trust_rel_std,
        k_prior=model.k_env,
    )
    loop = loop_parameters(
        kp=config.pi.kp,
        ki=config.pi.ki,
        ts=ts,
        voltage_limit=config.drive.voltage_limit,
        tracking_time=config.pi.tracking_time,
        hybrid=config.hybrid.enabled if hybrid is None else hybrid,
        band=config.hybrid.band,
        margin=config.hybrid.margin,
        bang_bang_voltage=None if config.hybrid.bang_bang_voltage == "auto" else vbb,
        k_range=model.k_env_range,
        steady_increment_per_volt=_steady_increment_per_volt(plant),
        estimator=estimator,
        plant_ad=plant.ad,
        plant_bd=plant.bd,
    )
    return ControlSystem(config=config, plant=plant, loop=loop, bang_bang_voltage=vbb)
