"""Drive firmware arithmetic shared by the offline simulator and the plant-emulator process.

Compiled with numba so the simulator's inner loop and the emulator run the same code.
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["drive_voltage", "quantize"]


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
