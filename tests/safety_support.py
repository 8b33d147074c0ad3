"""Helpers of the fault-injection HIL tests: run ``rtforce hil`` with faults, find its processes,
read its outputs back, and record each measured reaction for docs/safety.md.

``record(...)`` prints one JSON line per measurement and, when ``RTFORCE_SAFETY_OUT`` names a
file, appends it there; ``benchmarks/safety_table.py`` runs the tests that way and renders
the table.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from bus.codec import FrameCodec
from tests.hil_support import cantools_decode, read_report

FAST_TOML = """
# the reaction times under test: 3 periods (the defaults are 10, see docs/safety.md)
[runtime]
force_timeout_periods = 3
[firmware]
watchdog_periods = 3
"""
# Only the reaction under test at 3 periods, the other side's limit at 1000 (as configs/shared-host.toml):
# a stall of the node that is not under test then does not end the run before the fault comes.
DRIVE_UNDER_TEST_TOML = "[runtime]\nforce_timeout_periods = 1000\n[firmware]\nwatchdog_periods = 3\n"
CONTROLLER_UNDER_TEST_TOML = "[runtime]\nforce_timeout_periods = 3\n[firmware]\nwatchdog_periods = 1000\n"
_CODEC = FrameCodec()


def record(row: str, **values: Any) -> dict:
    """One measured reaction: ``row`` names the line of the safety table."""
    entry = {"row": row, **values}
    line = json.dumps(entry, sort_keys=True, default=str)
    print(f"SAFETY {line}")
    target = os.environ.get("RTFORCE_SAFETY_OUT")
    if target:
        with open(target, "a", encoding="utf-8") as handle:
            handle.write(line + "\n")
    return entry


def hil_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtforce.cli.main", "hil", *args]


def start_hil(*args: str) -> subprocess.Popen:
    return subprocess.Popen(hil_command(*args), stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def run_bus_spec(process: subprocess.Popen) -> str:
    """The bus of a starting ``rtforce hil --bus auto|hub`` run, read from its progress lines:
    its private local bus (``local:DIR``), its hub (``remote:URL``), or vcan0 where it exists."""
    from tests.vcan_support import VCAN_CHANNEL, have_vcan

    if have_vcan():
        return f"socketcan:{VCAN_CHANNEL}"  # auto: vcan0, which hil does not announce
    for line in process.stderr:
        if "private local bus in " in line:
            return "local:" + line.split("private local bus in ", 1)[1].strip()
        if "python-can-remote hub on" in line:
            return "remote:" + line.split("hub on ")[1].split()[0]  # ws://127.0.0.1:PORT/TOKEN
    raise AssertionError("rtforce hil named no bus before it ended")


def wait_for_loop(process: subprocess.Popen, timeout: float = 120.0) -> None:
    """Block until the controller of ``rtforce hil`` runs its loop (its heartbeat on the run's
    bus says ``running``), or the run has ended already (a stall tripped it and ``rtforce hil``
    closed its bus): the caller's fault then finds nothing to act on, and it tries again."""
    from bus.codec import FrameReceiver
    from bus.errors import BusError
    from bus.transport import open_bus

    deadline = time.monotonic() + timeout
    try:
        bus = open_bus(run_bus_spec(process))
    except (BusError, can.CanError, OSError):
        return  # the run's bus is gone already: it ended before its loop was seen running
    try:
        status = FrameReceiver(["ControllerStatus"])
        while time.monotonic() < deadline:
            try:
                msg = bus.recv(timeout=0.5)
            except can.CanOperationError:
                return  # the hub is gone: the run ended before its loop was seen running
            if msg is None and process.poll() is not None:
                return  # the run ended (its local bus just goes quiet)
            frame = status.accept(msg) if msg is not None else None
            if frame is not None and str(frame.signals["state"]) == "running":
                return
    finally:
        bus.shutdown()
    raise AssertionError("the controller never ran its loop")


def children(pid: int) -> dict[int, str]:
    """Child processes of ``pid``: {pid: command line}."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            command = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found[int(entry)] = command
    return found


def child_pid(parent: int, fragment: str, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid, command in children(parent).items():
            if fragment in command:
                return pid
        time.sleep(0.05)
    raise AssertionError(f"no child process of {parent} runs {fragment!r}")


def finish(process: subprocess.Popen, timeout: float = 120.0) -> tuple[int, str]:
    _, err = process.communicate(timeout=timeout)
    return process.returncode, err


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    status = Path(f"/proc/{pid}/stat")
    return status.exists() and status.read_text().rsplit(")", 1)[1].split()[0] != "Z"


def bus_frames(log: Path) -> list[tuple[float, str, dict[str, Any]]]:
    """Every frame of bus.log that the DBC defines: (time, name, signals); others as ('?', {})."""
    out = []
    for msg in can.LogReader(str(log)):
        try:
            message = _CODEC.database.get_message_by_frame_id(msg.arbitration_id)
            signals = message.decode(bytes(msg.data), decode_choices=True)
            out.append((msg.timestamp, message.name, signals))
        except (KeyError, ValueError, Exception):  # foreign IDs, damaged payloads
            out.append((msg.timestamp, "?", {}))
    return out


def check_record(folder: Path, *, foreign_on_the_wire: bool = False) -> dict:
    """The record of a run is complete and valid: report.json parses, its cycle count equals
    the samples it records and the rows of traces.csv; bus.log parses with python-can's
    LogReader and with ``cantools decode``."""
    report = read_report(folder)
    with (folder / "traces.csv").open() as handle:
        rows = sum(1 for _ in handle) - 1
    assert report["cycles"] == report["samples"] == rows, (report["cycles"], report["samples"], rows)
    frames = list(can.LogReader(str(folder / "bus.log")))
    assert frames, "empty bus.log"
    decoded = cantools_decode(folder / "bus.log")
    assert len(decoded.splitlines()) >= len(frames)
    if not foreign_on_the_wire:
        assert "Unknown frame id" not in decoded
    return report


def traces(folder: Path) -> dict[str, np.ndarray]:
    import csv

    with (folder / "traces.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    return {
        "force": np.array([float(r["force"]) for r in rows]),
        "reference": np.array([float(r["reference"]) for r in rows]),
        "command": np.array([float(r["command"]) for r in rows]),
        "mode": np.array([r["mode"] for r in rows]),
        "fresh": np.array([r["fresh"] == "1" for r in rows]),
    }


def blind_tail(folder: Path) -> int:
    """Cycles at the end of the run without a fresh frame (each commanded 0 V)."""
    fresh = traces(folder)["fresh"]
    last = int(np.flatnonzero(fresh)[-1]) if fresh.any() else -1
    return len(fresh) - 1 - last


def interrupt(process: subprocess.Popen, sig: int) -> float:
    """Send ``sig`` to ``rtforce hil``; the wall-clock time it was sent (bus.log's clock)."""
    sent = time.time()
    process.send_signal(sig)
    return sent


SIGNALS = {"SIGINT": signal.SIGINT, "SIGTERM": signal.SIGTERM}
