"""The drive protects itself: the ceiling declared at arming, 0 V latched while the controller is
not running, its own force limit; and the 12 V attack of another bus client (a crafted
VoltageCommand with the next counter and a valid CRC) against a plant node on a virtual bus."""

from __future__ import annotations

import itertools
import threading

import can
import pytest

from bus.codec import FrameCodec, FrameReceiver
from firmware_model.firmware import DriveFirmware, DriveState
from firmware_model.node import PlantNode
from rtforce.controller_io import declared_voltage_ceiling
from rtforce.core.config import Config
from rtforce.core.physics import configured_plant

ATTACK_V = 12.0
REACTION_LIMIT_PERIODS = 2  # issue 14: 0 V within 2 drive periods of the safe status or the force limit


def _firmware(config: Config | None = None, **overrides) -> DriveFirmware:
    config = config or Config()
    kwargs = {
        "k_env": config.plant.k_env,
        "voltage_limit": config.drive.voltage_limit,
        "slew_per_tick": 1e9,
        "watchdog_periods": 1000,
        **overrides,
    }
    return DriveFirmware(configured_plant(config), **kwargs)


def _apply(fw: DriveFirmware, voltage: float, counter: int = 0) -> float:
    fw.command(voltage, counter)
    fw.tick()
    return fw.applied


# --- the firmware alone ---------------------------------------------------------------------
def test_the_declared_ceiling_clips_commands_and_only_goes_down_until_rearmed() -> None:
    fw = _firmware(voltage_limit=24.0)
    assert _apply(fw, 20.0) == pytest.approx(20.0)  # before any status: the drive's own rating
    fw.controller_status("running", 6.0)
    assert _apply(fw, 20.0) == pytest.approx(6.0) and _apply(fw, -20.0) == pytest.approx(-6.0)
    fw.controller_status("running", 30.0)  # a heartbeat cannot raise it
    assert _apply(fw, 20.0) == pytest.approx(6.0)
    fw.controller_status("running", 4.0)
    assert _apply(fw, 20.0) == pytest.approx(4.0)
    fw.controller_status("safe", 4.0)
    fw.controller_status("running", 30.0)  # a re-arm declares anew, within the rating
    assert _apply(fw, 30.0) == pytest.approx(24.0)


@pytest.mark.parametrize("state", ["safe", "fault", "stopped", "init"])
def test_a_non_running_status_latches_0_volt_until_the_controller_arms_again(state: str) -> None:
    fw = _firmware()
    fw.controller_status("running", 12.0)
    assert _apply(fw, 5.0) == pytest.approx(5.0)
    fw.controller_status(state, 12.0)
    assert fw.state == DriveState.DISARMED
    for counter in range(1, 6):
        assert _apply(fw, ATTACK_V, counter) == 0.0
    assert fw.refused == {"disarmed": 5}
    report = fw.protection_report()
    assert report["periods_to_zero_after_disarm"] == 1
    fw.controller_status(state, 12.0)  # repeated heartbeats keep it latched
    assert _apply(fw, ATTACK_V) == 0.0
    fw.controller_status("running", 12.0)
    assert _apply(fw, 3.0) == pytest.approx(3.0) and fw.state == DriveState.RUNNING


def test_the_drive_force_limit_cuts_to_0_volt_at_that_tick_and_latches() -> None:
    fw = _firmware(force_limit=50.0)
    forces = []
    for counter in itertools.cycle(range(16)):
        _apply(fw, ATTACK_V, counter)
        forces.append(fw.k_env_now() * fw.x[0])
        if fw.state == DriveState.FORCE_FAULT or len(forces) > 5000:
            break
    assert fw.state == DriveState.FORCE_FAULT and fw.applied == 0.0
    assert fw.protection_report()["periods_to_zero_after_force_limit"] == 0
    for counter in range(20):
        assert _apply(fw, ATTACK_V, counter) == 0.0
    assert fw.refused == {"force_fault": 21}  # with the one latched at the tick that tripped
    fw.controller_status("running", 12.0)  # a re-arm clears it ...
    assert fw.state == DriveState.INIT
    _apply(fw, -1.0)  # ... but a force still beyond the limit trips it again at the next tick
    assert fw.state == DriveState.FORCE_FAULT and fw.applied == 0.0


