"""The control law between "read state" and "write command": segments, gain switches, recording.

``ControlLoop.cycle`` is what the real-time loop calls between "read the newest measurement"
and "send the command": the same ``controller_step`` as the offline simulator, plus the
bookkeeping of the segment (window) being run. Nothing here allocates per cycle.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rtforce.laws import (
    MODE_SAFE,
    controller_step,
    correct_in_flight,
    expect_pending,
    hold_step,
    new_state,
    rebase_state,
    state_estimate,
)
from rtforce.protocol import Segment, SegmentResult
from rtforce.reference import reference_samples
from rtforce.system import ControlSystem

__all__ = ["HOLD_CHUNK", "ControlLoop"]

HOLD_CHUNK = 1000  # samples per recorded hold segment


class ControlLoop:
    """Runs segments back to back on one controller state."""

    def __init__(self, system: ControlSystem, gains: tuple[float, float, float]) -> None:
        self.system = system
        self.state = new_state()
        self.gains = gains
        self.imp = system.impedance(*gains)
        n = system.window_samples
        self._profile = reference_samples(system.config.reference, system.ts, n)
        self.sample = 0  # cycles since start
        self.segment: Segment | None = None
        self.index = 0  # cycle within the segment
        self.start_sample = 0
        self.last_position = 0.0
        self.last_force = 0.0
        self.last_command = 0.0
        self.last_mode = MODE_SAFE
        self._hold_tag = -1
        self._rebase_pending = False
        self._handed = 0  # samples of the current segment already handed over as pieces
        self._alloc(1)

    def warm_up(self) -> None:
        """Run every law this loop calls once, on a scratch state: numba compiles (or loads)
        them now, before a real-time loop's first deadline, not inside it."""
        state = new_state()
        correct_in_flight(state, 0.0)
        expect_pending(state, 0.0)
        controller_step(state, self.imp, self.system.loop, 0.0, 0.0, 0.0, 0.0)
        rebase_state(state, 0.0)
        hold_step(state, self.system.loop)
        state_estimate(state, self.system.loop)

    def _alloc(self, n: int) -> None:
        self._ref = np.zeros(n)
        self._force = np.zeros(n)
        self._position = np.zeros(n)
        self._command = np.zeros(n)
        self._mode = np.zeros(n, dtype=np.int8)
        self._fresh = np.zeros(n, dtype=bool)
        self._k_estimate = np.zeros(n)
        self._k_estimate_std = np.zeros(n)

    @property
    def reference_now(self) -> float:
        """The force reference of the coming cycle (N)."""
        return float(self._ref[self.index]) if self.segment is not None else 0.0

    @property
    def segment_done(self) -> bool:
        return self.segment is not None and self.index >= self.segment.samples

    def begin(self, segment: Segment) -> None:
        """Start a segment: switch gains bumplessly and reset the segment's recording."""
        if segment.gains != self.gains:
            if segment.impedance is not None:
                self.imp = np.array(segment.impedance)
            else:
                self.imp = self.system.impedance(*segment.gains)
            self.gains = segment.gains
        # rebased on the first fresh sample of the segment, as the offline simulator does
        self._rebase_pending = True
        self.segment = segment
        self.index = 0
        self._handed = 0
        self.start_sample = self.sample
        self._alloc(segment.samples + 2)
        if segment.kind in ("run", "evaluate"):
            n = len(self._profile)
            self._ref[:] = self._profile[np.arange(segment.samples + 2) % n]

    def begin_hold(self) -> None:
        """Nothing planned: hold 0 N with the current gains (recorded as a 'hold' segment)."""
        self.begin(Segment("hold", self.gains, HOLD_CHUNK, self._hold_tag))

    def cycle(
        self,
        force: float,
        position: float,
        fresh: bool,
        in_flight: float | None = None,
        pending: float | None = None,
    ) -> tuple[float, int]:
        """One control cycle. Without a fresh measurement: 0 V, which holds the force still.
        ``in_flight`` (V): what the drive applies over the interval from this measurement when
        that is not the last command (latched late, or the drive's missing-command policy); the
        law predicts from it (:func:`rtforce.laws.correct_in_flight`). ``pending`` (V): our last
        command, when this measurement shows it not latched yet (:func:`rtforce.laws.expect_pending`)."""
        return self._step(force, position, fresh, fresh, in_flight, pending)

    def hold_fresh(self, force: float, position: float) -> tuple[float, int]:
        """A fresh measurement that the law must not act on (the cycle that declares a fault):
        recorded, and 0 V as for a missing one."""
        return self._step(force, position, True, False, None, None)

    def _step(
        self,
        force: float,
        position: float,
        fresh: bool,
        act: bool,
        in_flight: float | None,
        pending: float | None,
    ) -> tuple[float, int]:
        i = self.index
        if fresh:
            self.last_force, self.last_position = force, position
        if act:
            if in_flight is not None:
                correct_in_flight(self.state, in_flight)
            if pending is not None:
                expect_pending(self.state, pending)
            if self._rebase_pending:
                rebase_state(self.state, position)
                self._rebase_pending = False
            u, mode = controller_step(
                self.state, self.imp, self.system.loop, force, position, self._ref[i], self._ref[i + 2]
            )
        else:
            u, mode = hold_step(self.state, self.system.loop)
        self._force[i] = self.last_force
        self._position[i] = self.last_position
        self._command[i] = u
        self._mode[i] = mode
        self._fresh[i] = fresh
        k_estimate, variance, _ = state_estimate(self.state, self.system.loop)
        self._k_estimate[i], self._k_estimate_std[i] = k_estimate, math.sqrt(variance)
        self.last_command, self.last_mode = u, mode
        self.index = i + 1
        self.sample += 1
        return u, mode

    def _result(self, segment: Segment, end: int, final: bool) -> SegmentResult:
        start = self._handed
        self._handed = end
        return SegmentResult(
            segment=segment,
            start_sample=self.start_sample + start,
            reference=self._ref[start:end].copy(),
            force=self._force[start:end].copy(),
            position=self._position[start:end].copy(),
            command=self._command[start:end].copy(),
            mode=self._mode[start:end].copy(),
            fresh=self._fresh[start:end].copy(),
            final=final,
            k_estimate=self._k_estimate[start:end].copy(),
            k_estimate_std=self._k_estimate_std[start:end].copy(),
        )

    def piece(self) -> SegmentResult:
        """The samples of the running segment not handed over yet (``final=False``)."""
        assert self.segment is not None
        return self._result(self.segment, self.index, final=False)

    @property
    def unhanded(self) -> int:
        """Samples of the running segment not handed over yet."""
        return self.index - self._handed if self.segment is not None else 0

    def finish(self) -> SegmentResult:
        """Close the current segment (possibly early) and hand over its samples (those not
        handed over as pieces already); ``segment.samples`` is the segment's whole length."""
        assert self.segment is not None
        n = self.index
        segment = self.segment
        if n != segment.samples:
            segment = dataclasses.replace(segment, samples=max(n, 1))
        result = self._result(segment, n, final=True)
        self.segment = None
        return result

    def last_cycles(self, count: int = 20) -> list[dict]:
        """The most recent cycles of the current segment, for a fault report."""
        end = self.index
        start = max(0, end - count)
        return [
            {
                "sample": self.start_sample + i,
                "reference": float(self._ref[i]),
                "force": float(self._force[i]),
                "position": float(self._position[i]),
                "command": float(self._command[i]),
                "mode": int(self._mode[i]),
                "fresh": bool(self._fresh[i]),
            }
            for i in range(start, end)
        ]
