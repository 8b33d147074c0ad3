"""`rtforce gateway` as a service against the plant emulator, stopped with SIGTERM: safe state,
heartbeat, rotated bus logs, status file. Over the python-can-remote hub here, over vcan in the
CI VM (tests/vm/vcan_ci.py picks this file up: it uses tests.vcan_support)."""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bus.codec import FrameCodec
from rtforce.gateway.buslog import log_files
from tests.stall_support import STALL_TRIPS, StallSeen, retry_while_stalled, seen_in_loop_statistics
from tests.vcan_support import VCAN_CHANNEL, requires_vcan

pytestmark = pytest.mark.slow
ATTEMPTS = 2  # each run takes RUN_S and more; in the emulated VM, minutes

# Rates a shared 2-core machine (hub) and the emulated CI VM (vcan) keep while other work runs,
# with gains the gate certifies there (the paper's optimum is not stable below ~300 Hz).
BUSES = [
    pytest.param("hub", 200.0, "0.01,0.1,50", id="hub"),
    pytest.param(
        f"socketcan:{VCAN_CHANNEL}",
        100.0,
        "0.01,0.1,50",
        id="vcan",
        marks=requires_vcan,
    ),
]
RUN_S = 3.0
STATUS_INTERVAL = 0.2
LOG_COUNT = 3
# certified by `rtforce certify --gains 0.01,0.1,50` at 100 Hz, defaults otherwise: the vcan variant
# uses it while it still holds for the test's configuration (else it certifies), which spares the
# emulated VM one cvxpy import (~2 min there)
FIXTURE = Path(__file__).with_name("data") / "gateway_gains_100hz.json"


def _start_timeout(bus: str) -> float:
    # gate re-check and numba compile in fresh processes: a loaded 2-core box, or the emulated VM
    return 240.0 if bus == "hub" else 900.0


def _cli(*args: str, env: dict[str, str] | None = None, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rtforce.cli.main", *args],
        capture_output=True, text=True, timeout=timeout, env=env,
    )  # fmt: skip


def _certify(config: Path, gains: str, out: Path, bus: str) -> None:
    from rtforce.certify import conditions_hash
    from rtforce.core.config import load_config

    fixture = json.loads(FIXTURE.read_text())
    same_gains = ",".join(f"{fixture['gains'][k]:g}" for k in ("mass", "spring", "damper")) == gains
    if bus != "hub" and same_gains and fixture["certified_for_hash"] == conditions_hash(load_config(config)):
        out.write_text(FIXTURE.read_text())
        return
    result = _cli("certify", "--gains", gains, "--config", str(config), "--out", str(out))
    assert result.returncode == 0, result.stderr


@contextlib.contextmanager
def _bus_spec(bus: str):
    if bus != "hub":
        yield bus
        return
    from bus.hub import Hub

    with Hub(fifo_priority=85) as hub:  # as rtforce hil starts it: it must not lag behind the loop
        yield hub.spec


# vcan in the emulated VM: stalls of a node there last longer than the default trip thresholds
# (10 periods); as configs/shared-host.toml does, the VM variant lets the run go on through
# them. What the test checks (service, heartbeat, logs, status, SIGTERM -> safe state) is unchanged.
VM_TOLERANT = (
    "[runtime]\nforce_timeout_periods = 100\n[firmware]\nwatchdog_periods = 100\n"
    "[safety]\nstuck_cycles = 100000\ncomm_quality_min = 0.0\nband_excursion = 0.0\n"
)


def _log_count(spec: str) -> int:
    """Bus-log files kept: they reach back past the controller's last commands, which in the
    emulated VM come 6-7 s before the plant stops talking (nine files of RUN_S/2: 13.5 s)."""
    return LOG_COUNT if spec.startswith("remote:") else 3 * LOG_COUNT


