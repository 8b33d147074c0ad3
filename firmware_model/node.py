"""The plant-emulator process: drive firmware + physics on a CAN bus.

- ``realtime``: ticks at the drive's own rate (absolute deadlines); between ticks it blocks on
  the bus and keeps the newest valid command, latched at the next tick.
- ``lockstep``: one tick per valid command. Until the first command arrives it repeats its
  first measurement every 50 ms, so a controller that starts later still finds it. A frame
  identical to the command last applied (the controller re-sends it when its answer is
  late: the E2E check rejects it as a duplicate) is answered with the last measurement
  again, without a tick: each command moves the plant exactly once, whichever frame was lost.

It publishes ForceMeasurement every tick and PlantStatus at ``heartbeat_hz``; SIGTERM/SIGINT
stop it with 0 V applied and a final 'stopped' status.

``[plant] k_env_schedule`` runs on the emulator's own clock (ticks since it started), unless the
node is given a profile clock (``profile_clock``: a pipe from whoever runs the experiment, never
the controller): lines ``PROFILE_SAMPLE END_SAMPLE``, "the run's force-reference profile is at
this sample now and runs to that one, then rests" (:meth:`DriveFirmware.follow_profile`), read
without blocking before every tick.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from dataclasses import dataclass, field

import can

from bus.codec import FrameCodec
from firmware_model.firmware import DriveFirmware, DriveState, Measurement
from rtforce.core.bus_auth import node_codec, node_receiver
from rtforce.core.config import Config
from rtforce.core.drive import compile_now
from rtforce.core.physics import configured_plant
from rtforce.core.runtime import FixedRateScheduler, RtConfig, StallLog, realtime_section

__all__ = ["PlantNode", "PlantReport", "ProfileClock", "build_firmware"]

_NS = 1_000_000_000
_ANNOUNCE_S = 0.05
_STATE_NAMES = {
    DriveState.INIT: "init",
    DriveState.RUNNING: "running",
    DriveState.WATCHDOG_FAULT: "watchdog_fault",
    DriveState.STOPPED: "stopped",
    DriveState.DISARMED: "disarmed",
    DriveState.FORCE_FAULT: "force_fault",
}
_FAULT_CODES = {DriveState.WATCHDOG_FAULT: "command_timeout", DriveState.FORCE_FAULT: "force_limit"}


@dataclass
class PlantReport:
    ticks: int
    state: str
    frames: dict
    sent: int
    watchdog: dict = field(default_factory=dict)  # DriveFirmware.watchdog_report()
    republished: int = 0  # lockstep: answers repeated for a re-sent command
    # real time: deadlines the emulator itself missed, and its longest gaps between two ticks
    # (StallLog: [end_ns, gap_ms]): a stall of the emulator's host, not of the bus
    overruns: int = 0
    stalls: list[list[float]] = field(default_factory=list)
    protection: dict = field(default_factory=dict)  # DriveFirmware.protection_report()
    # the true stiffness's changes: [tick, schedule's clock sample, k_env (N/rad)]; and, with a
    # profile clock, how many reports it read and the lines it could not parse
    k_env_changes: list[list[float]] = field(default_factory=list)
    profile_clock: dict = field(default_factory=dict)


def build_firmware(config: Config) -> DriveFirmware:
    """The drive firmware the configuration describes (same limits as the simulator)."""
    ts = config.loop.ts
    return DriveFirmware(
        configured_plant(config),
        k_env=config.plant.k_env,
        k_env_schedule=config.plant.k_env_schedule,
        voltage_limit=config.drive.voltage_limit,
        slew_per_tick=config.drive.slew_rate * ts,
        command_resolution=config.drive.command_resolution,
        watchdog_periods=config.firmware.watchdog_periods,
        missing_command=config.firmware.missing_command,
        force_resolution=config.sensor.force_resolution,
        position_resolution=config.sensor.position_resolution,
        force_noise_std=config.sensor.force_noise_std,
        seed=config.sensor.seed,
        force_limit=config.firmware.force_limit,
    )


class ProfileClock:
    """Reads the run's profile clock from a pipe without blocking and hands it to the firmware."""

    def __init__(self, fd: int, firmware: DriveFirmware) -> None:
        self._fd = fd
        self._firmware = firmware
        self._buffer = b""
        self._open = True
        self.reports = 0
        self.bad_lines = 0
        os.set_blocking(fd, False)
        firmware.hold_profile_clock()

    def poll(self) -> None:
        """Apply every complete line that has arrived (a pipe closed: the clock keeps its course)."""
        if not self._open:
            return
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        if not data:
            self._open = False
            return
        *lines, self._buffer = (self._buffer + data).split(b"\n")
        for line in lines:
            self._apply(line)

    def _apply(self, line: bytes) -> None:
        try:
            profile_sample, end_sample = (int(field) for field in line.split())
        except ValueError:
            self.bad_lines += 1
            return
        self._firmware.follow_profile(profile_sample, end_sample)
        self.reports += 1

    def to_dict(self) -> dict:
        """For the node's report: reports applied, lines refused, the clock's sample now."""
        return {"reports": self.reports, "bad_lines": self.bad_lines, "at": self._firmware.schedule_sample()}


