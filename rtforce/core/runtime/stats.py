"""Constant-memory timing statistics for the control loop.

* :class:`RunningStats`: Welford's online mean/variance plus min/max, over every sample ever
  added, in O(1) memory.
* :class:`LatencyRecorder`: a :class:`RunningStats` plus a preallocated ring buffer of the most
  recent ``capacity`` samples, for percentiles and histograms.
* :class:`LoopStatistics`: the recorders a control loop keeps (period error, wake latency,
  control-step and whole-cycle execution time, frame round trip) and its overrun count, with
  a JSON-ready :meth:`to_dict`.

Units: recorders store whatever unit they are fed; the loop recorders (names ending in ``_us``)
hold **microseconds**, and :meth:`LatencyRecorder.add_ns` converts nanoseconds on the way in.

Hot path: ``add`` and ``add_ns`` write into a preallocated ``array('d')`` at an int index and
update a handful of float attributes; no container grows and no numpy call is made. (CPython
still boxes the float results; that is short-lived and never reaches the cyclic GC.)
Percentiles and histograms use a zero-copy numpy view of the buffer and are meant for reports,
not for the loop.
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np

PERCENTILES = (50.0, 99.0, 99.9)
# LoopStatistics.for_run: room for every sample of a run, plus the cycles a late finish adds
_RUN_HEADROOM = 1.25
_RUN_EXTRA_SAMPLES = 64
PERCENTILE_METHOD = "linear"
"""numpy.percentile method used for p50/p99/p99.9 (numpy's default, type 7 of Hyndman & Fan)."""

DEFAULT_CAPACITY = 1 << 18
"""Samples kept per loop recorder: 262 144 (about 4.4 min at 1 kHz, 2 MiB per recorder)."""


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


class RunningStats:
    """Welford running statistics: count, min, max, mean, population stddev (ddof=0)."""

    __slots__ = ("_m2", "count", "max", "mean", "min")

    def __init__(self) -> None:
        self.count = 0
        self.mean = 0.0
        self._m2 = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, x: float) -> None:
        """Add one sample (O(1), no container growth)."""
        self.count += 1
        delta = x - self.mean
        self.mean += delta / self.count
        self._m2 += delta * (x - self.mean)
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x

    @property
    def variance(self) -> float:
        """Population variance (ddof=0, like ``numpy.var``); NaN when empty."""
        return self._m2 / self.count if self.count else math.nan

    @property
    def stddev(self) -> float:
        """Population standard deviation (ddof=0, like ``numpy.std``); NaN when empty."""
        return math.sqrt(self.variance) if self.count else math.nan

    def reset(self) -> None:
        """Forget every sample."""
        self.count = 0
        self.mean = 0.0
        self._m2 = 0.0
        self.min = math.inf
        self.max = -math.inf

    def to_dict(self) -> dict[str, float | int | None]:
        """count/min/mean/max/stddev; ``None`` (JSON null) instead of NaN/inf when empty."""
        if not self.count:
            return {"count": 0, "min": None, "mean": None, "max": None, "stddev": None}
        return {
            "count": self.count,
            "min": float(self.min),
            "mean": _finite_or_none(self.mean),
            "max": float(self.max),
            "stddev": _finite_or_none(self.stddev),
        }


