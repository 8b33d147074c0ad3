"""The plant emulator as its own process (``python -m firmware_model``), as ``hil`` and ``bench`` run it.

The child runs in its own session, so a terminal's Ctrl-C reaches only the parent, which stops
the plant in order (SIGTERM: 0 V applied and a final 'stopped' status). It is told the parent's
pid and stops the same way when the parent dies (:mod:`rtforce.core.lifeline`): a supervisor
killed with SIGKILL leaves no plant sending on the bus.

With ``profile_clock=True`` the plant's ``[plant] k_env_schedule`` follows the run's profile
clock, which the parent tells it over the plant's stdin (:func:`tell_profile_clock`): a pipe
private to the two, so the controller side never learns the truth.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

__all__ = ["start_plant_process", "stop_plant_process", "tell_profile_clock"]

DEFAULT_STOP_TIMEOUT_S = 15.0


def start_plant_process(
    spec: str,
    config_file: Path,
    *,
    mode: str = "realtime",
    report_json: Path | None = None,
    dbc: Path | None = None,
    faults: str | None = None,
    profile_clock: bool = False,
) -> subprocess.Popen:
    """Start the plant emulator on the bus ``spec`` with the TOML configuration ``config_file``.

    ``report_json``: where it writes its counters when it stops; ``dbc``: frame definitions
    (default: the shipped bus/rtforce.dbc); ``faults``: a bus.faults SPEC for the plant's bus;
    ``profile_clock``: its schedule follows what :func:`tell_profile_clock` sends (held at the
    profile's start until then), instead of its own clock.
    """
    command = [
        sys.executable, "-m", "firmware_model", "--bus", spec, "--mode", mode, "--config", str(config_file),
        "--parent-pid", str(os.getpid()),
    ]  # fmt: skip
    if report_json is not None:
        command += ["--report-json", str(report_json)]
    if dbc is not None:
        command += ["--dbc", str(dbc)]
    if faults:
        command += ["--faults", faults]
    if profile_clock:
        command.append("--profile-clock")
    stdin = subprocess.PIPE if profile_clock else subprocess.DEVNULL
    return subprocess.Popen(command, start_new_session=True, stdin=stdin)


def tell_profile_clock(process: subprocess.Popen, profile_sample: int, end_sample: int) -> bool:
    """Tell a plant started with ``profile_clock=True``: the run's profile is at ``profile_sample``
    now and runs to ``end_sample`` (samples), then rests. False when the plant is gone."""
    if process.stdin is None:
        raise ValueError("the plant was started without a profile clock")
    try:
        process.stdin.write(f"{int(profile_sample)} {int(end_sample)}\n".encode())
        process.stdin.flush()
    except (BrokenPipeError, OSError, ValueError):
        return False
    return True


def stop_plant_process(process: subprocess.Popen, timeout_s: float = DEFAULT_STOP_TIMEOUT_S) -> int:
    """SIGTERM, then after ``timeout_s`` seconds SIGKILL; the exit status."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    if process.stdin is not None:
        with contextlib.suppress(OSError):
            process.stdin.close()
    return process.returncode