class PlantNode:
    def __init__(
        self,
        config: Config,
        bus: can.BusABC,
        *,
        mode: str,
        codec: FrameCodec | None = None,
        profile_clock: int | None = None,
    ) -> None:
        """``profile_clock``: a readable file descriptor carrying the run's profile clock (see
        the module); None: the schedule runs on the emulator's own clock."""
        self.config = config
        self.bus = bus
        self.mode = mode
        self.codec = node_codec(config, codec)  # authenticated under [bus] authentication
        # the controller's status arms or disarms the drive; its telemetry and stiffness estimate
        # are checked and counted
        self.rx = node_receiver(
            config,
            ["VoltageCommand", "ControllerStatus", "ControllerTelemetry", "ControllerEstimate"],
            self.codec,
        )
        self.firmware = build_firmware(config)
        self.profile_clock = None if profile_clock is None else ProfileClock(profile_clock, self.firmware)
        compile_now()
        self.sent = 0
        self.republished = 0
        self._command_id = self.codec.message("VoltageCommand").frame_id
        self._last_command_data = b""
        self._signalled = 0
        self._heartbeat_every = max(1, round(config.loop.rate_hz / config.firmware.heartbeat_hz))
        self.overruns = 0
        self.stalls = StallLog(threshold_ns=3 * round(config.loop.ts * _NS))
        self._reported_state = self.firmware.state

    def _publish(self, measurement: Measurement) -> None:
        signals = {
            "force": measurement.force,
            "position": measurement.position,
            # before the first command: 15, the counter before the controller's first (0)
            "applied_command_counter": measurement.applied_counter % 16,
        }
        self.bus.send(self.codec.encode("ForceMeasurement", signals))
        self.sent += 1
        # a change of state is told at once, not at the next heartbeat
        if self.firmware.sample % self._heartbeat_every == 0 or self.firmware.state != self._reported_state:
            self._publish_status()

    def _publish_status(self) -> None:
        fw = self.firmware
        status = {
            "state": _STATE_NAMES[fw.state],
            "watchdog_tripped": int(fw.watchdog_tripped),
            "applied_voltage": fw.applied,
            "fault_code": _FAULT_CODES.get(fw.state, "none"),
        }
        self._reported_state = fw.state
        self.bus.send(self.codec.encode("PlantStatus", status))
        self.sent += 1

    def _accept(self, msg: can.Message) -> bool:
        frame = self.rx.accept(msg)
        if frame is None:
            return False
        if frame.name == "ControllerStatus":
            self.firmware.controller_status(
                str(frame.signals["state"]), float(frame.signals["voltage_ceiling"])
            )
        if frame.name != "VoltageCommand":
            return False
        self.firmware.command(float(frame.signals["voltage_cmd"]), int(frame.counter))
        self._last_command_data = bytes(msg.data)
        return True

    def _is_repeat(self, msg: can.Message) -> bool:
        """The very frame of the command applied last (a re-send, or a duplicate on the bus)."""
        return (
            msg.arbitration_id == self._command_id
            and not msg.is_extended_id
            and bytes(msg.data) == self._last_command_data
        )

    def _receive_for(self, seconds: float) -> None:
        end = time.monotonic_ns() + int(seconds * _NS)
        while (remaining := end - time.monotonic_ns()) > 0:
            msg = self.bus.recv(timeout=remaining / _NS)
            if msg is None:
                return
            self._accept(msg)

    def _run_realtime(self) -> None:
        scheduler = FixedRateScheduler(
            self.config.loop.rate_hz, spin_s=self.config.runtime.spin_us * 1e-6, sleep=self._receive_for
        )
        self._publish(self.firmware.measure())
        while not self._signalled:
            timing = scheduler.wait_next()
            self.stalls.wake(timing.wake_ns)
            self.overruns += timing.missed
            if self.profile_clock is not None:
                self.profile_clock.poll()
            self._publish(self.firmware.tick(excused=timing.missed > 0))

    def _run_lockstep(self) -> None:
        last = self.firmware.measure()
        next_announce = 0.0
        started = False
        while not self._signalled:
            if not started and time.monotonic() >= next_announce:
                self._publish(last)
                next_announce = time.monotonic() + _ANNOUNCE_S
            msg = self.bus.recv(timeout=_ANNOUNCE_S)
            if msg is None:
                continue
            if self._accept(msg):
                started = True
                if self.profile_clock is not None:
                    self.profile_clock.poll()
                last = self.firmware.tick()
                self._publish(last)
            elif started and self._is_repeat(msg):
                self.republished += 1
                self._publish(last)

    def request_stop(self) -> None:
        """Stop a running node from another thread (as SIGTERM does); it ends at its next tick."""
        self._signalled = self._signalled or int(signal.SIGTERM)

    def run(self, *, handle_signals: bool = True) -> PlantReport:
        """Run until stopped. ``handle_signals=False`` for a node on a thread other than the main
        one (Python delivers signals to the main thread only): stop it with :meth:`request_stop`."""
        signals = (signal.SIGTERM, signal.SIGINT) if handle_signals else ()
        previous = {sig: signal.signal(sig, self._handle_signal) for sig in signals}
        rt = RtConfig(fifo=self.mode == "realtime", priority=self.config.firmware.priority, lock_memory=False)
        try:
            with realtime_section(rt):
                self._run_realtime() if self.mode == "realtime" else self._run_lockstep()
        finally:
            self.firmware.stop()
            with contextlib.suppress(can.CanError):
                self._publish_status()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return PlantReport(
            self.firmware.sample,
            _STATE_NAMES[self.firmware.state],
            self.rx.stats,
            self.sent,
            self.firmware.watchdog_report(),
            self.republished,
            self.overruns,
            self.stalls.to_list(),
            self.firmware.protection_report(),
            self.firmware.k_env_changes,
            {} if self.profile_clock is None else self.profile_clock.to_dict(),
        )

    def _handle_signal(self, signum: int, _frame: object) -> None:
        self._signalled = signum
