"""Arithmetic shared by the offline simulator and the plant-emulator process.

Compiled with numba so the simulator's inner loop and the emulator run the same code, and a
lockstep run over the bus reproduces the simulation to the last bit.
"""

from __future__ import annotations

import math

import numpy as np

from rtforce.jit import njit

__all__ = ["compile_now", "drive_voltage", "plant_step", "quantize"]


@njit
def drive_voltage(command: float, previous: float, limit: float, max_step: float) -> float:
    """Voltage the drive applies: the command limited to +-limit and slewed by <= max_step per sample.

    A non-finite command is treated as 0 V. ``max_step <= 0`` disables the slew limit.
    """
    if not math.isfinite(command):
        command = 0.0
    if command > limit:
        command = limit
    elif command < -limit:
        command = -limit
    if max_step > 0.0:
        if command > previous + max_step:
            command = previous + max_step
        elif command < previous - max_step:
            command = previous - max_step
    return command


@njit
def quantize(value: float, step: float) -> float:
    """Round to the sensor's resolution; ``step <= 0`` means no quantization."""
    if step > 0.0:
        return round(value / step) * step
    return value


@njit
def plant_step(ad: np.ndarray, bd: np.ndarray, x: np.ndarray, voltage: float) -> None:
    """x <- ad @ x + bd * voltage, in place, in a fixed order: simulator and emulator agree bit for bit."""
    x0, x1, x2 = x[0], x[1], x[2]
    x[0] = ad[0, 0] * x0 + ad[0, 1] * x1 + ad[0, 2] * x2 + bd[0] * voltage
    x[1] = ad[1, 0] * x0 + ad[1, 1] * x1 + ad[1, 2] * x2 + bd[1] * voltage
    x[2] = ad[2, 0] * x0 + ad[2, 1] * x1 + ad[2, 2] * x2 + bd[2] * voltage


def compile_now() -> None:
    """Compile the functions above (numba compiles on first call: ~50 ms each, not in a tick)."""
    drive_voltage(0.0, 0.0, 1.0, 0.0)
    quantize(0.0, 0.0)
    plant_step(np.eye(3), np.zeros(3), np.zeros(3), 0.0)