def _config(folder: Path, spec: str, rate: float, supervisor: bool) -> Path:
    frames_per_s = 2 * rate + 40  # command + force each cycle, heartbeats and drive status
    # ~45 bytes a candump line; a file holds RUN_S/2 of traffic, so the run itself rotates however
    # soon the service started (its checks once took long enough in the VM to fill a larger file)
    max_bytes = max(1024, int(frames_per_s * 45 * RUN_S / 2))
    path = folder / "gateway.toml"
    path.write_text(
        ("" if spec.startswith("remote:") else VM_TOLERANT) + f"[loop]\nrate_hz = {rate}\n[gateway]\n"
        f'bus = "{spec}"\nbitrate = 500000\ngains_file = "gains.json"\nlog_dir = "logs"\n'
        f'status_file = "run/status.json"\nstatus_interval = {STATUS_INTERVAL}\nlog_max_bytes = {max_bytes}\n'
        f"log_count = {_log_count(spec)}\nsupervisor = {'true' if supervisor else 'false'}\n"
    )
    return path


def _read_status(path: Path) -> dict | None:
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    return json.loads(text)  # every read must parse: the file is replaced atomically


def _stop(process: subprocess.Popen, timeout: float = 60) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _run(tmp_path: Path, bus: str, rate: float, gains: str, *, supervisor: bool = False, until=None):
    """Plant emulator + gateway; SIGTERM once ``until(status)`` holds. (rc, stdout, stderr, status)."""
    with _bus_spec(bus) as spec:
        config = _config(tmp_path, spec, rate, supervisor)
        _certify(config, gains, tmp_path / "gains.json", bus)
        plant = subprocess.Popen(
            [sys.executable, "-m", "firmware_model", "--bus", spec, "--config", str(config)],
            stdin=subprocess.DEVNULL,
        )
        # VM_TOLERANT turns safety stops off: the gateway runs it only when told so
        unsafe = [] if spec.startswith("remote:") else ["--allow-unsafe"]
        gateway = subprocess.Popen(
            [sys.executable, "-m", "rtforce.cli.main", "gateway", "--config", str(config), *unsafe],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            stdin=subprocess.DEVNULL,
        )  # fmt: skip
        status_file = tmp_path / "run" / "status.json"
        try:
            deadline = time.monotonic() + _start_timeout(bus)
            running_since = None
            while gateway.poll() is None and time.monotonic() < deadline:
                status = _read_status(status_file)
                if status and status["state"] == "running" and status["cycles"] > 0:
                    running_since = running_since or time.monotonic()
                    if time.monotonic() - running_since >= RUN_S and (until is None or until(status)):
                        break
                time.sleep(0.1)
            assert gateway.poll() is not None or running_since, "the gateway never reported running"
            _stop(gateway)
            out, err = gateway.communicate()
        finally:
            _stop(gateway)
            _stop(plant)
    return gateway.returncode, out, err, _read_status(status_file)


def _logged(folder: Path) -> list[tuple[str, dict]]:
    """Every frame of every kept log file, decoded with the DBC, oldest first."""
    codec = FrameCodec()
    frames = []
    for path in log_files(folder, "bus.log"):
        messages = list(can.LogReader(path))
        assert messages, f"{path} is empty"
        for msg in messages:
            message = codec.database.get_message_by_frame_id(msg.arbitration_id)
            frames.append((message.name, message.decode(msg.data, decode_choices=True)))
    return frames


def _check_safe_state_and_logs(tmp_path: Path, status: dict, rate: float) -> list[tuple[str, dict]]:
    try:
        return _check_logs(tmp_path, status, rate)
    except (AssertionError, IndexError) as err:
        seen = {
            key: status.get(key) for key in ("state", "heartbeat", "last_command", "frames", "logs", "faults")
        }
        raise AssertionError(
            f"{err!r}; status: {json.dumps(seen)}; exit: {status.get('exit', {}).get('reason')}"
        ) from err


def check_stop_frames(frames: list[tuple[str, dict]], rate: float, *, exact_heartbeat: bool) -> None:
    """The bus log of a run stopped into the safe state: the safe state sent 3 times, the last
    heartbeat safe or stopped, and while running a heartbeat every rate/heartbeat_hz cycles
    (count-based, no timing assumed; multiples unless ``exact_heartbeat``: the service's own
    socket may drop a frame in the emulated VM). Also the systemd check's (tests/vm/)."""
    commands = [s for name, s in frames if name == "VoltageCommand"]
    heartbeats = [s for name, s in frames if name == "ControllerStatus"]
    assert commands[-1]["voltage_cmd"] == 0.0 and str(commands[-1]["controller_mode"]) == "safe", commands[-1]
    assert all(c["voltage_cmd"] == 0.0 for c in commands[-3:]), commands[-3:]  # the safe state, 3 times
    assert str(heartbeats[-1]["state"]) in ("safe", "stopped"), heartbeats[-1]
    running = [h["cycle_count"] for h in heartbeats if str(h["state"]) == "running"]
    every = round(rate / 10.0)
    steps = {b - a for a, b in itertools.pairwise(running)}
    regular = len(running) >= 2 and all(d > 0 and d % every == 0 for d in steps)
    assert regular, (len(running), sorted(steps)[:5])
    if exact_heartbeat:
        assert steps <= {every}, sorted(steps)[:5]


