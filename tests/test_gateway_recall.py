"""The gateway's supervisor recalls certified gains from its gain memory (no processes here):
the windows it plans, given the windows the loop measured."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.gain_memory import GainMemory, MemoryEntry, save_memory
from rtforce.gateway.windows import EVENTS_KEPT, WindowPlanner
from rtforce.protocol import Segment, SegmentResult

FILE_GAINS = (0.01, 0.1, 9.263)  # the gains file's, certified at the prior 1000 N/rad
SOFT = (0.02, 0.2, 12.0)
STIFF = (0.01, 7.6, 21.6)


def _entry(gains, k_lo: float, k_hi: float, k_tuned: float) -> MemoryEntry:
    mass, spring, damper = gains
    verdict = {
        "accepted": True, "status": "certified", "reason": "test", "k_lo": k_lo, "k_hi": k_hi,
        "mass": mass, "spring": spring, "damper": damper, "spectral_radius": 0.99, "rho": 0.9999,
        "gamma": 2.0, "modulus_margin": 0.5, "gain_margin": 2.0, "phase_margin_deg": 30.0,
        "solve_ms": 1.0, "p_digest": "sha256:00",
    }  # fmt: skip
    return MemoryEntry.from_verdict(verdict, k_tuned, 900.0)


class _Link:
    """The controller's end of the pipe: keeps the segments sent."""

    def __init__(self) -> None:
        self.sent: list[Segment] = []

    def send(self, message: Segment) -> None:
        self.sent.append(message)


def _at_once(work) -> object:
    """Run a re-tune at once (the service runs it on a thread): the tests stay deterministic."""
    work()
    return lambda: False


def _planner(memory: GainMemory | None) -> tuple[WindowPlanner, _Link]:
    link = _Link()
    planner = WindowPlanner(Config(), FILE_GAINS, link, memory, start_work=_at_once)
    planner.fill()
    return planner, link


def _measured(planner: WindowPlanner, segment: Segment, k_env: float) -> SegmentResult:
    """A whole window of ``segment`` on a spring of ``k_env`` N/rad, as the controller hands it over."""
    n = segment.samples
    reference = np.full(n, 10.0)
    start = (segment.tag - 1) * n
    return SegmentResult(
        segment, start, reference, reference.copy(), reference / k_env, np.zeros(n), np.zeros(n, np.int8),
        np.ones(n, bool), k_estimate=np.full(n, k_env), k_estimate_std=np.full(n, 0.5),
    )  # fmt: skip


def _run_windows(planner: WindowPlanner, link: _Link, springs: list[float]) -> list[tuple]:
    """Hand over one measured window per spring (oldest queued first); the gains of every window sent."""
    for index, k_env in enumerate(springs):
        planner.scored(_measured(planner, link.sent[index], k_env))
    return [segment.gains for segment in link.sent]


def test_without_a_memory_the_gains_never_change():
    planner, link = _planner(None)
    assert _run_windows(planner, link, [1000.0, 3000.0, 3000.0]) == [FILE_GAINS] * 5
    assert "events" not in planner.summary


def test_a_stiffer_spring_recalls_its_certified_gains_from_the_next_window_planned():
    memory = GainMemory()
    memory.remember(_entry(STIFF, 2625.0, 3375.0, 3000.0))
    planner, link = _planner(memory)
    gains = _run_windows(planner, link, [1000.0, 3000.0, 3000.0, 3000.0])
    # windows 1 and 2 were queued with the file's gains; 3 was planned after window 1 (1000: inside
    # the interval they are certified over); 4, planned after window 2 measured 3000, runs the entry's
    assert gains == [FILE_GAINS, FILE_GAINS, FILE_GAINS, STIFF, STIFF, STIFF]
    kinds = [e["kind"] for e in planner.events]
    assert kinds == ["certified", "change_detected", "recalled", "gains_applied"]
    certified, detected, recalled, applied = planner.events
    assert (
        certified["gains"] == list(FILE_GAINS)
        and certified["interval"][0] < 1000.0 < certified["interval"][1]
    )
    assert detected["window"] == 2 and detected["k_estimate"] == 3000.0
    assert detected["interval"] == certified["interval"]
    assert recalled["gains"] == list(STIFF) and recalled["interval"] == [2625.0, 3375.0]
    assert applied == {
        "window": 4,
        "kind": "gains_applied",
        "gains": list(STIFF),
        "interval": [2625.0, 3375.0],
    }
    assert planner.summary["gains"] == list(STIFF)
    sent = link.sent[3]
    assert sent.impedance == WindowPlanner(Config(), STIFF, _Link()).impedance  # coefficients of its gains


