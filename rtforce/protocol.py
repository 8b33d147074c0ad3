"""Messages between the controller process and the process that started it (a multiprocessing pipe).

The supervisor plans *segments*; the controller runs them back to back on the live loop and
reports each one's samples when it ends. New gains therefore reach the loop only at a segment
(window) boundary. When the controller has no segment queued it holds (0 N reference, last
gains) rather than stop, in real time; in lockstep it waits.

To the controller: :class:`Segment` (the plan), :class:`Go` (start the loop, under the gateway's
start-up handshake), :class:`Stop`. From it, in order: :class:`RealtimeSetup` and
:class:`Ready` (handshake only), :class:`SegmentResult` per segment, and at its end one of
:class:`ControllerReport` (the loop ran and ended in the safe state), :class:`Refused` (it will
not run) or :class:`NotStarted` (a stop signal came before the loop started; nothing was sent).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "ControllerReport",
    "Go",
    "NotStarted",
    "Ready",
    "RealtimeSetup",
    "Refused",
    "Segment",
    "SegmentResult",
    "Stop",
]

SEGMENT_KINDS = ("run", "evaluate", "settle", "hold")


@dataclass(frozen=True)
class Segment:
    """Run ``samples`` cycles with ``gains`` (M, K, B); ``run``/``evaluate`` follow the reference
    profile from its start, ``settle`` holds 0 N."""

    kind: str
    gains: tuple[float, float, float]
    samples: int
    tag: int
    iteration: int = -1
    particle: int = -1
    # the impedance filter's coefficients for ``gains``, computed by the sender (off the
    # real-time path: scipy's expm can take milliseconds on a loaded machine)
    impedance: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind not in SEGMENT_KINDS:
            raise ValueError(f"segment kind must be one of {SEGMENT_KINDS}, got {self.kind!r}")
        if self.samples < 1:
            raise ValueError(f"a segment needs at least one sample, got {self.samples}")


@dataclass
class SegmentResult:
    """The samples of one finished segment, as the controller measured and commanded them."""

    segment: Segment
    start_sample: int
    reference: np.ndarray
    force: np.ndarray
    position: np.ndarray
    command: np.ndarray
    mode: np.ndarray
    fresh: np.ndarray  # True where a new measurement arrived for the cycle
    # False: a piece of a segment still running (the controller streams long segments so that a
    # killed controller loses at most the last piece); the supervisor joins the pieces
    final: bool = True
    # the controller's stiffness estimate after each cycle (N/rad)
    k_estimate: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # its standard deviation (N/rad; inf while the estimate is not confirmed)
    k_estimate_std: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class Stop:
    """Stop: the plan is done (the loop ends when its segments are), or, before :class:`Go`,
    do not start at all."""

    reason: str = "done"


@dataclass(frozen=True)
class Go:
    """Every start-up check passed: start the loop (the gateway's handshake)."""


@dataclass(frozen=True)
class RealtimeSetup:
    """What :func:`rtforce.core.runtime.realtime_section` achieves in the controller process
    (``RtSetup.to_dict()``: a probe with the loop's own settings, undone at once)."""

    setup: dict[str, Any]


@dataclass(frozen=True)
class Ready:
    """The law is compiled and the bus open: the loop starts now, in process ``pid``."""

    pid: int


@dataclass(frozen=True)
class Refused:
    """The controller will not run (real time refused under ``require_rt``, DBC, bus)."""

    reason: str


@dataclass(frozen=True)
class NotStarted:
    """A stop signal came before the loop started: nothing was sent."""

    reason: str


@dataclass
class ControllerReport:
    """What the controller says when it stops."""

    exit_reason: str
    fault: str
    cycles: int
    frames: dict[str, Any]
    loop: dict[str, Any]
    rt_setup: dict[str, Any] = field(default_factory=dict)
    last_cycles: list[dict[str, Any]] = field(default_factory=list)
    injected: dict[str, Any] = field(default_factory=dict)  # bus.faults.FaultyBus.stats, if any
    stopped_ns: int = 0  # CLOCK_MONOTONIC when the loop stopped (to place the nodes' stalls)
    stalls: list[list[float]] = field(default_factory=list)  # runtime.StallLog of the loop's wakes
