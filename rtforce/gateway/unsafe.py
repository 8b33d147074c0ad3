"""Settings a simulation may use but a gateway on a real drive must not run without being told to.

``rtforce gateway`` (and ``--check``) refuses a configuration for which :func:`unsafe_settings`
lists anything, unless ``--allow-unsafe``; the status file then lists them under ``unsafe``.
"""

from __future__ import annotations

from bus.frames import signal_facts
from rtforce.core.config import Config

__all__ = ["MAX_SILENCE_S", "unsafe_settings"]

#: Longest a safety timeout may let the drive run on without fresh frames (s).
MAX_SILENCE_S = 0.1


def unsafe_settings(config: Config) -> list[str]:
    """What in ``config`` switches a protection off or puts a limit beyond the drive; [] when none."""
    found = []
    if not config.hybrid.enabled:
        found.append("[hybrid] enabled = false: the bang-bang safety layer is off")
    drive = config.drive
    if drive.voltage_limit > drive.rated_voltage:
        found.append(
            f"[drive] voltage_limit = {drive.voltage_limit:g} V: beyond the drive's rating "
            f"([drive] rated_voltage = {drive.rated_voltage:g} V)"
        )
    force_frame = signal_facts("ForceMeasurement", "force")
    if config.safety.force_limit >= force_frame.maximum:
        found.append(
            f"[safety] force_limit = {config.safety.force_limit:g} N: no limit within what the "
            f"ForceMeasurement frame carries ({force_frame.maximum:g} N)"
        )
    if config.safety.band_excursion == 0.0:
        found.append("[safety] band_excursion = 0: the band excursion stop is off")
    if config.safety.comm_quality_min == 0.0:
        found.append("[safety] comm_quality_min = 0: the communication quality stop is off")
    found += _timeouts(config)
    return found


def _timeouts(config: Config) -> list[str]:
    found = []
    for key, periods in (
        ("[runtime] force_timeout_periods", config.runtime.force_timeout_periods),
        ("[firmware] watchdog_periods", config.firmware.watchdog_periods),
    ):
        seconds = periods * config.loop.ts
        if seconds > MAX_SILENCE_S:
            found.append(
                f"{key} = {periods}: {seconds * 1e3:g} ms without frames before the safe state "
                f"(at most {MAX_SILENCE_S * 1e3:g} ms)"
            )
    return found
