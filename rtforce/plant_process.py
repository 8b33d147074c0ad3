"""The plant emulator as its own process (``python -m firmware_model``), as ``hil`` and ``bench`` run it.

The child runs in its own session, so a terminal's Ctrl-C reaches only the parent, which stops
the plant in order (SIGTERM: 0 V applied and a final 'stopped' status). It is told the parent's
pid and stops the same way when the parent dies (:mod:`rtforce.core.lifeline`): a supervisor
killed with SIGKILL leaves no plant sending on the bus.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

__all__ = ["start_plant_process", "stop_plant_process"]

DEFAULT_STOP_TIMEOUT_S = 15.0


def start_plant_process(
    spec: str,
    config_file: Path,
    *,
    mode: str = "realtime",
    report_json: Path | None = None,
    dbc: Path | None = None,
    faults: str | None = None,
) -> subprocess.Popen:
    """Start the plant emulator on the bus ``spec`` with the TOML configuration ``config_file``.

    ``report_json``: where it writes its counters when it stops; ``dbc``: frame definitions
    (default: the shipped bus/rtforce.dbc); ``faults``: a bus.faults SPEC for the plant's bus.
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
    return subprocess.Popen(command, start_new_session=True, stdin=subprocess.DEVNULL)


def stop_plant_process(process: subprocess.Popen, timeout_s: float = DEFAULT_STOP_TIMEOUT_S) -> int:
    """SIGTERM, then after ``timeout_s`` seconds SIGKILL; the exit status."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode
