"""What paces a controller's cycles: real time, or lockstep with the plant.

- :func:`run_realtime`: a fixed-rate loop on absolute deadlines, phase-locked once to the
  plant's force frames (it wakes ``[runtime] phase_offset`` of a period after they arrive) and
  kept locked (:func:`rephase`). The time between deadlines is spent blocked on the bus, so
  every frame is timestamped when it arrives.
- :func:`run_lockstep`: one cycle per force frame; each command is answered by the plant with
  the frame that carries its counter, so a run goes as fast as the bus allows. A lost frame is
  recovered by sending the very same command frame again (same E2E counter): the plant, which
  rejects it as a duplicate if the first one had arrived, then repeats its last answer instead
  of ticking twice.

Timing (the report's ``loop``): ``exec_us`` is the control step alone, ``cycle_us`` the whole
cycle from the wake to after the command was sent.
"""

from __future__ import annotations

import time
from array import array
from typing import TYPE_CHECKING, Any

from rtforce.core.runtime import FixedRateScheduler
from rtforce.safety_monitor import Stopped

if TYPE_CHECKING:
    from rtforce.controller_io import ControllerIO
    from rtforce.controller_node import ControllerNode

__all__ = ["PHASE_WINDOW", "frame_at_wake", "rephase", "run_lockstep", "run_realtime"]

_NS = 1_000_000_000
PHASE_WINDOW = 500  # cycles over which the real-time loop checks its phase to the frames


def wait_first_measurement(node: ControllerNode) -> tuple[Any, int]:
    """The first force frame that arrives after any backlog queued while we started up, and
    its arrival time (ns); the backlog is counted apart (:meth:`ControllerIO.drain_backlog`)."""
    io = node.io
    deadline = time.monotonic() + max(5.0, node.config.runtime.lockstep_timeout)
    io.drain_backlog(deadline)
    while time.monotonic() < deadline:
        node.check_signal()
        msg = io.bus.recv(timeout=0.05)
        if msg is None:
            continue
        io.stash(msg)
        arrival = io.last_stashed_ns
        frame = io.take_newest_measurement()
        if frame is not None:
            return frame, arrival
    raise Stopped("force_timeout", "no force frame from the plant within 5 s of start")


def run_realtime(node: ControllerNode) -> None:
    """Cycle at ``[loop] rate_hz`` until a :class:`Stopped` ends the run."""
    config, io = node.config, node.io
    _, first_arrival_ns = wait_first_measurement(node)  # its frame is old by the first wake
    node.next_segment(wait=False)
    scheduler = FixedRateScheduler(
        config.loop.rate_hz, spin_s=config.runtime.spin_us * 1e-6, sleep=io.receive_for
    )
    # phase-lock: wake phase_offset of a period after the plant's frames arrive
    offset = round(config.runtime.phase_offset * node.period_ns)
    scheduler.start(first_arrival_ns + offset - node.period_ns)
    grace_ns = round(config.runtime.frame_grace * node.period_ns)
    leads = array("q", bytes(8 * PHASE_WINDOW))  # wake minus the used frame's arrival (ns)
    count = 0
    while True:
        timing = scheduler.wait_next()
        start = time.monotonic_ns()
        node.stalls.wake(timing.wake_ns)
        node.stats.record_wake(timing.period_error_ns, timing.lateness_ns, timing.missed)
        node.check_signal()
        frame = frame_at_wake(io, start + grace_ns)
        if frame is not None and not timing.missed:
            leads[count] = start - io.newest_arrival_ns
            count += 1
        node.cycle(frame, excused=timing.missed > 0)
        node.stats.record_cycle_ns(time.monotonic_ns() - start)
        node.after_cycle(wait=False)
        if count == PHASE_WINDOW:
            rephase(node, scheduler, leads, offset)
            count = 0


def frame_at_wake(io: ControllerIO, grace_until_ns: int) -> Any:
    """The newest force frame at a wake, or None if none comes by ``grace_until_ns``.

    The loop wakes ``phase_offset`` of a period after the frames arrive, so each comes during
    the spin before the wake, which reads nothing: it is read now. Taking what was stashed
    before the spin would take the frame of the period before (a sample of delay more), and a
    loop that does so once stays so: each frame then waits out the next spin (a main-job run
    had 100 to 150 late commands and 5 % more fitness, in about half the runs).
    """
    io.receive_pending()
    return io.take_newest_measurement() or io.wait_for_frame(grace_until_ns)


def rephase(node: ControllerNode, scheduler: FixedRateScheduler, leads: array, offset: int) -> None:
    """Keep the lock: if over the last window the frames arrived, in the median, more than
    a fifth of a period earlier or later than ``phase_offset`` before the wake (the first
    frame was itself late, or the bus's delay changed), move the grid by the difference,
    taken modulo the period (the frames come every period: the shorter way round). A loop
    that wakes too late sends its commands after the drive's tick (late commands)."""
    period = node.period_ns
    error = sorted(leads)[len(leads) // 2] - offset
    if abs(error) > period // 5:
        shift = error % period
        scheduler.shift(-shift if shift <= period // 2 else period - shift)
        node.rephased += 1


def run_lockstep(node: ControllerNode) -> None:
    """One cycle per answer of the plant, until a :class:`Stopped` ends the run."""
    # the plan first: the plant announces itself while we wait for it, and those frames are
    # the backlog that wait_first_measurement sets aside, not frames of the run
    node.next_segment(wait=True)
    node.stop_if_plan_ended()
    frame, _ = wait_first_measurement(node)
    timeout_ns = int(node.config.runtime.lockstep_timeout * _NS)
    while True:
        node.check_signal()
        start = time.monotonic_ns()
        node.cycle(frame)
        node.stats.record_cycle_ns(time.monotonic_ns() - start)
        node.after_cycle(wait=True)
        frame = _await_answer(node, node.io.last_counter, timeout_ns)


def _await_answer(node: ControllerNode, counter: int, timeout_ns: int) -> Any:
    """Lockstep: the force frame that reports our last command as applied."""
    io = node.io
    start = time.monotonic_ns()
    deadline = start + timeout_ns
    retry_ns = round(node.config.runtime.lockstep_retry * _NS)
    next_retry = start + retry_ns
    while True:
        now = time.monotonic_ns()
        remaining = deadline - now
        if remaining <= 0:
            raise Stopped(
                "force_timeout", f"lockstep: no answer to command {counter} within {timeout_ns / _NS:g} s"
            )
        if now >= next_retry:
            io.resend_command()  # the same frame: a duplicate if it had arrived
            next_retry = now + retry_ns
        msg = io.bus.recv(timeout=min(remaining, next_retry - now, _NS // 10) / _NS)
        node.check_signal()
        if msg is None:
            continue
        io.stash(msg)
        frame = io.take_newest_measurement()
        if frame is not None and int(frame.signals["applied_command_counter"]) == counter:
            return frame
        if io.plant_watchdog:
            raise Stopped("plant_watchdog", "the drive reported its command watchdog tripped")
