"""What the bus says: the gateway's view of the controller and the drive, from the frames themselves.

A python-can listener on the gateway's own bus connection (beside the controller's). It checks
every frame as a receiver would (E2E counter and CRC: :class:`bus.codec.FrameReceiver`), counts
them per message, and keeps the last ControllerStatus (the heartbeat), ControllerTelemetry,
ControllerEstimate, PlantStatus and VoltageCommand. The status file is built from :meth:`BusMonitor.snapshot`.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import can

from bus.codec import FrameCodec
from bus.secoc import receiver_for

__all__ = ["CONTROLLER_MESSAGES", "MESSAGES", "BusMonitor"]

CONTROLLER_MESSAGES = ("VoltageCommand", "ControllerStatus", "ControllerTelemetry", "ControllerEstimate")
MESSAGES = (*CONTROLLER_MESSAGES, "ForceMeasurement", "PlantStatus")


def _plain(value: Any) -> Any:
    """cantools' NamedSignalValue -> its name; numbers stay numbers."""
    name = getattr(value, "name", None)
    return name if isinstance(name, str) else value


class BusMonitor(can.Listener):
    def __init__(self, codec: FrameCodec | None = None) -> None:
        self._rx = receiver_for(MESSAGES, codec or FrameCodec())  # SecOC-checked for a SecOCCodec
        self._controller_ids = frozenset(self._rx.codec.message(n).frame_id for n in CONTROLLER_MESSAGES)
        #: frames with the controller's IDs seen, valid or not (to know when the log has them all)
        self.controller_frames = 0
        self._lock = threading.Lock()
        self._counts = dict.fromkeys(MESSAGES, 0)
        self._last: dict[str, tuple[dict[str, Any], float]] = {}
        self.frames = 0
        self.error_frames = 0
        self.heartbeats = 0
        #: set once a ControllerStatus 'safe' or 'stopped' went by: the controller's last frame
        self.final_status = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        now = time.monotonic()
        with self._lock:
            self.frames += 1
            if msg.arbitration_id in self._controller_ids:
                self.controller_frames += 1
            if msg.is_error_frame:
                self.error_frames += 1
            frame = self._rx.accept(msg)
            if frame is None:
                return
            self._counts[frame.name] += 1
            if frame.name != "ForceMeasurement":  # 1 kHz; kept only as a count
                self._last[frame.name] = (frame.signals, now)
            if frame.name == "ControllerStatus":
                self.heartbeats += 1
                if _plain(frame.signals["state"]) in ("safe", "stopped"):
                    self.final_status.set()

    def _signals(self, name: str, now: float, keys: tuple[str, ...]) -> dict[str, Any] | None:
        last = self._last.get(name)
        if last is None:
            return None
        signals, seen = last
        out = {key: _plain(signals[key]) for key in keys}
        out["age_s"] = round(now - seen, 3)
        return out

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready: counters and the last heartbeat, telemetry, estimate, drive status and command."""
        now = time.monotonic()
        with self._lock:
            stats = self._rx.stats
            return {
                "frames": {
                    "seen": self.frames,
                    "accepted": dict(self._counts),
                    "rejected": dict(stats["rejected"]),
                    "lost": stats["lost"],
                    "error_frames": self.error_frames,
                },
                "heartbeats": self.heartbeats,
                "controller": self._signals("ControllerStatus", now, ("state", "fault_code", "cycle_count")),
                "telemetry": self._signals(
                    "ControllerTelemetry", now, ("mass", "spring", "damper", "controller_mode")
                ),
                "estimate": self._signals("ControllerEstimate", now, ("k_env", "k_env_std", "trusted")),
                "drive": self._signals(
                    "PlantStatus", now, ("state", "watchdog_tripped", "fault_code", "applied_voltage")
                ),
                "last_command": self._signals("VoltageCommand", now, ("voltage_cmd", "controller_mode")),
            }