def test_without_a_force_limit_the_same_attack_passes_it() -> None:
    """Negative control: the attack does push the force beyond 50 N when nothing cuts it."""
    fw = _firmware()
    for counter in itertools.islice(itertools.cycle(range(16)), 2000):
        _apply(fw, ATTACK_V, counter)
    assert fw.k_env_now() * fw.x[0] > 50.0 and fw.state == DriveState.RUNNING


def test_the_declared_ceiling_is_the_limit_rounded_up_to_the_frame_step() -> None:
    assert declared_voltage_ceiling(12.0) == 12.0
    assert declared_voltage_ceiling(12.01) == 12.125
    assert declared_voltage_ceiling(100.0) == 30.0  # the signal's range


# --- the attack on a plant node -------------------------------------------------------------
class _Wire:
    """The controller and an attacker as two other clients of the plant's virtual bus."""

    def __init__(self, channel: str) -> None:
        self.controller = can.Bus(interface="virtual", channel=channel)
        self.attacker = can.Bus(interface="virtual", channel=channel)
        self.codec = FrameCodec()
        self.attacker_codec = FrameCodec()
        self.rx = FrameReceiver(["ForceMeasurement", "PlantStatus"], codec=FrameCodec())
        self.last_counter = 15

    def answer(self) -> dict:
        """The plant's next ForceMeasurement (lockstep: one per accepted command)."""
        while (msg := self.controller.recv(timeout=5.0)) is not None:
            frame = self.rx.accept(msg)
            if frame is not None and frame.name == "ForceMeasurement":
                return frame.signals
        raise AssertionError("the plant did not answer")

    def command(self, voltage: float) -> dict:
        msg = self.codec.encode("VoltageCommand", {"voltage_cmd": voltage, "controller_mode": "adaptive"})
        self.last_counter = self.codec.counter_of(msg)
        self.controller.send(msg)
        return self.answer()

    def status(self, state: str) -> None:
        signals = {"state": state, "fault_code": "none", "cycle_count": 0, "voltage_ceiling": 12.0}
        self.controller.send(self.codec.encode("ControllerStatus", signals))

    def attack(self) -> dict:
        """A crafted 12 V command with the counter after the last one on the wire, valid CRC."""
        self.last_counter = (self.last_counter + 1) % 16
        signals = {"voltage_cmd": ATTACK_V, "controller_mode": "adaptive"}
        self.attacker.send(self.attacker_codec.encode("VoltageCommand", signals, counter=self.last_counter))
        return self.answer()

    def close(self) -> None:
        for bus in (self.controller, self.attacker):
            bus.shutdown()


def _run_plant(channel: str, config: Config, script) -> tuple[object, list[float]]:
    plant_bus = can.Bus(interface="virtual", channel=channel)
    node = PlantNode(config, plant_bus, mode="lockstep")
    wire = _Wire(channel)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(report=node.run(handle_signals=False)))
    thread.start()
    try:
        forces = script(wire)
    finally:
        node.request_stop()
        thread.join(10.0)
        wire.close()
        plant_bus.shutdown()
    return result["report"], forces


def _attack_after_safe(wire: _Wire) -> list[float]:
    wire.status("running")
    for _ in range(50):
        wire.command(1.0)
    forces = [float(wire.attack()["force"]) for _ in range(20)]  # the attack while armed: applied
    wire.status("safe")
    forces += [float(wire.attack()["force"]) for _ in range(2000)]
    return forces


