"""The system on real SocketCAN (vcan): E2E rejection, watchdog, and a real-time HIL run at a rate
the CI VM (software emulation) can keep. candump's view of a lockstep run: tests/test_hil.py."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import can
import pytest

from bus.codec import FrameReceiver
from tests.hil_support import read_report, rtforce
from tests.stall_support import STALL_TRIPS, StallSeen, retry_while_stalled, seen_in_hil_report
from tests.vcan_support import VCAN_CHANNEL, requires_vcan

pytestmark = [*requires_vcan, pytest.mark.slow]
SPEC = f"socketcan:{VCAN_CHANNEL}"
# the CI VM emulates its CPU: a low rate, and generous timeouts for the processes to start
LOW_RATE = "[loop]\nrate_hz = 100.0\n[runtime]\nlockstep_timeout = 30.0\n"


def _plant(tmp_path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "firmware_model", "--bus", SPEC, *extra], stdin=subprocess.DEVNULL
    )


def _stop(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGTERM)
    process.wait(30)


def _wait_for(bus: can.BusABC, receiver: FrameReceiver, name: str, timeout: float = 120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.5)
        frame = receiver.accept(msg) if msg is not None else None
        if frame is not None and frame.name == name:
            return frame
    raise AssertionError(f"no {name} frame within {timeout} s")


def test_frame_with_bad_crc_injected_by_cansend_is_rejected_and_counted(tmp_path):
    report = tmp_path / "plant.json"
    plant = _plant(tmp_path, "--report-json", str(report))
    try:
        with can.Bus(interface="socketcan", channel=VCAN_CHANNEL) as bus:
            _wait_for(bus, FrameReceiver(["ForceMeasurement"]), "ForceMeasurement")
        # a VoltageCommand (0x100) whose CRC byte cannot match its payload
        subprocess.run(["cansend", VCAN_CHANNEL, "100#00AA000000000000"], check=True)
        subprocess.run(["cansend", VCAN_CHANNEL, "100#00AB00"], check=True)  # wrong length
        time.sleep(1.0)
    finally:
        _stop(plant)
    import json

    counters = json.loads(report.read_text())["frames"]["rejected"]
    assert counters["crc"] >= 1 and counters["length"] >= 1


def test_killing_the_controller_trips_the_drive_watchdog_to_0_volts(tmp_path):
    config = tmp_path / "low.toml"
    config.write_text(LOW_RATE)
    plant = _plant(tmp_path, "--config", str(config))
    controller = subprocess.Popen(
        [sys.executable, "-m", "rtforce.cli.main", "control", "--bus", SPEC, "--config", str(config)],
        stdin=subprocess.DEVNULL,
    )
    try:
        with can.Bus(interface="socketcan", channel=VCAN_CHANNEL) as bus:
            status = FrameReceiver(["PlantStatus"])
            deadline = time.monotonic() + 180
            while _wait_for(bus, status, "PlantStatus").signals["state"] != "running":
                assert time.monotonic() < deadline, "the drive never saw the controller"
            controller.kill()
            controller.wait(10)
            deadline = time.monotonic() + 60
            while True:
                frame = _wait_for(bus, status, "PlantStatus")
                if int(frame.signals["watchdog_tripped"]):
                    break
                assert time.monotonic() < deadline, "the watchdog never tripped"
            assert frame.signals["state"] == "watchdog_fault"
            assert float(frame.signals["applied_voltage"]) == 0.0
    finally:
        if controller.poll() is None:
            controller.kill()
        _stop(plant)


def test_realtime_hil_over_vcan_at_a_low_rate(tmp_path):
    config = tmp_path / "low.toml"
    config.write_text(LOW_RATE)

    def attempt(i: int) -> dict | StallSeen:
        out = tmp_path / f"rt{i}"
        result = rtforce(
            "hil",
            "--bus",
            SPEC,
            "--duration",
            "4",
            "--report",
            str(out),
            "--config",
            str(config),
            "--no-plot",  # matplotlib in the emulated VM: tens of seconds, nothing the bus shows
            timeout=900,
        )
        report = read_report(out)
        assert report["bus"] == SPEC and report["mode"] == "realtime"
        assert len({pid for pid in report["processes"].values() if pid}) >= 3
        assert report["cycles"] == report["samples"]
        if result.returncode != 0:  # the emulated VM stalls: it must have stopped safely
            assert report["faults"][0]["fault"] in STALL_TRIPS, result.stderr
            return seen_in_hil_report(report)
        return report

    # one attempt: a run costs a minute of process start-up in the emulated VM
    report = retry_while_stalled(attempt, check="a whole real-time run over vcan", attempts=1)
    # functional only: timing under software emulation means nothing, so no tracking bound here
    assert report["tracked_samples"] == 400 and report["stable"]
