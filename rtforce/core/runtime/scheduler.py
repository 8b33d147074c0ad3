"""Fixed-rate cycle scheduler on absolute deadlines.

The scheduler keeps an exact grid of deadlines ``t0 + k * period`` (integer nanoseconds on a
monotonic clock). Each :meth:`FixedRateScheduler.wait_next` call

1. checks whether the deadline the caller is waiting for has already passed (the cycle overran);
   if so it counts every grid deadline that passed (``missed``) and moves the target forward to
   the first deadline that is still in the future, on the original grid; it never runs
   back-to-back cycles to catch up;
2. sleeps (``sleep``) until ``spin_s`` before the target deadline, then busy-waits on the clock
   for the last stretch, so the OS sleep overshoot (timer slack, wake-up latency) is absorbed by
   the spin instead of showing up as late wakes.

Deadlines are computed from the cycle index, not by adding the period to the previous wake, so
errors never accumulate into drift. Both the clock and the sleep function are injectable so
tests can drive the scheduler with a fake clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from fractions import Fraction
from typing import NamedTuple

NS_PER_S = 1_000_000_000
DEFAULT_SPIN_S = 200e-6
#: The busy-wait takes at most this share of a period: the rest is the sleep, in which a node
#: reads the bus. At 4 kHz a 200 us spin left 50 us of each 250 us period: the plant emulator
#: fell behind its frames, they queued up to eight periods deep, and the loop went unstable.
MAX_SPIN_SHARE = Fraction(1, 5)


class CycleTiming(NamedTuple):
    """What one :meth:`FixedRateScheduler.wait_next` call observed (all times in ns)."""

    index: int
    """Grid index of the deadline this wake belongs to (1 for the first deadline after start)."""
    deadline_ns: int
    """Absolute deadline on the grid that the scheduler waited for."""
    wake_ns: int
    """Clock reading right after the wait returned."""
    missed: int
    """Grid deadlines that passed before this call could wait for them (overruns)."""
    actual_period_ns: int
    """Time since the previous wake (since start for the first cycle)."""
    nominal_period_ns: int
    """Nominal period, rounded to whole nanoseconds."""

    @property
    def lateness_ns(self) -> int:
        """How late the wake was relative to its deadline (>= 0 with a spinning wait)."""
        return self.wake_ns - self.deadline_ns

    @property
    def period_error_ns(self) -> int:
        """Actual period minus nominal period; ``missed * period`` larger after an overrun."""
        return self.actual_period_ns - self.nominal_period_ns


class FixedRateScheduler:
    """Wake a loop at a fixed rate on absolute deadlines, counting and skipping overruns.

    ``clock`` returns integer nanoseconds of a monotonic clock (``time.monotonic_ns`` or
    ``time.perf_counter_ns``, both CLOCK_MONOTONIC on Linux). ``sleep`` takes seconds, like
    ``time.sleep``. ``spin_s`` is the busy-wait window before each deadline, at most
    :data:`MAX_SPIN_SHARE` of the period; ``0`` means sleep-only (the wake is then as late as
    the OS sleep overshoots).
    """

    def __init__(
        self,
        rate_hz: float,
        spin_s: float = DEFAULT_SPIN_S,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        if spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s!r}")
        period = Fraction(NS_PER_S) / Fraction(rate_hz).limit_denominator(1_000_000)
        self._period_num = period.numerator
        self._period_den = period.denominator
        self._rate_hz = float(rate_hz)
        self._period_ns = round(period)
        self._spin_ns = min(round(spin_s * NS_PER_S), round(period * MAX_SPIN_SHARE))
        self._clock = clock
        self._sleep = sleep
        self._t0_ns = 0
        self._next_index = 1
        self._last_wake_ns = 0
        self._overruns = 0
        self._cycles = 0
        self._started = False

    @property
    def rate_hz(self) -> float:
        """Nominal rate in Hz."""
        return self._rate_hz

    @property
    def period_ns(self) -> int:
        """Nominal period in nanoseconds (rounded; the grid itself is exact)."""
        return self._period_ns

    @property
    def spin_ns(self) -> int:
        """Busy-wait window before each deadline in nanoseconds (``spin_s``, at most
        :data:`MAX_SPIN_SHARE` of the period)."""
        return self._spin_ns

    @property
    def overruns(self) -> int:
        """Total grid deadlines missed since start."""
        return self._overruns

    @property
    def cycles(self) -> int:
        """Number of completed waits since start."""
        return self._cycles

    @property
    def started(self) -> bool:
        """Whether the grid has been anchored (by :meth:`start` or the first wait)."""
        return self._started

    @property
    def start_ns(self) -> int:
        """Grid origin ``t0`` in clock nanoseconds (0 before start)."""
        return self._t0_ns

    def deadline_ns(self, index: int) -> int:
        """Absolute deadline of grid point ``index`` (``t0 + index * period``)."""
        return self._t0_ns + index * self._period_num // self._period_den

    def start(self, now_ns: int | None = None) -> None:
        """Anchor the grid at ``now_ns`` (default: the clock now) and reset the counters."""
        self._t0_ns = self._clock() if now_ns is None else now_ns
        self._last_wake_ns = self._t0_ns
        self._next_index = 1
        self._overruns = 0
        self._cycles = 0
        self._started = True

    def shift(self, delta_ns: int) -> None:
        """Move the grid by ``delta_ns`` (later if positive), keeping its index and counters:
        re-phasing a started loop to an external clock is not a restart."""
        self._t0_ns += delta_ns

    def wait_next(self) -> CycleTiming:
        """Block until the next deadline on the grid and report the wake.

        If the previous cycle ran past one or more deadlines, they are counted as missed and the
        wait targets the first deadline still in the future; the cycle never bursts to catch up.
        """
        if not self._started:
            self.start()
        missed = self._skip_passed_deadlines(self._clock())
        deadline = self.deadline_ns(self._next_index)
        wake = self._wait_until(deadline)
        timing = CycleTiming(
            self._next_index,
            deadline,
            wake,
            missed,
            wake - self._last_wake_ns,
            self._period_ns,
        )
        self._last_wake_ns = wake
        self._next_index += 1
        self._cycles += 1
        return timing

    def _skip_passed_deadlines(self, now_ns: int) -> int:
        """Move the target to the first deadline >= now; return how many were skipped."""
        index = self._next_index
        if now_ns <= self.deadline_ns(index):
            return 0
        # Smallest grid index whose deadline is not before now (ceil division on the exact grid).
        first_future = -(-(now_ns - self._t0_ns) * self._period_den // self._period_num)
        while self.deadline_ns(first_future) < now_ns:
            first_future += 1
        missed = first_future - index
        self._next_index = first_future
        self._overruns += missed
        return missed

    def _wait_until(self, deadline_ns: int) -> int:
        """Sleep until ``spin_ns`` before the deadline, then spin; return the wake time."""
        clock = self._clock
        remaining = deadline_ns - self._spin_ns - clock()
        if remaining > 0:
            self._sleep(remaining / NS_PER_S)
        now = clock()
        while now < deadline_ns:
            now = clock()
        return now