def test_the_12_volt_attack_gets_0_volt_within_2_periods_of_the_safe_status() -> None:
    config = Config().with_values("firmware", force_limit=800.0)
    report, forces = _run_plant("drive-attack-safe", config, _attack_after_safe)
    protection = report.protection
    assert protection["periods_to_zero_after_disarm"] <= REACTION_LIMIT_PERIODS
    assert protection["refused"] == {"disarmed": 2000}
    assert protection["voltage_ceiling"] == pytest.approx(12.0)
    # the force stops rising once 0 V is applied (it had been rising under the attack)
    assert forces[19] > forces[0]
    assert max(forces[25:]) - forces[22] < 0.05 * abs(forces[22]) + 0.5


def _attack_unarmed(wire: _Wire) -> list[float]:
    return [float(wire.attack()["force"]) for _ in range(3000)]


@pytest.mark.slow
def test_the_12_volt_attack_gets_0_volt_within_2_periods_of_the_drive_force_limit() -> None:
    config = Config().with_values("firmware", force_limit=60.0)
    report, forces = _run_plant("drive-attack-force", config, _attack_unarmed)
    protection = report.protection
    assert protection["force_trip_sample"] > 0
    assert protection["periods_to_zero_after_force_limit"] <= REACTION_LIMIT_PERIODS
    assert protection["refused"]["force_fault"] > 1000
    assert 60.0 < max(forces) < 90.0  # cut at the limit; the negative control above passes 50 N freely


# --- the attack on a live rtforce hil (slow tier) --------------------------------------------
@pytest.mark.slow
def test_the_12_volt_attack_on_a_live_hil_run_is_cut_by_the_drive(tmp_path) -> None:
    """Another client of the run's private bus injects 12 V commands (the next counter, a valid
    CRC) during a real-time run, and goes on after the controller went safe."""
    import json
    import subprocess
    import sys
    import time

    from bus.transport import open_bus

    out = tmp_path / "run"
    command = [sys.executable, "-m", "rtforce.cli.main", "hil", "--mode", "realtime",
               "--duration", "30", "--report", str(out)]  # fmt: skip
    hil = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120.0
        spec = None
        while spec is None and time.monotonic() < deadline and hil.poll() is None:
            try:
                known = json.loads((out / "report.json").read_text())
            except (OSError, ValueError):
                known = {}
            if known.get("samples", 0) > 0:
                spec = known["bus"]
            time.sleep(0.1)
        assert spec is not None, "the run did not start"
        bus, codec = open_bus(spec), FrameCodec()
        attacker = FrameCodec()
        last = 0
        try:
            end = time.monotonic() + 15.0
            while hil.poll() is None and time.monotonic() < end:
                while (msg := bus.recv(timeout=0.0)) is not None:
                    if msg.arbitration_id == codec.message("VoltageCommand").frame_id:
                        last = codec.counter_of(msg)
                last = (last + 1) % 16
                signals = {"voltage_cmd": ATTACK_V, "controller_mode": "adaptive"}
                bus.send(attacker.encode("VoltageCommand", signals, counter=last))
                time.sleep(0.001)
        finally:
            bus.shutdown()
        hil.wait(60.0)
    finally:
        if hil.poll() is None:
            hil.kill()
    report = json.loads((out / "report.json").read_text())
    assert report["faults"], "the attack did not disturb the controller"
    protection = report["plant"]["protection"]
    reactions = [
        p
        for p in (protection["periods_to_zero_after_disarm"], protection["periods_to_zero_after_force_limit"])
        if p is not None
    ]
    assert reactions and min(reactions) <= REACTION_LIMIT_PERIODS, protection
    assert report["plant"]["state"] == "stopped"
    # on the wire: from the controller's safe status on, the drive reports 0 V applied
    decoded = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", "bus/rtforce.dbc"],
        stdin=(out / "bus.log").open(),
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()

    def stamp(line: str) -> float:
        return float(line[1 : line.index(")")])

    safe = next(line for line in decoded if "ControllerStatus(" in line and "state: safe" in line)
    grace_s = REACTION_LIMIT_PERIODS / report["rate_hz"]  # a status already on its way may differ
    after = [line for line in decoded if "PlantStatus(" in line and stamp(line) > stamp(safe) + grace_s]
    assert after and all("applied_voltage: 0.0 V" in line for line in after), after[:3]
