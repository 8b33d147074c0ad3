"""One controller run: the I/O, the safety monitor and the control law, cycle by cycle.

Each cycle (libfranka's order): the newest valid force frame from :class:`ControllerIO`, the
:class:`SafetyMonitor`'s verdict on it, the :class:`ControlLoop`'s step (predicting from what the
drive applied when the monitor says the last command was late), the command out through the
I/O's safety filter. A fault ends the run in the safe state: 0 V commanded, status safe (docs/safety.md);
the report names the fault and carries the last cycles before it. The supervisor's plan comes
over ``link`` (:class:`rtforce.protocol.Segment` in, :class:`SegmentResult` out); without a link
the node runs the reference profile with fixed gains. :mod:`rtforce.drivers` paces the cycles,
in real time or in lockstep with the plant.
"""

from __future__ import annotations

import contextlib
import signal
import time
from multiprocessing.connection import Connection
from typing import Any

import can

from bus.codec import FrameCodec
from rtforce.control_loop import ControlLoop
from rtforce.controller_io import ControllerIO, estimate_signals, voltage_command_step
from rtforce.controller_process import rt_config_of
from rtforce.core.config import Config
from rtforce.core.runtime import LoopStatistics, StallLog, realtime_section
from rtforce.laws import MODE_NAMES, MODE_SAFE, state_estimate
from rtforce.protocol import ControllerReport, Segment, Stop
from rtforce.safety_monitor import SafetyMonitor, Stopped
from rtforce.system import build_system

__all__ = ["ControllerNode"]