def _check_logs(tmp_path: Path, status: dict, rate: float) -> list[tuple[str, dict]]:
    files = log_files(tmp_path / "logs", "bus.log")
    assert 1 <= len(files) <= _log_count(status["bus"])
    assert status["logs"]["rotations"] >= 1 and status["logs"]["files"] == len(files)
    if status["bus"].startswith("remote:"):  # TCP: nothing lost; vcan in the emulated VM may drop
        assert status["logs"]["has_every_controller_frame"] is True
    frames = _logged(tmp_path / "logs")
    check_stop_frames(frames, rate, exact_heartbeat=status["bus"].startswith("remote:"))
    assert status["last_command"]["voltage_cmd"] == 0.0 and status["heartbeat"]["state"] in (
        "safe",
        "stopped",
    )
    return frames


def _stopped_on_its_own(status: dict | None, err: str) -> StallSeen:
    """The gateway exited 1 before the test stopped it: that must be a safe stop a stall causes."""
    assert status is not None, err
    fault = status["exit"]["fault"]
    assert status["state"] == "safe" and fault in STALL_TRIPS, err
    return seen_in_loop_statistics(fault, status["exit"]["reason"], status["exit"]["loop"])


@pytest.mark.parametrize("bus, rate, gains", BUSES)
def test_gateway_runs_and_stops_into_the_safe_state_on_sigterm(tmp_path, bus, rate, gains):
    def attempt(i: int):
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        rc, out, err, status = _run(folder, bus, rate, gains)
        assert status is not None, err
        for check in (
            "config:",
            "safety:",
            "gains:",
            "bus:",
            "bit rate:",
            "gate re-check: certified",
            "real time:",
            "running:",
        ):
            assert f"rtforce gateway: {check}" in out, out + err
        if bus != "hub":
            assert "rtforce gateway: bit rate: not reported (vcan has no bit rate)" in out
            assert "safety: UNSAFE, allowed by --allow-unsafe" in out and status["unsafe"]
        else:
            assert status["unsafe"] == []
        assert status["gains"]["damper"] == float(gains.split(",")[2]) and status["rate_hz"] == rate
        # the test saw "running" at its first poll of the status file, which the gateway writes every
        # STATUS_INTERVAL s: the uptime in the last file written may trail the test's RUN_S by that much
        assert (
            status["uptime_s"] > RUN_S - STATUS_INTERVAL
            and status["frames"]["accepted"]["ForceMeasurement"] > 0
        )
        frames = _check_safe_state_and_logs(folder, status, rate)
        if rc == 1:  # a stall on this shared machine can stop the loop first: it must have stopped safely
            return _stopped_on_its_own(status, err)
        return rc, out, err, status, frames

    rc, out, err, status, frames = retry_while_stalled(
        attempt, check="a run that SIGTERM ends", attempts=ATTEMPTS
    )
    assert rc == 0, err
    heartbeats = [s for name, s in frames if name == "ControllerStatus" and str(s["state"]) == "running"]
    assert len(heartbeats) >= 2  # the run lasted RUN_S: several at 10 Hz (the oldest files are gone)
    assert status["state"] == "stopped" and status["exit"]["fault"] == "user_stop"
    assert status["cycles"] == status["exit"]["cycles"] > RUN_S * rate * 0.5
    assert "SIGTERM: stopping the controller into the safe state" in out


