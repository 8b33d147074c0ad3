"""The controller's I/O over a python-can bus: read the plant's newest state, write the command.

Frames are stashed with their arrival time (``CLOCK_MONOTONIC``) in preallocated buffers as
they arrive while the loop waits; a cycle then checks them all (E2E, in
:class:`bus.codec.FrameReceiver`) and keeps the newest valid force frame. Every command goes
through the safety filter: a non-finite voltage becomes 0 V, any other is clipped to the
drive's limit and to the VoltageCommand frame's range (the loader refuses a limit beyond the
frame; this is the second line), and a command that still cannot be encoded goes out as 0 V.
Per cycle nothing here creates a container of its own (the command's signal
dict is reused); what python-can and the codec create per frame is theirs.
"""

from __future__ import annotations

import math
import time
from array import array
from typing import Any

import can

from bus.codec import FrameCodec
from bus.errors import FrameEncodeError
from bus.frames import signal_facts
from rtforce.core.bus_auth import node_codec, node_receiver
from rtforce.core.config import Config
from rtforce.core.runtime import LoopStatistics
from rtforce.laws import MODE_NAMES, MODE_SAFE

__all__ = ["ControllerIO", "declared_voltage_ceiling", "estimate_signals", "voltage_command_step"]

_NS = 1_000_000_000
_SAFE_REPEATS = 3
_RECEIVED = ("ForceMeasurement", "PlantStatus")  # the plant's frames the controller reads
_STASH_SIZE = 64  # frames held between two cycles before the stash grows (only after a stall)
_STATUS_FAULT = {  # a controller fault -> ControllerStatus.fault_code (DBC FaultCodeTable)
    "none": "none",
    "force_timeout": "force_timeout",
    "comm_quality": "comm_quality",
    "sensor_fault": "sensor_fault",
    "band_excursion": "internal",
    "plant_watchdog": "command_timeout",
    "supervisor_lost": "internal",
    "user_stop": "user_stop",
    "bus_error": "bad_frames",
}


def voltage_command_step() -> float:
    """The VoltageCommand frame's resolution (V): what a command is rounded to on the wire."""
    return signal_facts("VoltageCommand", "voltage_cmd").scale


def declared_voltage_ceiling(voltage_limit: float) -> float:
    """The ceiling the heartbeat declares to the drive (V): ``voltage_limit`` rounded up to the
    ControllerStatus signal's step (never below a command we send), within its range."""
    facts = signal_facts("ControllerStatus", "voltage_ceiling")
    steps = math.ceil(voltage_limit / facts.scale - 1e-9)
    return min(max(steps * facts.scale, facts.minimum), facts.maximum)


def estimate_signals(k_env: float, variance: float, trusted: bool) -> dict[str, Any]:
    """The ControllerEstimate frame's signals for a stiffness estimate (N/rad, its variance in
    (N/rad)^2): each value clipped to its signal's range; an infinite (or non-finite) variance,
    an estimate not confirmed, goes out as the std signal's maximum, which the DBC reads as
    unknown."""
    k_facts = signal_facts("ControllerEstimate", "k_env")
    std_facts = signal_facts("ControllerEstimate", "k_env_std")
    std = math.sqrt(variance) if math.isfinite(variance) and variance >= 0.0 else std_facts.maximum
    k_env = k_env if math.isfinite(k_env) else k_facts.maximum
    return {
        "trusted": int(bool(trusted)),
        "k_env": min(max(k_env, k_facts.minimum), k_facts.maximum),
        "k_env_std": min(max(std, std_facts.minimum), std_facts.maximum),
    }