class LatencyRecorder:
    """Welford stats over all samples plus a ring buffer of the last ``capacity`` samples.

    ``count``, ``min``, ``max``, ``mean`` and ``stddev`` cover every sample; percentiles and the
    histogram cover the stored window (``stored`` = min(count, capacity) most recent samples).
    """

    __slots__ = ("_buffer", "_capacity", "_next", "_stored", "_view", "stats")

    def __init__(self, capacity: int) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity!r}")
        self._capacity = int(capacity)
        self._buffer = array("d", bytes(8 * self._capacity))
        self._view = np.frombuffer(self._buffer, dtype=np.float64)
        self._next = 0
        self._stored = 0
        self.stats = RunningStats()

    @property
    def capacity(self) -> int:
        """Maximum number of samples kept for percentiles."""
        return self._capacity

    @property
    def count(self) -> int:
        """Samples added since creation or reset."""
        return self.stats.count

    @property
    def stored(self) -> int:
        """Samples currently held in the buffer (the percentile window)."""
        return self._stored

    def add(self, x: float) -> None:
        """Record one sample (allocation-free: preallocated buffer, int index)."""
        index = self._next
        self._buffer[index] = x
        index += 1
        if index == self._capacity:
            index = 0
        self._next = index
        if self._stored < self._capacity:
            self._stored += 1
        self.stats.add(x)

    def add_ns(self, value_ns: int) -> None:
        """Record a nanosecond value as microseconds."""
        self.add(value_ns / 1000.0)

    def reset(self) -> None:
        """Forget every sample (the buffer is kept, not reallocated)."""
        self._next = 0
        self._stored = 0
        self.stats.reset()

    def samples(self) -> np.ndarray:
        """The stored samples, oldest first (a copy, safe to keep)."""
        if self._stored < self._capacity:
            return self._view[: self._stored].copy()
        return np.concatenate((self._view[self._next :], self._view[: self._next]))

    def _window(self) -> np.ndarray:
        """Zero-copy view of the stored samples in buffer order (order does not matter)."""
        return self._view[: self._stored]

    def percentiles(self, q: tuple[float, ...] = PERCENTILES) -> tuple[float | None, ...]:
        """Percentiles ``q`` (0..100) of the stored window, numpy ``linear`` method."""
        if not self._stored:
            return tuple(None for _ in q)
        values = np.percentile(self._window(), q, method=PERCENTILE_METHOD)
        return tuple(float(v) for v in values)

    def histogram(
        self, bins: int = 100, value_range: tuple[float, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(counts, edges)`` of the stored window; the default range spans min..max of it."""
        window = self._window()
        if not self._stored:
            return np.zeros(bins, dtype=np.int64), np.linspace(0.0, 1.0, bins + 1)
        if value_range is None:
            value_range = (float(window.min()), float(window.max()))
        return np.histogram(window, bins=bins, range=value_range)

    def summary(self) -> dict[str, float | int | None]:
        """min/mean/max/stddev/p50/p99/p999 (unit of the samples, microseconds for the loop),
        count (all samples) and stored (percentile window); ``None`` for empty values."""
        p50, p99, p999 = self.percentiles(PERCENTILES)
        out: dict[str, float | int | None] = self.stats.to_dict()
        out.update({"p50": p50, "p99": p99, "p999": p999, "stored": self._stored})
        return out


class LoopStatistics:
    """The timing recorders of one control loop (all values in microseconds).

    * ``period_error_us``: actual wake-to-wake period minus nominal period (signed; an overrun
      shows as ``missed * period`` extra).
    * ``wake_latency_us``: wake time minus the deadline it was scheduled for (>= 0).
    * ``exec_us``: execution time of the control step alone (the law: ``ControlLoop.cycle``).
    * ``cycle_us``: execution time of the whole cycle, from the wake to after the command was
      sent (take the newest frame, decode it, the control step, encode, send).
    * ``rtt_us``: frame round trip over the bus (command sent to matching state received).
    * ``overruns``: grid deadlines missed (see
      :class:`~rtforce.core.runtime.scheduler.FixedRateScheduler`).
    """

    def __init__(self, capacity: int = DEFAULT_CAPACITY, rate_hz: float | None = None) -> None:
        self.rate_hz = rate_hz
        self.period_error_us = LatencyRecorder(capacity)
        self.wake_latency_us = LatencyRecorder(capacity)
        self.exec_us = LatencyRecorder(capacity)
        self.cycle_us = LatencyRecorder(capacity)
        self.rtt_us = LatencyRecorder(capacity)
        self.overruns = 0
        self.cycles = 0

    @classmethod
    def for_run(cls, rate_hz: float, duration_s: float) -> LoopStatistics:
        """Recorders that keep every sample of a run of ``duration_s`` seconds at ``rate_hz`` Hz."""
        return cls(int(rate_hz * duration_s * _RUN_HEADROOM) + _RUN_EXTRA_SAMPLES, rate_hz=rate_hz)

    def record_wake(self, period_error_ns: int, lateness_ns: int, missed: int) -> None:
        """Record one scheduler wake (values as given by ``CycleTiming``)."""
        self.cycles += 1
        self.overruns += missed
        self.period_error_us.add(period_error_ns / 1000.0)
        self.wake_latency_us.add(lateness_ns / 1000.0)

    def record_exec_ns(self, exec_ns: int) -> None:
        """Record one control-step execution time (the law alone)."""
        self.exec_us.add(exec_ns / 1000.0)

    def record_cycle_ns(self, cycle_ns: int) -> None:
        """Record one whole-cycle execution time (wake to command sent)."""
        self.cycle_us.add(cycle_ns / 1000.0)

    def record_rtt_ns(self, rtt_ns: int) -> None:
        """Record one frame round trip."""
        self.rtt_us.add(rtt_ns / 1000.0)

    def reset(self) -> None:
        """Forget every sample and zero the counters."""
        for recorder in self.recorders().values():
            recorder.reset()
        self.overruns = 0
        self.cycles = 0

    def recorders(self) -> dict[str, LatencyRecorder]:
        """Name -> recorder, in report order."""
        return {
            "period_error_us": self.period_error_us,
            "wake_latency_us": self.wake_latency_us,
            "exec_us": self.exec_us,
            "cycle_us": self.cycle_us,
            "rtt_us": self.rtt_us,
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable report: counters plus one summary per recorder (null if empty)."""
        out: dict[str, Any] = {
            "units": "us",
            "rate_hz": self.rate_hz,
            "cycles": self.cycles,
            "overruns": self.overruns,
        }
        for name, recorder in self.recorders().items():
            out[name] = recorder.summary()
        return out


class StallLog:
    """The gaps between consecutive wakes of a loop longer than ``threshold_ns``, with when each
    ended (CLOCK_MONOTONIC ns, comparable across the processes of one host): the last ``keep``.
    It tells a host stall (every process frozen) from a fault of the bus or of the peer."""

    __slots__ = ("_entries", "_last_wake_ns", "keep", "threshold_ns")

    def __init__(self, threshold_ns: int, keep: int = 500) -> None:
        self.threshold_ns = threshold_ns
        self.keep = keep
        self._entries: list[tuple[int, int]] = []
        self._last_wake_ns = 0

    def wake(self, now_ns: int) -> None:
        """Call at every wake of the loop."""
        gap = now_ns - self._last_wake_ns
        if self._last_wake_ns and gap > self.threshold_ns:
            self._entries.append((now_ns, gap))
            del self._entries[: -self.keep]
        self._last_wake_ns = now_ns

    def to_list(self) -> list[list[float]]:
        """``[[end_ns, gap_ms], ...]``, oldest first (JSON-ready)."""
        return [[end, round(gap / 1e6, 3)] for end, gap in self._entries]


def stall_near(stalls: list[list[float]], at_ns: int, window_ns: int, min_ms: float) -> float | None:
    """The longest gap of ``stalls`` (``StallLog.to_list()``) at least ``min_ms`` long that
    overlaps ``[at_ns - window_ns, at_ns]``, in ms; None without one."""
    found = [
        gap_ms
        for end, gap_ms in stalls
        if gap_ms >= min_ms and end >= at_ns - window_ns and end - gap_ms * 1e6 <= at_ns
    ]
    return max(found) if found else None