_NS = 1_000_000_000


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
        stats: LoopStatistics | None = None,
    ) -> None:
        """``stream_every``: hand a running segment over in pieces of this many samples (the
        supervisor joins them), so that a killed controller loses at most the last piece;
        ``duration`` (s): without a link, stop after it (default: run until stopped)."""
        self.config = config
        self.mode = mode
        self.link = link
        self._stream_every = stream_every
        self.system = build_system(config)
        self.loop = ControlLoop(self.system, gains)
        self.stats = stats or LoopStatistics(rate_hz=config.loop.rate_hz)
        self.io = ControllerIO(config, bus, codec or FrameCodec(), self.stats)
        self.monitor = SafetyMonitor(
            config,
            force_per_volt=self.system.softest_force_per_volt,
            command_step=voltage_command_step(),
        )
        self.period_ns = round(_NS / config.loop.rate_hz)
        self.stalls = StallLog(threshold_ns=3 * self.period_ns)
        self.rephased = 0  # times the real-time loop moved its phase to the frames' arrival
        self._queue: list[Segment] = []
        self._standalone_samples = None if duration is None else round(duration * config.loop.rate_hz)
        self.stop_requested = False
        self._heartbeat_every = max(1, round(config.loop.rate_hz / config.runtime.heartbeat_hz))
        self._signalled = 0
        self.loop.warm_up()  # compile the laws before the first deadline, not inside it

    # ------------------------------------------------------------------ cycle
    def cycle(self, frame: Any, *, excused: bool = False) -> None:
        """One cycle on ``frame`` (the newest force frame, or None); raises :class:`Stopped`.

        ``excused``: this process itself overran (a CPU stall); a missing frame then says
        nothing about the plant and is not counted toward the force timeout."""
        io, loop = self.io, self.loop
        fresh = frame is not None
        force = position = 0.0
        latched, applied_counter = False, -1
        if fresh:
            force, position = float(frame.signals["force"]), float(frame.signals["position"])
            latched = io.is_latched(frame)
            applied_counter = int(frame.signals["applied_command_counter"])
        monitor = self.monitor
        fault = monitor.check(
            fresh,
            force,
            position,
            loop.reference_now,
            latched,
            applied_counter=applied_counter,
            excused=excused,
            plant_watchdog=io.plant_watchdog,
        )
        if fault is not None:
            if fault.holds_reading:  # that cycle is recorded: its reading, 0 V, mode safe
                loop.hold_fresh(force, position)
            raise Stopped.of(fault)
        step_start = time.monotonic_ns()
        # a late command: the law predicts from what the drive applies, and acts all the same
        u, law_mode = loop.cycle(
            force,
            position,
            fresh,
            monitor.applied_voltage if monitor.late else None,
            monitor.last_command if monitor.pending else None,
        )
        self.stats.record_exec_ns(time.monotonic_ns() - step_start)  # the control step alone
        monitor.commanded(u, io.send_command(u, law_mode))
        if loop.sample % self._heartbeat_every == 0:
            self._send_heartbeat("running")

    def after_cycle(self, *, wait: bool) -> None:
        """Close a finished segment and start the next; stream, poll the link, heartbeat."""
        loop = self.loop
        if loop.segment_done:
            self._close_segment()
            self.next_segment(wait=wait)
        elif loop.sample % self._heartbeat_every == 0:
            if self._stream_every and loop.unhanded >= self._stream_every and self.link is not None:
                self._send(loop.piece())
            self._poll_link()
            if self.stop_requested and loop.segment is not None and loop.segment.kind == "hold":
                self._close_segment()
        self.stop_if_plan_ended()

    def stop_if_plan_ended(self) -> None:
        if self.stop_requested and self.loop.segment is None:
            raise Stopped("none", "stopped by the supervisor")

    def check_signal(self) -> None:
        if self._signalled:
            raise Stopped("user_stop", f"stopped by signal {self._signalled}")

    def _send_heartbeat(self, state: str, fault: str = "none") -> None:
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
        estimate = estimate_signals(*state_estimate(self.loop.state, self.system.loop))
        self.io.send_status(state, fault, self.loop.sample, telemetry, estimate)

    # ------------------------------------------------------------------ plan
    def _poll_link(self, block: bool = False) -> None:
        if self.link is None:
            return
        try:
            while block or self.link.poll():
                message = self.link.recv()
                block = False
                if isinstance(message, Stop):
                    self.stop_requested = True
                elif isinstance(message, Segment):
                    self._queue.append(message)
        except (EOFError, OSError) as err:
            raise Stopped("supervisor_lost", f"the supervisor link closed: {err or 'EOF'}") from None

    def next_segment(self, *, wait: bool) -> None:
        """Start the next planned segment, or hold; in lockstep, wait for the plan instead."""
        loop = self.loop
        if self.link is None:  # standalone: the profile with fixed gains, for duration or forever
            window = self.system.window_samples
            remaining = window if self._standalone_samples is None else self._standalone_samples - loop.sample
            if remaining <= 0:
                self.stop_requested = True
                return
            loop.begin(Segment("run", loop.gains, remaining, 0))
            return
        self._poll_link()
        while wait and not self._queue and not self.stop_requested and self.link is not None:
            self._poll_link(block=True)
        if self._queue:
            loop.begin(self._queue.pop(0))
        elif not self.stop_requested:
            loop.begin_hold()

    def _send(self, message: Any) -> None:
        try:
            self.link.send(message)
        except (BrokenPipeError, OSError) as err:
            raise Stopped("supervisor_lost", f"the supervisor link closed: {err}") from None

    def _close_segment(self) -> None:
        result = self.loop.finish()
        if self.link is not None:
            self._send(result)

    # ------------------------------------------------------------------- run
    def enter_safe_state(self, fault: str) -> None:
        self.io.send_safe_commands()
        self.loop.last_command, self.loop.last_mode = 0.0, MODE_SAFE
        with contextlib.suppress(can.CanError):
            self._send_heartbeat("safe" if fault != "none" else "stopped", fault)

    def run(self) -> ControllerReport:
        """Run until stopped; always ends with 0 V commanded and a report. A stop requested
        before (``request_stop``, e.g. a signal that came while the law compiled) is kept."""
        from rtforce import drivers

        previous = {sig: signal.signal(sig, self._handle_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        fault, reason = "none", "done"
        with realtime_section(rt_config_of(self.config, self.mode)) as setup:
            try:
                drivers.run_realtime(self) if self.mode == "realtime" else drivers.run_lockstep(self)
            except Stopped as stop:
                fault, reason = stop.fault, stop.reason
            except can.CanError as err:
                fault, reason = "bus_error", f"bus error: {err}"
        stopped_ns = time.monotonic_ns()
        last_cycles = self.loop.last_cycles()
        if self.loop.segment is not None and self.loop.index > 0:
            with contextlib.suppress(Stopped):
                self._close_segment()
        self.enter_safe_state(fault)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        return ControllerReport(
            exit_reason=reason,
            fault=fault,
            cycles=self.loop.sample,
            frames=self.io.frame_counts(
                late_commands=self.monitor.late_commands,
                late_applied=self.monitor.late_applied,
                rephased=self.rephased,
            ),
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