@pytest.mark.slow
def test_a_return_recalls_the_entry_of_that_environment_and_one_beyond_the_envelope_keeps_the_gains():
    memory = GainMemory()
    memory.remember(_entry(STIFF, 2625.0, 3375.0, 3000.0))
    memory.remember(_entry(SOFT, 750.0, 1250.0, 1000.0))
    planner, link = _planner(memory)
    gains = _run_windows(planner, link, [1000.0, 1000.0, 3000.0, 3000.0, 8000.0, 8000.0, 1000.0])
    # each window's estimate chooses the gains of the window planned after it, two ahead; 1000 is
    # inside the interval the file's gains are certified over, so they stay until 3000
    assert gains[:6] == [FILE_GAINS, FILE_GAINS, FILE_GAINS, FILE_GAINS, STIFF, STIFF]
    assert gains[6:8] == [STIFF, STIFF]  # 8000 N/rad: no entry covers it, the running gains stay
    refused = [e for e in planner.events if e["kind"] == "retune_refused"]
    assert refused and all(e["k_estimate"] == 8000.0 for e in refused)  # beyond the envelope
    assert gains[8] == SOFT  # back to 1000, which STIFF does not cover: SOFT's entry is recalled
    applied = [e["window"] for e in planner.events if e["kind"] == "gains_applied"]
    assert applied == [5, 9]


@pytest.mark.slow
def test_a_spring_no_entry_covers_is_re_tuned_certified_and_remembered():
    """An empty memory, the spring 3000 N/rad: the planner re-tunes for the estimate (the PSO at
    3000, the interval certificate around it), as ``hil --adapt`` does, and runs the new gains."""
    memory = GainMemory()
    planner, link = _planner(memory)
    gains = _run_windows(planner, link, [3000.0, 3000.0, 3000.0])
    kinds = [e["kind"] for e in planner.events]
    assert kinds == ["certified", "change_detected", "retuned", "gains_applied"]
    retuned = planner.events[2]
    assert (
        retuned["k_estimate"] == pytest.approx(3000.0)
        and retuned["interval"][0] < 3000.0 < retuned["interval"][1]
    )
    # windows 1 and 2 were queued with the file's gains; 3 is planned after window 1 measured 3000
    assert gains[:2] == [FILE_GAINS] * 2 and gains[2] == tuple(retuned["gains"]) != FILE_GAINS
    assert planner.events[3]["window"] == 3
    entry = memory.recall(3000.0)
    assert entry is not None and entry.certificate["accepted"] is True and entry.gains == gains[2]


def test_the_status_keeps_only_the_most_recent_events():
    memory = GainMemory()
    memory.remember(_entry(STIFF, 2625.0, 3375.0, 3000.0))
    memory.remember(_entry(SOFT, 750.0, 1250.0, 1000.0))
    planner, link = _planner(memory)
    _run_windows(planner, link, [1000.0, 1000.0, 3000.0, 3000.0] * 20)  # 40 switches, 3 events each
    assert len(planner.events) == EVENTS_KEPT and planner.summary["events"] is planner.events
    assert planner.events[-1]["kind"] == "gains_applied"


def test_an_estimate_inside_the_running_interval_changes_nothing():
    memory = GainMemory()
    memory.remember(_entry(SOFT, 750.0, 1250.0, 1000.0))
    planner, link = _planner(memory)
    lo, hi = planner.running.k_lo, planner.running.k_hi  # the file's gains, certified around 1000
    _run_windows(planner, link, [1000.0, (lo + 1000.0) / 2, (hi + 1000.0) / 2, 1000.0])
    assert [e["kind"] for e in planner.events] == ["certified"]
    assert [segment.gains for segment in link.sent] == [FILE_GAINS] * 6


# --- end to end: the gateway service against the plant emulator, over the hub ------------------

