"""The controller process: read the newest force frame, run the law, send the command.

Two modes over the very same bus and code:

- ``realtime``: a fixed-rate loop on absolute deadlines, phase-locked once to the plant's
  force frames (it wakes ``phase_offset`` of a period after they arrive). The time between
  deadlines is spent blocked on the bus, so every frame is timestamped when it arrives.
- ``lockstep``: one cycle per force frame; each command is answered by the plant with the
  frame that carries its counter, so a run goes as fast as the bus allows.

Reactions (libfranka-style: each fault named, the report carries the last cycles):
no new force frame for ``force_timeout_periods`` cycles -> ``force_timeout``; fewer than
``[safety] comm_quality_min`` of the last ``comm_quality_window`` cycles with a fresh valid
force frame -> ``comm_quality`` (our own overruns excused); a force reading that is not
finite, beyond ``force_limit``, or stuck while the commands should move it ->
``sensor_fault``; once the force is in the band for a reference value, an error beyond
``band + [safety] band_excursion`` -> ``band_excursion`` (a following-error limit: the hybrid
layer's prediction no longer holds, e.g. commands applied late); the drive's watchdog
tripped -> ``plant_watchdog``; supervisor gone -> ``supervisor_lost``; SIGTERM/SIGINT ->
``user_stop``. Each ends in the safe state: 0 V commanded, status safe (docs/safety.md).

Every command is filtered before it is sent: a non-finite voltage becomes 0 V, any other is
clipped to the drive's limit. A fresh frame that shows our last command was not applied in
time (lost or late: the applied-command counter lags) makes the cycle hold 0 V instead of
acting on a prediction that no longer holds; these are counted (``late_commands``). In
lockstep a lost frame is recovered by sending the very same command frame again (same E2E
counter): the plant, which rejects it as a duplicate if the first one had arrived, then
repeats its last answer instead of ticking twice.

Timing (the report's ``loop``): ``exec_us`` is the control step alone (``ControlLoop.cycle``),
``cycle_us`` the whole cycle from the wake to after the command was sent; per cycle the loop
creates no container of its own (frames are stashed in preallocated buffers, the command's
signal dict is reused); what python-can and the codec create per frame is theirs.
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
from array import array
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import can

from bus.codec import FrameCodec, FrameReceiver
from rtforce.controller import ControlLoop
from rtforce.core.config import Config
from rtforce.core.runtime import FixedRateScheduler, LoopStatistics, RtConfig, StallLog, realtime_section
from rtforce.laws import MODE_NAMES, MODE_SAFE
from rtforce.protocol import ControllerReport, Segment, Stop
from rtforce.system import build_system

__all__ = ["FAULTS", "ControllerNode"]

FAULTS = (
    "none", "force_timeout", "comm_quality", "sensor_fault", "band_excursion", "plant_watchdog",
    "supervisor_lost", "user_stop", "bus_error",
)  # fmt: skip
_STATUS_FAULT = {  # our fault -> ControllerStatus.fault_code (DBC FaultCodeTable)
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
_NS = 1_000_000_000
_SAFE_REPEATS = 3
_RECEIVED = ("ForceMeasurement", "PlantStatus")  # the plant's frames the controller reads
_STASH_SIZE = 64  # frames held between two cycles before the stash grows (only after a stall)
_PHASE_WINDOW = 500  # cycles over which the real-time loop checks its phase to the frames


class _Stopped(Exception):
    def __init__(self, fault: str, reason: str) -> None:
        super().__init__(reason)
        self.fault = fault
        self.reason = reason


class ControllerNode:
    """One controller process; ``run()`` returns its report and never leaves the drive powered."""

    def __init__(
        self,
        config: Config,
        bus: can.BusABC,
        link: Connection | None,
        *,
        mode: str,
        gains: tuple[float, float, float],
        codec: FrameCodec | None = None,
        duration: float | None = None,
        stream_every: int | None = None,
    ) -> None:
        """``stream_every``: hand a running segment over in pieces of this many samples (the
        supervisor joins them), so that a killed controller loses at most the last piece."""
        self.config = config
        self._stream_every = stream_every
        self.bus = bus
        self.link = link
        self.mode = mode
        self.codec = codec or FrameCodec()
        self.rx = FrameReceiver(_RECEIVED, codec=self.codec)
        self.backlog_rx = FrameReceiver(_RECEIVED, codec=self.codec)  # frames queued before the start
        self.system = build_system(config)
        self.loop = ControlLoop(self.system, gains)
        self.stats = LoopStatistics(rate_hz=config.loop.rate_hz)
        self.period_ns = round(_NS / config.loop.rate_hz)
        self.sent = 0
        self._queue: list[Segment] = []
        self._standalone_samples = None if duration is None else round(duration * config.loop.rate_hz)
        # frames received between two cycles, with their arrival times (preallocated: no tuple,
        # no list growth per frame)
        self._stash_msgs: list[can.Message | None] = [None] * _STASH_SIZE
        self._stash_ns = array("q", bytes(8 * _STASH_SIZE))
        self._stashed = 0
        self._command_signals: dict[str, Any] = {"voltage_cmd": 0.0, "controller_mode": MODE_NAMES[MODE_SAFE]}
        self._send_ns = [0] * 16
        self._last_counter = -1
        self._misses = 0
        self._stop_requested = False
        self._heartbeat_every = max(1, round(config.loop.rate_hz / config.runtime.heartbeat_hz))
        self._plant_watchdog = False
        self._signalled = 0
        self.resent = 0
        self.late = 0  # fresh frames that showed our previous command had not been applied in time
        self.rephased = 0  # times the real-time loop moved its phase to the frames' arrival
        self.stalls = StallLog(threshold_ns=3 * self.period_ns)
        self._newest_arrival_ns = 0
        self._last_command_msg: can.Message | None = None
        safety = config.safety
        # communication quality: 1 = a cycle without a fresh frame, over the last window cycles
        self._quality_ring = bytearray(safety.comm_quality_window)
        self._quality_at = 0
        self._quality_misses = 0
        self._quality_max_misses = math.floor(
            safety.comm_quality_window * (1.0 - safety.comm_quality_min) + 1e-9
        )
        # stuck sensor: identical readings while the commands that acted on them should move it
        self._force_per_volt = self.system.force_per_volt
        self._drive_zero_when_missing = config.firmware.missing_command == "zero"
        self._volt_step = float(self.codec.message("VoltageCommand").get_signal_by_name("voltage_cmd").scale)
        self._last_reading = math.nan
        self._stuck_run = 0
        self._stuck_push = 0.0
        self._u_prev1 = self._u_prev2 = 0.0  # commands of the last two cycles
        self._band_reference = math.nan  # the reference value the band check follows
        self._in_band = False  # the force has been in the band since that reference began
        self._prev_latched = False  # the previous cycle's frame showed the command before latched
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile the law (numba) before the first deadline, not inside it."""
        from rtforce.laws import controller_step, hold_step, new_state, rebase_state

        state = new_state()
        controller_step(state, self.loop.imp, self.system.loop, 0.0, 0.0, 0.0, 0.0)
        rebase_state(state, 0.0)
        hold_step(state, self.system.loop)

    # ----------------------------------------------------------------- frames
    def _stash(self, msg: can.Message) -> None:
        """Keep ``msg`` with its arrival time until the next cycle looks at it."""
        n = self._stashed
        if n == len(self._stash_msgs):  # a backlog (after a stall): grow, off the usual path
            self._stash_msgs.extend([None] * n)
            self._stash_ns.extend(array("q", bytes(8 * n)))
        self._stash_msgs[n] = msg
        self._stash_ns[n] = time.monotonic_ns()
        self._stashed = n + 1

    def _receive_for(self, seconds: float) -> None:
        """Block on the bus for up to ``seconds``, stashing frames with their arrival time."""
        end = time.monotonic_ns() + int(seconds * _NS)
        while True:
            remaining = end - time.monotonic_ns()
            if remaining <= 0:
                return
            msg = self.bus.recv(timeout=remaining / _NS)
            if msg is None:
                return
            self._stash(msg)

    def _take_newest_measurement(self) -> Any:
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
                self._newest_arrival_ns = arrivals[i]
                self._record_rtt(int(frame.signals["applied_command_counter"]), arrivals[i])
            elif frame.name == "PlantStatus" and int(frame.signals["watchdog_tripped"]):
                self._plant_watchdog = True
            i += 1
        self._stashed = 0
        return newest

    def _wait_for_frame(self, until_ns: int) -> Any:
        """No new force frame at the deadline: wait for one until ``until_ns`` (bus jitter)."""
        while (remaining := until_ns - time.monotonic_ns()) > 0:
            msg = self.bus.recv(timeout=remaining / _NS)
            if msg is None:
                return None
            self._stash(msg)
            frame = self._take_newest_measurement()
            if frame is not None:
                return frame
        return None

    def _record_rtt(self, counter: int, arrival_ns: int) -> None:
        sent_ns = self._send_ns[counter]
        if sent_ns and arrival_ns > sent_ns:
            self.stats.record_rtt_ns(arrival_ns - sent_ns)
            self._send_ns[counter] = 0

    def _send_command(self, voltage: float, mode: int) -> int:
        """Send one command through the safety filter: finite, within the drive's limit."""
        limit = self.config.drive.voltage_limit
        if not math.isfinite(voltage):
            voltage, mode = 0.0, MODE_SAFE
        voltage = min(max(voltage, -limit), limit)
        signals = self._command_signals  # reused (the codec copies it)
        signals["voltage_cmd"] = voltage
        signals["controller_mode"] = MODE_NAMES[mode]
        msg = self.codec.encode("VoltageCommand", signals)
        counter = msg.data[1] & 0x0F
        self._last_command_msg = msg
        self.bus.send(msg)
        self._send_ns[counter] = time.monotonic_ns()
        self.sent += 1
        return counter

    def _send_heartbeat(self, state: str, fault: str = "none") -> None:
        status = {"state": state, "fault_code": _STATUS_FAULT[fault], "cycle_count": self.loop.sample % 2**32}
        self.bus.send(self.codec.encode("ControllerStatus", status))
        segment = self.loop.segment
        mass, spring, damper = self.loop.gains
        telemetry = {
            "mass": min(max(mass, 0.01), 20.0),
            "spring": min(max(spring, 0.01), 20.0),
            "damper": min(max(damper, 1.0), 700.0),
            "controller_mode": MODE_NAMES[self.loop.last_mode],
            "pso_iteration": max(segment.iteration, 0) % 64 if segment else 0,
            "pso_particle": max(segment.particle, 0) % 64 if segment else 0,
        }
        self.bus.send(self.codec.encode("ControllerTelemetry", telemetry))
        self.sent += 2

    # --------------------------------------------------------------- segments
    def _poll_link(self, block: bool = False) -> None:
        if self.link is None:
            return
        try:
            while block or self.link.poll():
                message = self.link.recv()
                block = False
                if isinstance(message, Stop):
                    self._stop_requested = True
                elif isinstance(message, Segment):
                    self._queue.append(message)
        except (EOFError, OSError) as err:
            raise _Stopped("supervisor_lost", f"the supervisor link closed: {err or 'EOF'}") from None

    def _next_segment(self, *, wait: bool) -> None:
        """Start the next planned segment, or hold; in lockstep, wait for the plan instead."""
        if self.link is None:  # standalone: the profile with fixed gains, for duration or forever
            window = self.system.window_samples
            remaining = (
                window if self._standalone_samples is None else self._standalone_samples - self.loop.sample
            )
            if remaining <= 0:
                self._stop_requested = True
                return
            self.loop.begin(Segment("run", self.loop.gains, remaining, 0))
            return
        self._poll_link()
        while wait and not self._queue and not self._stop_requested and self.link is not None:
            self._poll_link(block=True)
        if self._queue:
            self.loop.begin(self._queue.pop(0))
        elif not self._stop_requested:
            self.loop.begin_hold()

    def _send_piece(self) -> None:
        try:
            self.link.send(self.loop.piece())
        except (BrokenPipeError, OSError) as err:
            raise _Stopped("supervisor_lost", f"the supervisor link closed: {err}") from None

    def _close_segment(self) -> None:
        result = self.loop.finish()
        if self.link is not None:
            try:
                self.link.send(result)
            except (BrokenPipeError, OSError) as err:
                raise _Stopped("supervisor_lost", f"the supervisor link closed: {err}") from None

    # ----------------------------------------------------------------- checks
    def _stop_on_reading(self, force: float, position: float, fault: str, reason: str) -> None:
        """Stop on a finite reading: that cycle is recorded (its reading, 0 V, mode safe)."""
        self.loop.hold_fresh(force, position)
        raise _Stopped(fault, reason)

    def _check_reading(self, force: float, position: float) -> None:
        """Sensor plausibility: finite, within the force limit, not stuck while pushed."""
        safety = self.config.safety
        if not (math.isfinite(force) and math.isfinite(position)):
            raise _Stopped(
                "sensor_fault", f"non-finite reading: force {force!r} N, position {position!r} rad"
            )
        if abs(force) > safety.force_limit:
            self._stop_on_reading(
                force,
                position,
                "sensor_fault",
                f"force reading {force:g} N beyond the +-{safety.force_limit:g} N limit "
                "([safety] force_limit)",
            )
        if force == self._last_reading:
            # the command sent two cycles ago acted over the interval that ends at this reading
            # (if the drive latched it: the last frame said so); count the readings it should
            # have moved, as the wire carried it (0 V stays put)
            push = abs(round(self._u_prev2 / self._volt_step)) * self._volt_step * self._force_per_volt
            if push > 0.0 and self._prev_latched:
                self._stuck_run += 1
                self._stuck_push += push
            if self._stuck_run >= safety.stuck_cycles and self._stuck_push >= safety.stuck_motion:
                self._stop_on_reading(
                    force,
                    position,
                    "sensor_fault",
                    f"force reading stuck at {force:g} N for {self._stuck_run} cycles while the commands "
                    f"should have moved it {self._stuck_push:.3g} N "
                    "(a frozen sensor, or a drive that does not act)",
                )
        else:
            self._stuck_run, self._stuck_push = 0, 0.0
        self._last_reading = force

    def _check_band(self, force: float, position: float) -> None:
        """Following error: once the force has entered the band for the present reference
        value, it must stay within band + ``[safety] band_excursion``."""
        limit = self.config.safety.band_excursion
        reference = self.loop.reference_now
        if reference != self._band_reference:
            self._band_reference, self._in_band = reference, False
        error = abs(reference - force)
        band = self.config.hybrid.band
        if error <= band:
            self._in_band = True
        elif self._in_band and limit > 0.0 and error > band + limit:
            self._stop_on_reading(
                force,
                position,
                "band_excursion",
                f"force error {reference - force:+.4g} N beyond the +-{band:g} N band by more than "
                f"{limit:g} N ([safety] band_excursion) after it had entered it",
            )

    def _command_in_time(self, latched: bool) -> bool:
        """Did the drive latch our last command at this tick? If it was lost or late, the drive
        applies 0 V (``[firmware] missing_command = "zero"``) or the command before (``hold``)
        over this interval; when that differs from what we sent, the law's prediction is off by
        it, and this cycle holds (0 V) instead of acting on a wrong prediction."""
        if self._last_counter < 0 or latched:
            return True
        step = self._volt_step
        instead = 0.0 if self._drive_zero_when_missing else self._u_prev2
        if round(self._u_prev1 / step) == round(instead / step):
            return True  # the drive did the same all the same
        self.late += 1
        return False

    def _track_quality(self, missed: bool) -> None:
        """libfranka-like communication quality: fresh frames over the last window cycles."""
        ring, at = self._quality_ring, self._quality_at
        self._quality_misses += int(missed) - ring[at]
        ring[at] = int(missed)
        self._quality_at = (at + 1) % len(ring)
        if self._quality_misses > self._quality_max_misses:
            window = len(ring)
            raise _Stopped(
                "comm_quality",
                f"communication quality {1 - self._quality_misses / window:.2f} over the last "
                f"{window} cycles (< [safety] comm_quality_min {self.config.safety.comm_quality_min:g})",
            )

    # ------------------------------------------------------------------ cycle
    def _cycle(self, frame: Any, *, excused: bool = False) -> None:
        """``excused``: this process itself overran (a CPU stall); a missing frame then says
        nothing about the plant and is not counted toward the force timeout."""
        fresh = frame is not None
        in_time = True
        if fresh:
            self._misses = 0
            force, position = float(frame.signals["force"]), float(frame.signals["position"])
            self._check_reading(force, position)
            self._check_band(force, position)
            latched = int(frame.signals["applied_command_counter"]) == self._last_counter
            in_time = self._command_in_time(latched)
            self._prev_latched = latched
        else:
            self._misses += 0 if excused else 1
            if self._misses >= self.config.runtime.force_timeout_periods:
                raise _Stopped(
                    "force_timeout",
                    f"no valid force frame for {self._misses} cycles "
                    f"({1e3 * self._misses / self.config.loop.rate_hz:g} ms)",
                )
            force = position = 0.0
            self._prev_latched = False
        self._track_quality(not fresh and not excused)
        if self._plant_watchdog:
            raise _Stopped("plant_watchdog", "the drive reported its command watchdog tripped")
        step_start = time.monotonic_ns()
        if in_time:
            u, law_mode = self.loop.cycle(force, position, fresh)
        else:
            u, law_mode = self.loop.hold_fresh(force, position)
        self.stats.record_exec_ns(time.monotonic_ns() - step_start)  # the control step alone
        self._last_counter = self._send_command(u, law_mode)
        self._u_prev2, self._u_prev1 = self._u_prev1, u
        if self.loop.sample % self._heartbeat_every == 0:
            self._send_heartbeat("running")

    def _after_cycle(self, *, wait: bool) -> None:
        if self.loop.segment_done:
            self._close_segment()
            self._next_segment(wait=wait)
        elif self.loop.sample % self._heartbeat_every == 0:
            if self._stream_every and self.loop.unhanded >= self._stream_every and self.link is not None:
                self._send_piece()
            self._poll_link()
            if self._stop_requested and self.loop.segment is not None and self.loop.segment.kind == "hold":
                self._close_segment()
        self._stop_if_plan_ended()

    def _stop_if_plan_ended(self) -> None:
        if self._stop_requested and self.loop.segment is None:
            raise _Stopped("none", "stopped by the supervisor")

    def _wait_first_measurement(self) -> Any:
        """The first force frame that arrives after any backlog queued while we started up.

        The backlog is checked and counted by a receiver of its own, then dropped: a receive
        queue that filled while we started (SocketCAN drops the newest frames once a socket's
        buffer is full) has counter gaps that are no loss of the run, whose counts start with
        the live frames."""
        deadline = time.monotonic() + max(5.0, self.config.runtime.lockstep_timeout)
        while (msg := self.bus.recv(timeout=0.0)) is not None and time.monotonic() < deadline:
            self.backlog_rx.accept(msg)
        while time.monotonic() < deadline:
            self._check_signal()
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            self._stash(msg)
            arrival = self._stash_ns[self._stashed - 1]
            frame = self._take_newest_measurement()
            if frame is not None:
                self._first_arrival_ns = arrival
                return frame
        raise _Stopped("force_timeout", "no force frame from the plant within 5 s of start")

    def _check_signal(self) -> None:
        if self._signalled:
            raise _Stopped("user_stop", f"stopped by signal {self._signalled}")

    def _run_realtime(self) -> None:
        frame = self._wait_first_measurement()
        self._next_segment(wait=False)
        scheduler = FixedRateScheduler(
            self.config.loop.rate_hz, spin_s=self.config.runtime.spin_us * 1e-6, sleep=self._receive_for
        )
        # phase-lock: wake phase_offset of a period after the plant's frames arrive
        offset = round(self.config.runtime.phase_offset * self.period_ns)
        scheduler.start(self._first_arrival_ns + offset - self.period_ns)
        grace_ns = round(self.config.runtime.frame_grace * self.period_ns)
        leads = array("q", bytes(8 * _PHASE_WINDOW))  # wake minus the used frame's arrival (ns)
        count = 0
        while True:
            timing = scheduler.wait_next()
            start = time.monotonic_ns()
            self.stalls.wake(timing.wake_ns)
            self.stats.record_wake(timing.period_error_ns, timing.lateness_ns, timing.missed)
            self._check_signal()
            if frame is None:
                frame = self._take_newest_measurement() or self._wait_for_frame(start + grace_ns)
            if frame is not None and not timing.missed:
                leads[count] = start - self._newest_arrival_ns
                count += 1
            self._cycle(frame, excused=timing.missed > 0)
            frame = None
            self.stats.record_cycle_ns(time.monotonic_ns() - start)
            self._after_cycle(wait=False)
            if count == _PHASE_WINDOW:
                self._rephase(scheduler, leads, offset)
                count = 0

    def _rephase(self, scheduler: FixedRateScheduler, leads: array, offset: int) -> None:
        """Keep the lock: if over the last window the frames arrived, in the median, more than
        a fifth of a period earlier or later than ``phase_offset`` before the wake (the first
        frame was itself late, or the bus's delay changed), move the grid by the difference,
        taken modulo the period (the frames come every period: the shorter way round). A loop
        that wakes too late sends its commands after the drive's tick (late commands)."""
        period = self.period_ns
        error = sorted(leads)[len(leads) // 2] - offset
        if abs(error) > period // 5:
            shift = error % period
            scheduler.shift(-shift if shift <= period // 2 else period - shift)
            self.rephased += 1

    def _run_lockstep(self) -> None:
        # the plan first: the plant announces itself while we wait for it, and those frames are
        # the backlog that _wait_first_measurement sets aside, not frames of the run
        self._next_segment(wait=True)
        self._stop_if_plan_ended()
        frame = self._wait_first_measurement()
        timeout_ns = int(self.config.runtime.lockstep_timeout * _NS)
        while True:
            self._check_signal()
            start = time.monotonic_ns()
            self._cycle(frame)
            self.stats.record_cycle_ns(time.monotonic_ns() - start)
            self._after_cycle(wait=True)
            frame = self._await_answer(self._last_counter, timeout_ns)

    def _await_answer(self, counter: int, timeout_ns: int) -> Any:
        """Lockstep: the force frame that reports our last command as applied."""
        start = time.monotonic_ns()
        deadline = start + timeout_ns
        retry_ns = round(self.config.runtime.lockstep_retry * _NS)
        next_retry = start + retry_ns
        while True:
            now = time.monotonic_ns()
            remaining = deadline - now
            if remaining <= 0:
                raise _Stopped(
                    "force_timeout",
                    f"lockstep: no answer to command {counter} within {timeout_ns / _NS:g} s",
                )
            if now >= next_retry and self._last_command_msg is not None:
                self.bus.send(self._last_command_msg)  # the same frame: a duplicate if it had arrived
                self.resent += 1
                next_retry = now + retry_ns
            msg = self.bus.recv(timeout=min(remaining, next_retry - now, _NS // 10) / _NS)
            self._check_signal()
            if msg is None:
                continue
            self._stash(msg)
            frame = self._take_newest_measurement()
            if frame is not None and int(frame.signals["applied_command_counter"]) == counter:
                return frame
            if self._plant_watchdog:
                raise _Stopped("plant_watchdog", "the drive reported its command watchdog tripped")

    # ------------------------------------------------------------------- run
    def _enter_safe_state(self, fault: str) -> None:
        for _ in range(_SAFE_REPEATS):
            try:
                self.bus.send(
                    self.codec.encode("VoltageCommand", {"voltage_cmd": 0.0, "controller_mode": "safe"})
                )
                self.sent += 1
            except can.CanError:
                break
        self.loop.last_command, self.loop.last_mode = 0.0, MODE_SAFE
        with contextlib.suppress(can.CanError):
            self._send_heartbeat("safe" if fault != "none" else "stopped", fault)

    def run(self, on_signal: Callable[[], None] | None = None) -> ControllerReport:
        """Run until stopped; always ends with 0 V commanded and a report. A stop requested
        before (``request_stop``, e.g. a signal that came while the law compiled) is kept."""
        previous = {sig: signal.signal(sig, self._handle_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        rt = RtConfig(
            fifo=self.config.runtime.sched_fifo and self.mode == "realtime",
            priority=self.config.runtime.priority,
            cpus=self.config.runtime.cpus or None,
            lock_memory=self.config.runtime.lock_memory and self.mode == "realtime",
        )
        fault, reason = "none", "done"
        with realtime_section(rt) as setup:
            try:
                self._run_realtime() if self.mode == "realtime" else self._run_lockstep()
            except _Stopped as stop:
                fault, reason = stop.fault, stop.reason
            except can.CanError as err:
                fault, reason = "bus_error", f"bus error: {err}"
        stopped_ns = time.monotonic_ns()
        last_cycles = self.loop.last_cycles()
        if self.loop.segment is not None and self.loop.index > 0:
            with contextlib.suppress(_Stopped):
                self._close_segment()
        self._enter_safe_state(fault)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        return ControllerReport(
            exit_reason=reason,
            fault=fault,
            cycles=self.loop.sample,
            frames={
                "sent": self.sent,
                "resent": self.resent,
                "late_commands": self.late,
                "rephased": self.rephased,
                **self.rx.stats,
                "backlog": self.backlog_rx.stats,  # frames queued before we were ready: not the run's
            },
            loop=self.stats.to_dict(),
            rt_setup=setup.to_dict(),
            last_cycles=last_cycles if fault != "none" else [],
            stopped_ns=stopped_ns,
            stalls=self.stalls.to_list(),
        )

    def request_stop(self, signum: int = signal.SIGTERM) -> None:
        """Stop as a signal would (user_stop at the next cycle); safe from a signal handler."""
        self._signalled = self._signalled or int(signum)

    def _handle_signal(self, signum: int, _frame: object) -> None:
        self._signalled = signum
