"""The drive's arithmetic, shared by the offline simulator and the drive firmware.

What the drive does to a command (limit, slew) and what a finite resolution does to a command or
a reading. Compiled with numba so the simulator's inner loop and the plant emulator run the same
code, and a lockstep run over the bus reproduces the simulation to the last bit.
"""

from __future__ import annotations

import math

import numpy as np

from rtforce.core.jit import njit
from rtforce.core.physics import plant_step

__all__ = ["compile_now", "drive_voltage", "quantize"]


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
    """Round to a resolution (a sensor's, or the drive's command step); ``step <= 0``: unchanged."""
    if step > 0.0:
        return round(value / step) * step
    return value


def compile_now() -> None:
    """Compile the functions above and :func:`~rtforce.core.physics.plant_step` (numba compiles on
    first call: ~50 ms each, not in a tick)."""
    drive_voltage(0.0, 0.0, 1.0, 0.0)
    quantize(0.0, 0.0)
    plant_step(np.eye(3), np.zeros(3), np.zeros(3), 0.0)