_GATEWAY_TOML = """[loop]
rate_hz = 200.0
[plant]
k_env = 3000.0
[gateway]
bus = "{spec}"
bitrate = 500000
gains_file = "gains.json"
gain_memory = "memory.json"
log_dir = "logs"
status_file = "run/status.json"
status_interval = 0.2
supervisor = true
"""


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rtforce.cli.main", *args], capture_output=True, text=True, timeout=600
    )


def _memory_for(config: Path, gains: str, k_lo: float, k_hi: float, path: Path) -> None:
    """A gain memory of one entry: ``gains`` with the interval gate's verdict over [k_lo, k_hi]."""
    result = _cli("check-gains", "--gains", gains, "--k-env-range", f"{k_lo},{k_hi}", "--config", str(config),
                  "--json")  # fmt: skip
    assert result.returncode == 0, result.stderr
    memory = GainMemory()
    memory.remember(MemoryEntry.from_verdict(json.loads(result.stdout), 3000.0, math.nan, source="test"))
    save_memory(memory, path)


def _status(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None


def _after_certified(events: list[dict]) -> list[dict]:
    """The events after the start's ``certified`` (the gains file's gains over an interval around
    the prior, when the gate certifies one at this loop rate)."""
    return events[1:] if events and events[0]["kind"] == "certified" else events


def _run_gateway(tmp_path: Path, memory_entry: str | None, done) -> tuple[dict, str, str]:
    """The gateway (gains file B = 50, certified at the prior 1000) against the plant emulator on a
    3000 N/rad spring, its memory holding ``memory_entry`` (gains certified over [2500, 3500]) or
    nothing, until ``done(status)``; (the last status, stdout, stderr)."""
    from bus.hub import Hub

    with Hub(fifo_priority=85) as hub:
        config = tmp_path / "gateway.toml"
        config.write_text(_GATEWAY_TOML.format(spec=hub.spec))
        certified = _cli("certify", "--gains", "0.01,0.1,50", "--config", str(config), "--out",
                         str(tmp_path / "gains.json"))  # fmt: skip
        assert certified.returncode == 0, certified.stderr
        if memory_entry is None:
            save_memory(GainMemory(), tmp_path / "memory.json")
        else:
            _memory_for(config, memory_entry, 2500.0, 3500.0, tmp_path / "memory.json")
        plant = subprocess.Popen([sys.executable, "-m", "firmware_model", "--bus", hub.spec, "--config",
                                  str(config)], stdin=subprocess.DEVNULL)  # fmt: skip
        gateway = subprocess.Popen(
            [sys.executable, "-m", "rtforce.cli.main", "gateway", "--config", str(config)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        status_file, status = tmp_path / "run" / "status.json", None
        try:
            deadline = time.monotonic() + 300.0
            while gateway.poll() is None and time.monotonic() < deadline:
                status = _status(status_file)
                # at a window's start the force is at rest and the estimate waits to be confirmed
                if status and done(status) and (status.get("estimate") or {}).get("trusted") == 1:
                    break
                time.sleep(0.2)
        finally:
            for process in (gateway, plant):
                if process.poll() is None:
                    process.send_signal(signal.SIGTERM)
                    process.wait(60)
        out, err = gateway.communicate()
    assert status is not None, err
    if status["state"] != "running":  # a stall of this shared host may stop it first: say so
        pytest.fail(f"the gateway stopped before the change: {status.get('exit')}; {err[-2000:]}")
    assert status["estimate"]["k_env"] == pytest.approx(3000.0, rel=0.01)
    return status, out, err


@pytest.mark.slow
def test_the_gateway_runs_the_gains_it_recalls_for_the_spring_it_measures(tmp_path):
    """The memory holds B = 80 certified over [2500, 3500]: the loop ends up running B = 80."""
    status, out, _ = _run_gateway(
        tmp_path, "0.01,0.1,80", lambda status: (status.get("telemetry") or {}).get("damper") == 80.0
    )
    assert "gain memory: " in out and "entries certified over [2500, 3500]" in out
    supervisor = status["supervisor"]
    events = _after_certified(supervisor["events"])
    assert [e["kind"] for e in events] == ["change_detected", "recalled", "gains_applied"]
    assert events[1]["k_estimate"] == pytest.approx(3000.0, rel=0.01)
    assert supervisor["gains"] == [0.01, 0.1, 80.0] and status["telemetry"]["damper"] == 80.0
