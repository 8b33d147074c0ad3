"""Nothing lost when the supervisor dies: SIGKILL the top-level ``rtforce hil`` mid-run; its
children stop (no orphan, the bus goes quiet), and the record up to a second before the kill
is on disk, marked partial. Also the parent watch of rtforce.core.lifeline alone."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bus.codec import FrameCodec
from rtforce.core import lifeline

RUN_BEFORE_KILL_S = 3.0
RECORD_LAG_S = 1.0  # issue 14: a SIGKILL leaves everything up to 1 s before it


def test_the_parent_watch_signals_once_the_parent_id_changes() -> None:
    received = threading.Event()
    previous = signal.signal(signal.SIGUSR1, lambda *_: received.set())
    try:
        watcher = threading.Thread(
            target=lifeline._watch, args=(os.getppid() + 1_000_000, signal.SIGUSR1, 0.01), daemon=True
        )
        watcher.start()
        watcher.join(5.0)
        time.sleep(0.05)  # the handler runs in the main thread between bytecodes
        assert received.is_set() and not watcher.is_alive()
    finally:
        signal.signal(signal.SIGUSR1, previous)


def test_the_parent_watch_is_silent_while_the_parent_lives() -> None:
    received = threading.Event()
    previous = signal.signal(signal.SIGUSR1, lambda *_: received.set())
    try:
        watcher = threading.Thread(
            target=lifeline._watch, args=(os.getppid(), signal.SIGUSR1, 0.01), daemon=True
        )
        watcher.start()
        watcher.join(0.3)
        assert watcher.is_alive() and not received.is_set()
    finally:
        signal.signal(signal.SIGUSR1, previous)


# --- SIGKILL of rtforce hil ------------------------------------------------------------------
def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's reaper may be slow to collect it)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _start_hil(out: Path, bus: str, duration: float) -> subprocess.Popen:
    command = [sys.executable, "-m", "rtforce.cli.main", "hil", "--mode", "lockstep", "--bus", bus,
               "--duration", str(duration), "--report", str(out)]  # fmt: skip
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _partial_report(out: Path) -> dict:
    try:
        return json.loads((out / "report.json").read_text())
    except (OSError, ValueError):
        return {}


def _kill_after_running(hil: subprocess.Popen, out: Path) -> tuple[float, dict]:
    """Wait until the loop runs (the partial report counts samples), let it run, SIGKILL it."""
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        known = _partial_report(out)
        if known.get("samples", 0) > 0 and known.get("processes", {}).get("controller"):
            break
        assert hil.poll() is None, hil.stderr.read() if hil.stderr else ""
        time.sleep(0.1)
    else:
        pytest.fail("the run did not start within 120 s")
    time.sleep(RUN_BEFORE_KILL_S)
    killed_at = time.time()
    hil.send_signal(signal.SIGKILL)
    hil.wait(10.0)
    return killed_at, known["processes"]


def _assert_children_gone(processes: dict) -> None:
    children = [processes["plant"], processes["controller"]]
    deadline = time.monotonic() + 10.0
    while any(_running(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [pid for pid in children if _running(pid)], f"orphans left: {processes}"


def _assert_record_kept(out: Path, killed_at: float) -> None:
    report = _partial_report(out)
    assert report["partial"] is True and report["samples"] > 0
    with (out / "traces.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    rate = report["rate_hz"]
    assert len(rows) >= 2.0 * rate, f"{len(rows)} rows"
    assert [int(r["sample"]) for r in rows] == list(range(len(rows)))
    stamps = []
    for line in (out / "bus.log").read_text().splitlines():
        if line.startswith("("):
            stamps.append(float(line[1 : line.index(")")]))
    assert stamps and killed_at - max(stamps) <= RECORD_LAG_S
    # every command logged up to a second before the kill has its cycle in traces.csv
    codec = FrameCodec()
    command_id = f"{codec.message('VoltageCommand').frame_id:03X}#"
    early_commands = sum(
        1
        for line in (out / "bus.log").read_text().splitlines()
        if f" {command_id}" in line and float(line[1 : line.index(")")]) <= killed_at - RECORD_LAG_S
    )
    assert len(rows) >= early_commands - 10


@pytest.mark.slow
def test_sigkill_of_hil_on_the_local_bus_leaves_no_orphan_and_the_record(tmp_path: Path) -> None:
    out = tmp_path / "run"
    hil = _start_hil(out, "auto", duration=600.0)
    try:
        killed_at, processes = _kill_after_running(hil, out)
    finally:
        if hil.poll() is None:
            hil.kill()
    _assert_children_gone(processes)
    _assert_record_kept(out, killed_at)


def _frames_on(spec: str, seconds: float) -> int:
    from bus.transport import open_bus

    bus = open_bus(spec)
    try:
        count, end = 0, time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if bus.recv(timeout=left) is not None:
                count += 1
        return count
    finally:
        bus.shutdown()


@pytest.mark.slow
def test_sigkill_of_hil_on_an_outside_hub_quiets_the_bus_and_the_next_run_starts(tmp_path: Path) -> None:
    from bus.hub import Hub

    with Hub() as hub:
        out = tmp_path / "killed"
        hil = _start_hil(out, hub.spec, duration=600.0)
        try:
            killed_at, processes = _kill_after_running(hil, out)
        finally:
            if hil.poll() is None:
                hil.kill()
        _assert_children_gone(processes)
        _assert_record_kept(out, killed_at)
        assert _frames_on(hub.spec, 1.0) == 0  # the plant stopped sending
        again = tmp_path / "next"
        rerun = _start_hil(again, hub.spec, duration=1.0)
        _, stderr = rerun.communicate(timeout=240)
        assert rerun.returncode == 0, stderr
        report = json.loads((again / "report.json").read_text())
        assert report["partial"] is False and report["faults"] == [] and report["samples"] == 1000