class ControllerIO:
    """One controller's bus: the stash of received frames, the command out, the counts."""

    def __init__(self, config: Config, bus: can.BusABC, codec: FrameCodec, stats: LoopStatistics) -> None:
        self.bus = bus
        self.codec = codec = node_codec(config, codec)  # authenticated under [bus] authentication
        self.stats = stats  # round trips are recorded into it
        frame = signal_facts("VoltageCommand", "voltage_cmd")
        self._voltage_range = (
            max(-config.drive.voltage_limit, frame.minimum),
            min(config.drive.voltage_limit, frame.maximum),
        )
        self._voltage_ceiling = declared_voltage_ceiling(config.drive.voltage_limit)
        self.unencodable = 0  # commands that could not be encoded even clipped, sent as 0 V
        self.rx = node_receiver(config, _RECEIVED, codec)
        self.backlog_rx = node_receiver(config, _RECEIVED, codec)  # frames queued before the start
        # frames received between two cycles, with their arrival times (preallocated: no tuple,
        # no list growth per frame)
        self._stash_msgs: list[can.Message | None] = [None] * _STASH_SIZE
        self._stash_ns = array("q", bytes(8 * _STASH_SIZE))
        self._stashed = 0
        self._command_signals: dict[str, Any] = {"voltage_cmd": 0.0, "controller_mode": MODE_NAMES[MODE_SAFE]}
        self._send_ns = [0] * 16  # per E2E counter: when that command was sent
        self.sent = 0
        self.resent = 0
        self.last_counter = -1  # the E2E counter of the last command sent
        self.last_command_msg: can.Message | None = None
        self.plant_watchdog = False  # a PlantStatus frame said the drive's watchdog tripped
        self.newest_arrival_ns = 0  # when the newest force frame taken arrived
        self.last_stashed_ns = 0  # when the last frame stashed arrived

    # -------------------------------------------------------------- receive
    def stash(self, msg: can.Message) -> None:
        """Keep ``msg`` with its arrival time until the next cycle looks at it."""
        n = self._stashed
        if n == len(self._stash_msgs):  # a backlog (after a stall): grow, off the usual path
            self._stash_msgs.extend([None] * n)
            self._stash_ns.extend(array("q", bytes(8 * n)))
        self._stash_msgs[n] = msg
        self._stash_ns[n] = self.last_stashed_ns = time.monotonic_ns()
        self._stashed = n + 1

    def receive_for(self, seconds: float) -> None:
        """Block on the bus for up to ``seconds``, stashing frames with their arrival time."""
        end = time.monotonic_ns() + int(seconds * _NS)
        while True:
            remaining = end - time.monotonic_ns()
            if remaining <= 0:
                return
            msg = self.bus.recv(timeout=remaining / _NS)
            if msg is None:
                return
            self.stash(msg)

    def receive_pending(self) -> None:
        """Stash every frame already waiting on the bus, without waiting."""
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            self.stash(msg)

    def take_newest_measurement(self) -> Any:
        """Check every stashed frame; return the newest force frame (or None)."""
        newest = None
        msgs, arrivals = self._stash_msgs, self._stash_ns
        i, n = 0, self._stashed
        while i < n:
            frame = self.rx.accept(msgs[i])
            msgs[i] = None
            if frame is None:
                pass
            elif frame.name == "ForceMeasurement":
                newest = frame
                self.newest_arrival_ns = arrivals[i]
                self._record_rtt(int(frame.signals["applied_command_counter"]), arrivals[i])
            elif frame.name == "PlantStatus" and int(frame.signals["watchdog_tripped"]):
                self.plant_watchdog = True
            i += 1
        self._stashed = 0
        return newest

    def wait_for_frame(self, until_ns: int) -> Any:
        """No new force frame at the deadline: wait for one until ``until_ns`` (bus jitter)."""
        while (remaining := until_ns - time.monotonic_ns()) > 0:
            msg = self.bus.recv(timeout=remaining / _NS)
            if msg is None:
                return None
            self.stash(msg)
            frame = self.take_newest_measurement()
            if frame is not None:
                return frame
        return None

    def drain_backlog(self, deadline_s: float) -> None:
        """Check and count the frames queued while we started (by a receiver of their own), then
        drop them: a receive queue that filled while we started (SocketCAN drops the newest
        frames once a socket's buffer is full) has counter gaps that are no loss of the run."""
        while (msg := self.bus.recv(timeout=0.0)) is not None and time.monotonic() < deadline_s:
            self.backlog_rx.accept(msg)

    def is_latched(self, frame: Any) -> bool:
        """The force frame shows our last command applied at its tick."""
        return int(frame.signals["applied_command_counter"]) == self.last_counter

    def _record_rtt(self, counter: int, arrival_ns: int) -> None:
        sent_ns = self._send_ns[counter]
        if sent_ns and arrival_ns > sent_ns:
            self.stats.record_rtt_ns(arrival_ns - sent_ns)
            self._send_ns[counter] = 0

    # ----------------------------------------------------------------- send
    def send_command(self, voltage: float, mode: int) -> int:
        """Send one command through the safety filter (finite, within the drive's limit and the
        frame's range; 0 V if it still cannot be encoded); its counter."""
        lowest, highest = self._voltage_range
        if not math.isfinite(voltage):
            voltage, mode = 0.0, MODE_SAFE
        voltage = min(max(voltage, lowest), highest)
        signals = self._command_signals  # reused (the codec copies it)
        signals["voltage_cmd"] = voltage
        signals["controller_mode"] = MODE_NAMES[mode]
        try:
            msg = self.codec.encode("VoltageCommand", signals)
        except FrameEncodeError:
            self.unencodable += 1
            signals["voltage_cmd"], signals["controller_mode"] = 0.0, MODE_NAMES[MODE_SAFE]
            msg = self.codec.encode("VoltageCommand", signals)
        counter = self.codec.counter_of(msg)
        self.last_command_msg = msg
        self.bus.send(msg)
        self._send_ns[counter] = time.monotonic_ns()
        self.sent += 1
        self.last_counter = counter
        return counter

    def resend_command(self) -> None:
        """The last command frame again, unchanged (the same E2E counter: a duplicate if it had arrived)."""
        if self.last_command_msg is not None:
            self.bus.send(self.last_command_msg)
            self.resent += 1

    def send_status(
        self, state: str, fault: str, cycle: int, telemetry: dict[str, Any], estimate: dict[str, Any]
    ) -> None:
        """The telemetry frame, the stiffness estimate (ControllerEstimate, signals from
        :func:`estimate_signals`) and the heartbeat (ControllerStatus), last: a listener that sees
        the final heartbeat (safe, stopped) has seen every frame the controller sent."""
        status = {
            "state": state,
            "fault_code": _STATUS_FAULT[fault],
            "cycle_count": cycle % 2**32,
            "voltage_ceiling": self._voltage_ceiling,
        }
        self.bus.send(self.codec.encode("ControllerTelemetry", telemetry))
        self.bus.send(self.codec.encode("ControllerEstimate", estimate))
        self.bus.send(self.codec.encode("ControllerStatus", status))
        self.sent += 3

    def send_safe_commands(self) -> None:
        """0 V, mode safe, a few times over (a lost frame must not leave the drive powered)."""
        for _ in range(_SAFE_REPEATS):
            try:
                self.bus.send(
                    self.codec.encode("VoltageCommand", {"voltage_cmd": 0.0, "controller_mode": "safe"})
                )
                self.sent += 1
            except can.CanError:
                break

    def frame_counts(self, **more: int) -> dict[str, Any]:
        """The report's frame counts: sent, re-sent, ``more``, the receiver's, the start-up backlog's."""
        return {
            "sent": self.sent,
            "resent": self.resent,
            **more,
            **self.rx.stats,
            "backlog": self.backlog_rx.stats,  # frames queued before we were ready: not the run's
        }
