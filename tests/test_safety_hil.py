"""The safety case, end to end: each fault injected into a real ``rtforce hil`` run on the default
bus (vcan0 where it exists, else the private local bus; plant emulator, controller and supervisor
as separate processes), its detection, its reaction, the
reaction measured (``record``: docs/safety.md is made from these), and a complete record.

Real time on this shared 2-core VM: the hypervisor stalls every process now and then, and with
3-period limits such a stall can end a run before the fault is injected. Such a run stopped
safely, on a trip a stall causes, but its check was not made: the test runs again (a few times)
for a run that reaches the fault, and else skips naming each stall (tests/stall_support.py).
A run that neither reaches the fault nor stops on such a trip fails.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from rtforce.core.config import Config
from tests.hil_support import read_traces, rtforce
from tests.safety_support import (
    CONTROLLER_UNDER_TEST_TOML,
    DRIVE_UNDER_TEST_TOML,
    FAST_TOML,
    alive,
    blind_tail,
    bus_frames,
    check_record,
    child_pid,
    finish,
    interrupt,
    record,
    start_hil,
    traces,
    wait_for_loop,
)
from tests.stall_support import STALL_TRIPS as TRIPS_A_STALL_CAUSES
from tests.stall_support import StallSeen, retry_while_stalled, seen_in_hil_report
from tests.vcan_support import VCAN_CHANNEL, have_vcan

pytestmark = pytest.mark.slow
BUS = "auto"  # the bus a user gets: vcan0 where it exists, else the private local bus
BUS_NAME = VCAN_CHANNEL if have_vcan() else "local"  # what the records name
PERIOD_MS = 1e3 / Config().loop.rate_hz
ATTEMPTS = 4
# the safe stops a machine stall (or a late loop) can cause on its own
STALL_TRIPS = ("force_timeout", "comm_quality", "plant_watchdog", "band_excursion")


@pytest.fixture
def fast(tmp_path) -> Path:
    path = tmp_path / "fast.toml"
    path.write_text(FAST_TOML)
    return path


@pytest.fixture
def drive_under_test(tmp_path) -> Path:
    path = tmp_path / "drive.toml"
    path.write_text(DRIVE_UNDER_TEST_TOML)
    return path


@pytest.fixture
def controller_under_test(tmp_path) -> Path:
    path = tmp_path / "controller.toml"
    path.write_text(CONTROLLER_UNDER_TEST_TOML)
    return path


def _faults(report: dict) -> list[str]:
    return [f["fault"] for f in report["faults"]]


def stalled_before_the_fault(report: dict) -> StallSeen:
    """A run that did not reach what the test injected: it must have stopped on a trip that a
    host stall causes (else the test fails); what it saw, for the retry and the skip."""
    assert report["faults"] and report["faults"][0]["fault"] in TRIPS_A_STALL_CAUSES, _faults(report)
    return seen_in_hil_report(report)


def run_once(out: Path, *args: str) -> tuple[dict, int]:
    """One ``rtforce hil ARGS`` run into ``out``; its record checked: (report, exit status)."""
    result = rtforce("hil", "--bus", BUS, "--report", str(out), *args)
    assert result.returncode in (0, 1), result.stderr
    assert "Traceback" not in result.stderr
    return check_record(out, foreign_on_the_wire=_foreign_on_the_wire(args)), result.returncode


def run_until(tmp_path: Path, reached: Callable[[dict], bool], *args: str) -> tuple[dict, Path, int]:
    """Run ``rtforce hil ARGS`` until a run reaches the injected fault (``reached``):
    (report, folder, exit status)."""

    def attempt(i: int) -> tuple[dict, Path, int] | StallSeen:
        out = tmp_path / f"run{i}"
        report, rc = run_once(out, *args)
        return (report, out, rc) if reached(report) else stalled_before_the_fault(report)

    return retry_while_stalled(attempt, check="the reaction to the injected fault", attempts=ATTEMPTS)


def kill_during_run(
    tmp_path: Path, config: Path, child: str, after_s: float, reached: Callable[[dict], bool]
) -> tuple[dict, Path, int, str]:
    """Run ``rtforce hil`` in real time and ``kill -9`` its child process whose command line has
    ``child``, ``after_s`` into the loop, until a run reaches the kill (``reached``):
    (report, folder, exit status, stderr)."""

    def attempt(i: int) -> tuple[dict, Path, int, str] | StallSeen:
        out = tmp_path / f"run{i}"
        process = start_hil("--bus", BUS, "--duration", "6", "--config", str(config), "--report", str(out))
        victim = child_pid(process.pid, child)
        wait_for_loop(process)
        time.sleep(after_s)
        with contextlib.suppress(ProcessLookupError):  # gone already: the run had stopped
            os.kill(victim, signal.SIGKILL)
        rc, err = finish(process)
        report = check_record(out)
        return (report, out, rc, err) if reached(report) else stalled_before_the_fault(report)

    return retry_while_stalled(attempt, check=f"the reaction to the kill of {child}", attempts=ATTEMPTS)


def _foreign_on_the_wire(args: tuple[str, ...]) -> bool:
    """Frames the DBC does not define reach the wire (and bus.log) from a tx fault."""
    items = ",".join(args).split(",")
    return any(item.split("=")[0] in ("foreign", "flood", "tx.foreign", "tx.flood") for item in items)


def injected(report: dict, side: str, direction: str, kind: str) -> int:
    return report["injected"].get(side, {}).get(direction, {}).get(kind, 0)


# --------------------------------------------------------------- force loss
def test_force_frames_lost_controller_goes_safe_within_force_timeout_periods(tmp_path, fast):
    report, out, rc = run_until(
        tmp_path,
        lambda r: injected(r, "controller", "rx", "dropped") > 0,
        "--duration", "4", "--config", str(fast), "--faults", "rx.cut=1.0",
    )  # fmt: skip
    assert rc == 1 and _faults(report)[0] == "force_timeout"
    blind = blind_tail(out)
    tail = traces(out)
    assert np.all(tail["command"][-blind:] == 0.0) and np.all(tail["mode"][-blind:] == "safe")
    # cycles 1..2 without a frame hold 0 V (recorded); the 3rd declares the fault and sends the
    # safe state (not a recorded cycle); our own overruns would be excused, not counted
    assert_timed_out_at_the_limit(blind, report, limit=3)
    wire = bus_frames(out / "bus.log")
    status = [s for _, n, s in wire if n == "ControllerStatus"][-1]
    assert str(status["state"]) == "safe" and str(status["fault_code"]) == "force_timeout"
    # the drive heard the safe status: 0 V latched at its next tick (not its watchdog)
    assert report["plant"]["protection"]["periods_to_zero_after_disarm"] <= 2
    record(
        "force frames lost (controller receives nothing)",
        reaction=(
            "0 V from the first cycle without a frame; safe state (3 x 0 V, status safe) at "
            "force_timeout_periods; the drive then latches 0 V"
        ),
        bus=BUS_NAME, mode="realtime", inject="--faults rx.cut=1.0", detection="force_timeout",
        first_zero_volt_cycles=1, safe_state_cycles=blind + 1, limit_periods=3,
        drive_latched_periods=report["plant"]["protection"]["periods_to_zero_after_disarm"],
    )  # fmt: skip


def test_killed_plant_controller_goes_safe_and_the_report_says_why(tmp_path, controller_under_test):
    report, out, rc, err = kill_during_run(
        tmp_path, controller_under_test, "firmware_model", 0.4,  # soon: fewer stalls trip first
        lambda r: _faults(r)[0] == "force_timeout"
        and any(f["source"] == "plant" and "-9" in f["reason"] for f in r["faults"]),
    )  # fmt: skip
    assert rc == 1 and "Traceback" not in err
    assert report["faults"][0]["reason"].startswith("no valid force frame for 3 cycles")
    blind = blind_tail(out)
    assert_timed_out_at_the_limit(blind, report, limit=3)
    record(
        "plant process killed (kill -9)",
        reaction="as force frames lost; report.json names force_timeout and the plant exit status -9",
        bus=BUS_NAME, mode="realtime", inject="kill -9 plant", detection="force_timeout",
        first_zero_volt_cycles=1, safe_state_cycles=blind + 1, limit_periods=3,
        report=[f"{f['source']}: {f['fault']}" for f in report["faults"]],
    )  # fmt: skip


# ------------------------------------------------------------- command loss
def test_commands_lost_drive_applies_0_volt_and_latches_its_watchdog(tmp_path, drive_under_test):
    report, _, rc = run_until(
        tmp_path,
        lambda r: injected(r, "controller", "tx", "dropped") > 0,
        "--duration", "4", "--config", str(drive_under_test), "--faults", "tx.cut=1.0",
    )  # fmt: skip
    assert rc == 1
    watchdog = report["plant"]["watchdog"]
    assert watchdog["tripped"] and report["plant"]["state"] == "stopped"
    assert watchdog["periods_to_zero"] >= 3
    # the controller learns it from the frames (its commands are not applied): it holds, and stops
    assert _faults(report)[0] == "plant_watchdog"
    assert report["frames"]["late_commands"] > 0
    record(
        "commands lost (the drive receives nothing)",
        reaction=(
            "drive: 0 V from the first tick without a command (missing_command = zero), WATCHDOG_FAULT "
            "latched at watchdog_periods; controller: holds, stops on the drive status"
        ),
        bus=BUS_NAME, mode="realtime", inject="--faults tx.cut=1.0", detection="drive watchdog",
        first_zero_volt_periods=1, drive_latched_periods=watchdog["periods_to_zero"], limit_periods=3,
        controller_fault=_faults(report)[0],
    )  # fmt: skip


def test_killed_controller_drive_watchdog_drops_to_0_volt(tmp_path, drive_under_test):
    report, out, rc, err = kill_during_run(
        tmp_path, drive_under_test, "spawn_main", 1.2,  # past the first streamed piece (1000 cycles)
        lambda r: _faults(r)[0] == "no_report",
    )  # fmt: skip
    assert rc == 1 and "Traceback" not in err
    assert "-9" in report["faults"][0]["reason"]
    watchdog = report["plant"]["watchdog"]
    assert watchdog["tripped"]
    # the run's record up to the last streamed piece (1000 cycles) survives the controller
    assert report["samples"] >= 1000
    wire = bus_frames(out / "bus.log")
    last_command = max(t for t, n, _ in wire if n == "VoltageCommand")
    tripped = min(t for t, n, s in wire if n == "PlantStatus" and s["watchdog_tripped"] and t > last_command)
    record(
        "controller process killed (kill -9)",
        reaction=(
            "drive: 0 V from the first tick without a command, WATCHDOG_FAULT latched; the record up to"
            " the last streamed piece is kept"
        ),
        bus=BUS_NAME, mode="realtime", inject="kill -9 controller", detection="drive watchdog",
        first_zero_volt_periods=1, drive_latched_periods=watchdog["periods_to_zero"], limit_periods=3,
        status_frame_after_ms=round(1e3 * (tripped - last_command), 1), samples_kept=report["samples"],
    )  # fmt: skip


# ------------------------------------------------------------------ signals
@pytest.mark.parametrize("name, mode", [("SIGINT", "realtime"), ("SIGTERM", "lockstep")])
def test_signal_to_hil_stops_every_process_safely_with_a_complete_record(tmp_path, name, mode):
    def attempt(i: int) -> tuple[Path, dict, set, int, float] | StallSeen:
        out = tmp_path / f"run{i}"
        process = start_hil("--bus", BUS, "--mode", mode, "--duration", "30", "--report", str(out))
        wait_for_loop(process)
        time.sleep(1.0)
        sent = interrupt(process, getattr(signal, name))
        rc, err = finish(process)
        assert "Traceback" not in err
        report = check_record(out)
        faults = {(f["source"], f["fault"]) for f in report["faults"]}
        if ("controller", "user_stop") in faults:
            assert rc == 128 + getattr(signal, name), err
            return out, report, faults, rc, sent
        assert rc in (1, 128 + getattr(signal, name)), err  # a stall had stopped it first: safely
        return stalled_before_the_fault(report)

    out, report, faults, rc, sent = retry_while_stalled(
        attempt, check=f"the stop on {name}", attempts=ATTEMPTS
    )
    assert ("user", "interrupted") in faults
    assert report["plant"]["state"] == "stopped"
    assert not any(alive(pid) for pid in report["processes"].values() if pid and pid != os.getpid())
    wire = bus_frames(out / "bus.log")
    at = next(i for i, (t, n, s) in enumerate(wire) if n == "ControllerStatus" and str(s["state"]) == "safe")
    safe_at = wire[at][0]
    before = [s for _, n, s in wire[:at] if n == "VoltageCommand"][-3:]  # the safe state: 3 x 0 V, then
    assert all(s["voltage_cmd"] == 0.0 and str(s["controller_mode"]) == "safe" for s in before)
    after = [s for _, n, s in wire[at:] if n == "VoltageCommand"]
    assert all(s["voltage_cmd"] == 0.0 for s in after)
    record(
        f"{name} to rtforce hil",
        reaction=(
            "forwarded to the controller as SIGTERM: user_stop, safe state; plant and logger stopped "
            "in order; report written; exit 128 + signal"
        ),
        bus=BUS_NAME, mode=mode, inject=f"kill -{name[3:]} <hil>", detection="user_stop",
        safe_state_ms=round(1e3 * (safe_at - sent), 1), exit_code=rc,
    )  # fmt: skip


def assert_timed_out_at_the_limit(blind: int, report: dict, limit: int) -> None:
    """The safe state came at the limit-th cycle without a frame: ``blind`` recorded blind
    cycles, then the tripping one. A cycle in which the controller itself had overrun (a stall
    of its own) is excused from the count, so there may be one more blind cycle per overrun."""
    assert limit <= blind + 1 <= limit + report["loop"]["overruns"], (blind, report["loop"]["overruns"])


# ------------------------------------------------------------ sensor faults
def test_force_reading_beyond_the_limit_safe_state_in_the_same_cycle(tmp_path):
    report, out, _ = run_until(
        tmp_path,
        lambda r: _faults(r)[:1] == ["sensor_fault"],
        "--duration", "12", "--plant-faults", "tx.force=500@6",
    )  # fmt: skip
    assert "force_limit" in report["faults"][0]["reason"]
    wire = bus_frames(out / "bus.log")
    bad = next(i for i, (_, n, s) in enumerate(wire) if n == "ForceMeasurement" and s["force"] == 500.0)
    commands = [s for _, n, s in wire[bad:] if n == "VoltageCommand"]
    acting = 0  # commands after the bad frame before the safe ones (one may be in flight)
    while commands[acting]["voltage_cmd"] != 0.0 or str(commands[acting]["controller_mode"]) != "safe":
        acting += 1
    assert acting <= 1
    record(
        "force reading beyond [safety] force_limit",
        reaction="the cycle that reads it sends the safe state instead of a command",
        bus=BUS_NAME, mode="realtime", inject="--plant-faults tx.force=500@6", detection="sensor_fault",
        safe_state_cycles=0, commands_after_bad_frame=acting,
    )  # fmt: skip


def _frozen_from(force: np.ndarray) -> int:
    """The first sample of the constant tail of ``force``."""
    onset = len(force) - 1
    while onset > 0 and force[onset - 1] == force[-1]:
        onset -= 1
    return onset


def test_stuck_force_reading_is_found_while_the_commands_push(tmp_path):
    # the reading froze at ~10 N before the 10 -> 5 N step at sample 1000 (0.9 s of wall clock:
    # sample 900, or earlier by the deadlines stalls made the loop skip); from the step on the
    # law pushes (bang-bang, ~1 N a cycle), and stuck_cycles pushed readings later it stops
    def attempt(i: int) -> tuple[dict, Path, int] | StallSeen:
        out = tmp_path / f"run{i}"
        report, _ = run_once(out, "--duration", "3", "--faults", "rx.stuck=0.9")
        if _faults(report)[:1] != ["sensor_fault"]:
            return stalled_before_the_fault(report)
        onset = _frozen_from(traces(out)["force"])
        if onset >= 1000:
            seen = seen_in_hil_report(report)
            return StallSeen(f"froze at sample {onset}, past the step at 1000", seen.node, seen.gap_ms)
        return report, out, onset

    report, out, onset = retry_while_stalled(
        attempt, check="the stuck reading found after the step", attempts=ATTEMPTS
    )
    reason = report["faults"][0]["reason"]
    assert "stuck" in reason
    force = traces(out)["force"]
    stuck_cycles = Config().safety.stuck_cycles
    # readings after the step: stuck_cycles that count, plus those that do not (a frame lost or
    # late, or a command not yet latched, says nothing about the sensor)
    fresh = traces(out)["fresh"]
    should_have_moved_n = float(reason.split("moved it ")[1].split(" N")[0])
    assert should_have_moved_n >= Config().safety.stuck_motion
    if len(force) <= 1000:
        # the freeze came while the law was still pushing (recovering from a stall) and was caught
        # before the step: never before stuck_cycles frozen fresh readings
        assert np.count_nonzero(fresh[onset:]) >= stuck_cycles
        return
    fresh_after_step = int(np.count_nonzero(fresh[1000:]))
    assert fresh_after_step <= stuck_cycles + 3 + report["frames"]["late_commands"], fresh_after_step
    record(
        "force reading stuck while the commands push",
        reaction=(
            "safe state once stuck_cycles readings should have moved (latched commands, "
            ">= stuck_motion)"
        ),
        bus=BUS_NAME, mode="realtime", inject="--faults rx.stuck=0.9", detection="sensor_fault",
        frozen_from_sample=onset, safe_state_cycles_after_the_push_began=len(force) - 1000,
        fresh_readings_after_the_push_began=fresh_after_step,
        should_have_moved_n=should_have_moved_n, limit_cycles=stuck_cycles,
    )  # fmt: skip


def test_unstable_gains_without_the_gate_the_safety_layer_holds_the_band(tmp_path):
    gains = "0.01,0.01,1"  # |eig| 1.035 at 1 kHz: unstable (docs/stability.md)
    out = tmp_path / "held"
    result = rtforce("hil", "--bus", BUS, "--mode", "lockstep", "--duration", "2", "--gains", gains,
                     "--report", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    held = check_record(out)
    assert held["max_excursion_beyond_band_after_entry"] <= 0.25
    # the same particle without the hybrid layer diverges: the following-error limit stops it;
    # without that either, the force limit does
    stops = {}
    for name, toml in (
        ("band", "[hybrid]\nenabled = false\n"),
        ("limit", "[hybrid]\nenabled = false\n[safety]\nband_excursion = 0.0\n"),
    ):
        (tmp_path / f"{name}.toml").write_text(toml)
        folder = tmp_path / name
        result = rtforce("hil", "--bus", BUS, "--mode", "lockstep", "--duration", "2", "--gains", gains,
                         "--config", str(tmp_path / f"{name}.toml"), "--report", str(folder))  # fmt: skip
        report = check_record(folder)
        assert result.returncode == 1
        stops[name] = (report["faults"][0]["fault"], report["cycles"])
        traces = read_traces(folder)
        # only the reading that trips the stop may lie beyond the force limit, and it is answered with 0 V
        assert np.max(np.abs(traces["force"][:-1])) <= Config().safety.force_limit
        assert traces["command"][-1] == 0.0
    assert stops["band"][0] == "band_excursion" and stops["limit"][0] == "sensor_fault"
    record(
        "unstable particle, gate off (M, K, B = 0.01, 0.01, 1)",
        reaction=(
            "the hybrid layer holds the band; without it the following-error limit, without that the "
            "force limit, stops the run"
        ),
        bus=BUS_NAME, mode="lockstep", inject=f"--gains {gains}", detection="hybrid layer",
        excursion_beyond_band_n=held["max_excursion_beyond_band_after_entry"],
        without_hybrid=f"band_excursion after {stops['band'][1]} cycles",
        without_hybrid_and_band_limit=f"sensor_fault (force limit) after {stops['limit'][1]} cycles",
    )  # fmt: skip


# --------------------------------------------------- communication quality
def test_heavy_loss_stops_on_communication_quality(tmp_path):
    report, _, _ = run_until(
        tmp_path,
        lambda r: _faults(r)[:1] == ["comm_quality"],
        "--duration", "4", "--faults", "rx.drop=0.45,seed=1",
    )  # fmt: skip
    window = Config().safety.comm_quality_window
    assert report["cycles"] <= 3 * window
    record(
        "45 % of the force frames lost",
        reaction=(
            "blind cycles hold 0 V; safe state when fewer than comm_quality_min of the last window "
            "cycles had a fresh frame"
        ),
        bus=BUS_NAME, mode="realtime", inject="--faults rx.drop=0.45", detection="comm_quality",
        safe_state_cycles=report["cycles"],
        limit=f"> {round(window * (1 - Config().safety.comm_quality_min))} of {window} cycles",
    )  # fmt: skip


def test_frames_delayed_by_two_periods_show_late_commands_the_law_acts_on(tmp_path):
    """Every frame 2 ms late: fresh, but each shows an older command applied; the law predicts
    from it and acts. Recorded as measured (band kept or not)."""
    report, _, _ = run_until(
        tmp_path,
        lambda r: injected(r, "controller", "rx", "delayed") > 1000,
        "--duration", "3", "--faults", "rx.delay=0.002",
    )  # fmt: skip
    assert not report["faults"] or _faults(report)[0] in STALL_TRIPS
    assert report["frames"]["late_commands"] > 0
    record(
        "force frames 2 periods late",
        reaction="every frame shows an older command applied: the law predicts from it and acts",
        bus=BUS_NAME, mode="realtime", inject="--faults rx.delay=0.002",
        detection="late commands (counter lags)",
        outcome=_faults(report)[0] if report["faults"] else "completed", cycles=report["cycles"],
        late_commands=report["frames"]["late_commands"],
        excursion_beyond_band_n=report.get("max_excursion_beyond_band_after_entry"),
    )  # fmt: skip


def test_random_loss_of_5_percent_both_ways_for_30_seconds(tmp_path):

    def attempt(i: int) -> dict | StallSeen:
        out = tmp_path / f"run{i}"
        result = rtforce("hil", "--bus", BUS, "--duration", "30", "--report", str(out),
                         "--faults", "drop=0.05,seed=1", timeout=300)  # fmt: skip
        assert result.returncode in (0, 1) and "Traceback" not in result.stderr
        report = check_record(out)
        # a stop the run itself puts down to a frozen host says nothing about the loss
        return seen_in_hil_report(report) if report.get("host_stall") else report

    report = retry_while_stalled(attempt, check="30 s of 5 % loss (band or a trip of its own)", attempts=2)
    faults = _faults(report)
    # the policy: hold the band, or stop safely (a named trip) when the link is worse than it
    assert not faults or faults[0] in STALL_TRIPS
    excursion = report.get("max_excursion_beyond_band_after_entry")
    if "tracked_samples" in report and faults[:1] != ["band_excursion"]:
        assert excursion <= 0.25  # (a band_excursion stop records the reading beyond it that tripped)
    injected_rx = report["injected"]["controller"]["rx"]
    injected_tx = report["injected"]["controller"]["tx"]
    record(
        "5 % random loss, both directions, 30 s",
        reaction=(
            "blind cycles (0 V), drive 0 V on a missing tick, late commands acted on; the band is kept or a"
            " named trip stops the run"
        ),
        bus=BUS_NAME, mode="realtime", inject="--faults drop=0.05",
        detection="blind cycles (0 V), comm_quality",
        cycles=report["cycles"], outcome=faults[0] if faults else "completed",
        excursion_beyond_band_n=excursion, lost_rx=injected_rx["dropped"], lost_tx=injected_tx["dropped"],
        late_commands=report["frames"]["late_commands"],
    )  # fmt: skip


def test_random_loss_of_5_percent_both_ways_for_30_seconds_in_lockstep_keeps_the_band(tmp_path):
    """The same loss, where this machine's stalls cannot trip the run: every lost frame is re-sent
    (lockstep), so the 30 s run completes and must keep the band after entry."""
    out = tmp_path / "run"
    quick = tmp_path / "quick.toml"
    quick.write_text("[runtime]\nlockstep_retry = 0.003\n")
    result = rtforce("hil", "--bus", BUS, "--mode", "lockstep", "--duration", "30", "--report", str(out),
                     "--config", str(quick), "--faults", "drop=0.05,seed=1", timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = check_record(out)
    assert not report["faults"]
    assert report["cycles"] >= 30 * Config().loop.rate_hz
    assert report["max_excursion_beyond_band_after_entry"] <= 0.25
    lost = report["injected"]["controller"]
    assert lost["rx"]["dropped"] > 0 and lost["tx"]["dropped"] > 0
    record(
        "5 % random loss, both directions, 30 s (lockstep)",
        reaction="every lost frame re-sent: the run completes, the band is kept",
        bus=BUS_NAME, mode="lockstep", inject="--faults drop=0.05", detection="answer missing",
        cycles=report["cycles"], excursion_beyond_band_n=report["max_excursion_beyond_band_after_entry"],
        lost_rx=lost["rx"]["dropped"], lost_tx=lost["tx"]["dropped"], resent=report["frames"]["resent"],
    )  # fmt: skip


# -------------------------------------------------------------- bad frames
BAD = "corrupt=0.05,length=0.03,foreign=0.05,dup=0.03,reorder=0.03"


def test_bad_frames_both_ways_are_each_rejected_and_counted(tmp_path):
    report, _, _ = run_until(
        tmp_path,
        lambda r: injected(r, "controller", "rx", "corrupted") > 0,
        "--duration", "3", "--faults", f"rx.{BAD.replace(',', ',rx.')},seed=1",
        "--plant-faults", f"rx.{BAD.replace(',', ',rx.')},rx.only=VoltageCommand|ControllerStatus,seed=2",
    )  # fmt: skip
    for side, frames in (("controller", report["frames"]), ("plant", report["plant"]["frames"])):
        done = report["injected"][side]["rx"]
        rejected = dict(frames["rejected"])
        for reason, count in frames.get("backlog", {}).get("rejected", {}).items():
            rejected[reason] += count  # damaged frames the controller found queued at its start
        # every damaged frame the node took in was rejected (the last one or two damaged may
        # still wait in the fault injector when the run ends: never delivered, never accepted)
        assert done["corrupted"] > 0 and 0 <= done["corrupted"] - rejected["crc"] <= 2
        assert 0 <= done["resized"] - rejected["length"] <= 2
        assert 0 <= done["foreign"] - rejected["unknown_id"] <= 2
        assert rejected["stale"] >= done["duplicated"] - 2
    assert not report["faults"] or _faults(report)[0] in STALL_TRIPS
    if not report["faults"]:
        assert report["max_excursion_beyond_band_after_entry"] <= 0.25
    c = report["injected"]["controller"]["rx"]
    record(
        "corrupted, cut, foreign, duplicated, reordered frames",
        bus=BUS_NAME, mode="realtime", inject=f"--faults rx.{{{BAD}}} (both nodes)", detection="E2E check",
        reaction="frame discarded: the cycle holds 0 V (controller) / 0 V for the tick (drive)",
        corrupted=c["corrupted"], resized=c["resized"], foreign=c["foreign"], duplicated=c["duplicated"],
        accepted_bad=0, excursion_beyond_band_n=report["max_excursion_beyond_band_after_entry"],
    )  # fmt: skip


def test_lockstep_with_bad_frames_and_loss_is_still_the_simulation_sample_by_sample(tmp_path):
    from rtforce.simulate import simulate
    from rtforce.system import build_system

    out = tmp_path / "run"
    spec = f"rx.{BAD.replace(',', ',rx.')},drop=0.05"
    quick = tmp_path / "quick.toml"
    quick.write_text("[runtime]\nlockstep_retry = 0.003\n")  # the re-send timer, not the result, is faster
    result = rtforce("hil", "--bus", BUS, "--mode", "lockstep", "--duration", "2", "--report", str(out),
                     "--config", str(quick), "--faults", f"{spec},seed=3",
                     "--plant-faults", f"{spec},seed=4")  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = check_record(out)
    expected = simulate(build_system(Config()), Config().gains.initial, 2.0)["traces"]
    got = read_traces(out)
    run = got["segment"] == "run"
    np.testing.assert_array_equal(got["force"][run], expected.force[0])
    np.testing.assert_array_equal(got["command"][run], expected.command[0])
    record(
        "lockstep: loss and bad frames both ways",
        bus=BUS_NAME, mode="lockstep", inject=f"--faults {spec} (both nodes)", detection="answer missing",
        reaction="the same command frame again; the plant repeats its answer (no second tick)",
        resent=report["frames"]["resent"], republished=report["plant"]["republished"],
        equal_to_simulation=True,
    )  # fmt: skip


def test_flood_of_highest_priority_frames(tmp_path):
    report, _, _ = run_until(
        tmp_path,
        lambda r: injected(r, "controller", "tx", "flood") > 0,
        "--duration", "3", "--faults", "tx.flood=2@0.5+2",
    )  # fmt: skip
    assert report["plant"]["frames"]["rejected"]["unknown_id"] >= injected(
        report, "controller", "tx", "flood"
    )
    record(
        "flood of ID 0x000 frames (2 per frame, 2 s)",
        reaction=(
            "rejected as unknown IDs; the loop goes on (the local bus has no arbitration: on a real CAN "
            "bus see the text)"
        ),
        bus=BUS_NAME, mode="realtime", inject="--faults tx.flood=2@0.5+2", detection="unknown_id",
        outcome=_faults(report)[0] if report["faults"] else "completed",
        flood_frames=injected(report, "controller", "tx", "flood"),
        excursion_beyond_band_n=report.get("max_excursion_beyond_band_after_entry"),
    )  # fmt: skip