def test_gateway_supervisor_scores_windows_into_the_status(tmp_path):
    def one_window(status: dict) -> bool:
        return status["supervisor"]["windows"] >= 1

    def attempt(i: int):
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        rc, _out, err, status = _run(folder, "hub", 200.0, "0.01,0.1,50", supervisor=True, until=one_window)
        return _stopped_on_its_own(status, err) if rc == 1 else (rc, err, status)

    rc, err, status = retry_while_stalled(attempt, check="a supervisor window", attempts=ATTEMPTS)
    assert rc == 0, err
    supervisor = status["supervisor"]
    assert supervisor["windows"] >= 1 and math.isfinite(supervisor["last"]["fitness"])
    assert supervisor["last"]["samples"] == 400  # one 2 s window at 200 Hz


def test_gateway_check_runs_every_check_and_leaves_no_status_file(tmp_path):
    with _bus_spec("hub") as spec:
        config = _config(tmp_path, spec, 200.0, supervisor=False)
        _certify(config, "0.01,0.1,50", tmp_path / "gains.json", "hub")
        result = _cli("gateway", "--config", str(config), "--check", timeout=300)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    names = [line.split(":")[1].strip() for line in lines[:-1]]
    checks = [
        "config",
        "authentication",
        "safety",
        "gains",
        "bus",
        "bit rate",
        "gate re-check",
        "outputs",
        "real time",
    ]
    assert names == checks
    assert lines[-1] == "rtforce gateway: all start-up checks passed"
    assert not (tmp_path / "run" / "status.json").exists() and not (tmp_path / "logs" / "bus.log").exists()


def test_gateway_stopped_during_its_checks_exits_0_without_sending_a_frame(tmp_path):
    with _bus_spec("hub") as spec:
        config = _config(tmp_path, spec, 200.0, supervisor=False)
        _certify(config, "0.01,0.1,50", tmp_path / "gains.json", "hub")
        gateway = subprocess.Popen(
            [sys.executable, "-m", "rtforce.cli.main", "gateway", "--config", str(config)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            for line in gateway.stdout:
                if line.startswith("rtforce gateway: bit rate:"):  # the gate re-check runs next
                    gateway.send_signal(signal.SIGTERM)
                    break
            out, err = gateway.communicate(timeout=300)
        finally:
            _stop(gateway)
    assert gateway.returncode == 0, err
    assert "stopped before the controller started" in out
    status = _read_status(tmp_path / "run" / "status.json")
    assert status is None or status["state"] == "stopped"
    assert not (tmp_path / "logs" / "bus.log").exists()  # nothing was logged: nothing was sent


def test_a_controller_fault_ends_in_the_safe_state_with_exit_1(tmp_path):
    """The drive goes silent (the emulator stops): force_timeout -> 0 V, status 'safe', exit 1
    (systemd's Restart=on-failure)."""
    with _bus_spec("hub") as spec:
        config = _config(tmp_path, spec, 200.0, supervisor=False)
        _certify(config, "0.01,0.1,50", tmp_path / "gains.json", "hub")
        plant = subprocess.Popen(
            [sys.executable, "-m", "firmware_model", "--bus", spec, "--config", str(config)],
            stdin=subprocess.DEVNULL,
        )
        gateway = subprocess.Popen(
            [sys.executable, "-m", "rtforce.cli.main", "gateway", "--config", str(config)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        status_file = tmp_path / "run" / "status.json"
        try:
            deadline = time.monotonic() + _start_timeout("hub")
            while time.monotonic() < deadline and gateway.poll() is None:
                status = _read_status(status_file)
                if status and status["state"] == "running" and status["cycles"] > 0:
                    break
                time.sleep(0.1)
            plant.kill()  # no safe-state frames from the drive side: it is just gone
            plant.wait(30)
            out, err = gateway.communicate(timeout=120)
        finally:
            _stop(gateway)
            _stop(plant)
    assert gateway.returncode == 1, out + err
    status = _read_status(status_file)
    assert status["state"] == "safe" and status["exit"]["fault"] not in ("none", "user_stop")
    assert status["exit"]["last_cycles"], "a fault report carries the last cycles"
    assert "rtforce gateway: safe state after" in err
    frames = _logged(tmp_path / "logs")
    commands = [s for name, s in frames if name == "VoltageCommand"]
    assert commands[-1]["voltage_cmd"] == 0.0 and str(commands[-1]["controller_mode"]) == "safe"
    assert str([s for name, s in frames if name == "ControllerStatus"][-1]["state"]) == "safe"
