"""FixedRateScheduler: absolute deadlines, sleep-then-spin, overrun counting and skip-ahead."""

from __future__ import annotations

import itertools
import statistics

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtforce.core.runtime.scheduler import FixedRateScheduler

MS = 1_000_000
US = 1_000


class FakeClock:
    """Deterministic monotonic clock: each read advances ``tick_ns``; ``sleep`` jumps ahead."""

    def __init__(self, start_ns: int = 5 * MS, tick_ns: int = 100) -> None:
        self.now = start_ns
        self.tick_ns = tick_ns
        self.sleeps: list[float] = []
        self.oversleep_ns = 0
        self.reads = 0

    def __call__(self) -> int:
        self.reads += 1
        if self.reads > 1_000_000:
            raise RuntimeError("fake clock read a million times: the spin never ends")
        now = self.now
        self.now += self.tick_ns
        return now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += round(seconds * 1e9) + self.oversleep_ns
        self.oversleep_ns = 0

    def work(self, ns: int) -> None:
        self.now += ns


def make(rate_hz: float = 1000, spin_s: float = 200e-6, **clock_kw: int):
    clock = FakeClock(**clock_kw)
    return FixedRateScheduler(rate_hz, spin_s=spin_s, clock=clock, sleep=clock.sleep), clock


def test_wakes_on_grid_at_1khz() -> None:
    sched, clock = make()
    sched.start()
    t0 = sched.start_ns
    for k in range(1, 51):
        timing = sched.wait_next()
        assert timing.index == k
        assert timing.deadline_ns == t0 + k * MS
        assert 0 <= timing.lateness_ns <= clock.tick_ns
        assert timing.missed == 0
        clock.work(300 * US)
    assert sched.overruns == 0
    assert sched.cycles == 50


def test_sleeps_until_spin_window_then_spins() -> None:
    sched, clock = make(spin_s=200e-6)
    sched.start()
    sched.wait_next()
    clock.work(100 * US)
    clock.sleeps.clear()
    sched.wait_next()
    # One sleep of about period - work - spin; the remaining ~200 us are spun.
    assert len(clock.sleeps) == 1
    assert clock.sleeps[0] == pytest.approx(700e-6, abs=2e-6)


def test_spin_zero_sleeps_to_the_deadline() -> None:
    sched, clock = make(spin_s=0.0)
    sched.start()
    timing = sched.wait_next()
    assert clock.sleeps[0] == pytest.approx(1e-3, abs=1e-6)
    assert 0 <= timing.lateness_ns <= clock.tick_ns


def test_5ms_stall_counts_missed_deadlines_and_skips_ahead_on_grid() -> None:
    sched, clock = make(rate_hz=1000)
    sched.start()
    t0 = sched.start_ns
    wakes = []
    for _ in range(5):
        wakes.append(sched.wait_next())
        clock.work(200 * US)
    clock.work(5 * MS)  # the 5th cycle stalls: its work ends 5.2 ms after its wake
    after = [sched.wait_next() for _ in range(5)]
    stalled_wake = after[0]

    # Deadlines 6..10 passed during the stall: counted, not run.
    assert stalled_wake.missed == 5
    assert sched.overruns == 5
    assert stalled_wake.index == 11
    assert stalled_wake.deadline_ns == t0 + 11 * MS  # on the original grid
    assert (stalled_wake.deadline_ns - t0) % MS == 0
    assert stalled_wake.period_error_ns == pytest.approx(5 * MS, abs=10 * US)
    # No burst: the following cycles keep the nominal period, one deadline each.
    for previous, current in itertools.pairwise(after):
        assert current.index == previous.index + 1
        assert current.missed == 0
        assert current.wake_ns - previous.wake_ns == pytest.approx(MS, abs=1 * US)


def test_stall_during_sleep_wakes_late_then_skips_ahead() -> None:
    sched, clock = make(rate_hz=1000)
    sched.start()
    t0 = sched.start_ns
    sched.wait_next()
    clock.oversleep_ns = 5 * MS  # the hypervisor steals the CPU while the thread sleeps
    late = sched.wait_next()
    assert late.index == 2
    assert late.lateness_ns == pytest.approx(4.8 * MS, abs=5 * US)
    nxt = sched.wait_next()
    assert nxt.missed == 4  # deadlines 3..6 passed before the loop could wait for them
    assert nxt.index == 7
    assert nxt.deadline_ns == t0 + 7 * MS
    assert sched.overruns == 4


def test_finishing_exactly_on_the_deadline_is_not_an_overrun() -> None:
    sched, clock = make(spin_s=0.0, tick_ns=0)  # sleep lands exactly on the deadline
    sched.start()
    first = sched.wait_next()
    clock.work(sched.deadline_ns(2) - clock.now)
    second = sched.wait_next()
    assert second.missed == 0
    assert second.index == first.index + 1


def test_long_stall_is_counted_in_one_step_at_4khz() -> None:
    sched, clock = make(rate_hz=4000, spin_s=50e-6)
    sched.start()
    sched.wait_next()
    clock.work(1_000 * MS)  # one second: 4000 periods of 250 us
    timing = sched.wait_next()
    assert timing.missed == 4000
    assert timing.index == 4002
    assert timing.deadline_ns == sched.start_ns + 4002 * 250 * US


@pytest.mark.parametrize(("rate_hz", "period_ns"), [(1000, MS), (2000, 500 * US), (4000, 250 * US)])
def test_supported_rates(rate_hz: int, period_ns: int) -> None:
    sched, clock = make(rate_hz=rate_hz, spin_s=100e-6)
    assert sched.period_ns == period_ns
    sched.start()
    for k in range(1, 101):
        timing = sched.wait_next()
        assert timing.deadline_ns == sched.start_ns + k * period_ns
        clock.work(period_ns // 3)
    assert sched.overruns == 0


def test_non_integer_period_grid_does_not_drift() -> None:
    sched, _ = make(rate_hz=3000)
    sched.start()
    assert sched.period_ns == 333_333
    assert sched.deadline_ns(3000) - sched.start_ns == 1_000_000_000
    assert sched.deadline_ns(3) - sched.start_ns == 1 * MS


def test_first_wait_starts_the_grid_implicitly() -> None:
    sched, _ = make()
    assert not sched.started
    timing = sched.wait_next()
    assert sched.started
    assert timing.index == 1
    assert timing.deadline_ns == sched.start_ns + MS


@pytest.mark.parametrize("bad", [{"rate_hz": 0}, {"rate_hz": -5}, {"rate_hz": 1000, "spin_s": -1}])
def test_rejects_bad_arguments(bad: dict) -> None:
    with pytest.raises(ValueError):
        FixedRateScheduler(**bad)


@settings(max_examples=60, deadline=None)
@given(
    rate_hz=st.sampled_from([1000, 2000, 4000]),
    work_ns=st.lists(st.integers(min_value=0, max_value=3 * MS), min_size=1, max_size=60),
)
def test_invariants_under_random_work(rate_hz: int, work_ns: list[int]) -> None:
    sched, clock = make(rate_hz=rate_hz, spin_s=100e-6)
    sched.start()
    previous = sched.wait_next()
    for work in work_ns:
        clock.work(work)
        finished = clock.now
        timing = sched.wait_next()
        assert timing.index == previous.index + 1 + timing.missed
        assert timing.deadline_ns == sched.deadline_ns(timing.index)
        assert timing.deadline_ns >= finished  # never waits for a deadline already passed
        assert 0 <= timing.lateness_ns <= 2 * clock.tick_ns
        assert timing.wake_ns - previous.wake_ns >= sched.period_ns - 2 * clock.tick_ns  # no burst
        previous = timing
    assert sched.overruns == previous.index - sched.cycles


def test_real_clock_sanity_1khz() -> None:
    """Loose: holds on a loaded 2-core VM. Tails are not asserted with a real clock.

    A hypervisor stall can swallow a few hundred ms of a 0.5 s run; with skip-ahead those
    periods are counted as overruns, so cycles + overruns (not cycles alone) tracks wall time.
    """
    sched = FixedRateScheduler(1000)
    sched.start()
    end = sched.start_ns + 500 * MS
    errors = []
    while True:
        timing = sched.wait_next()
        errors.append(timing.period_error_ns)
        if timing.wake_ns >= end:
            break
    expected = 500
    assert abs(statistics.median(errors)) < 1 * MS
    assert abs(sched.cycles + sched.overruns - expected) <= 0.2 * expected
    assert sched.cycles > 0


def test_a_shifted_grid_keeps_its_index_and_counters() -> None:
    sched, clock = make()
    sched.start()
    t0 = sched.start_ns
    first = sched.wait_next()
    clock.work(300 * US)
    sched.shift(-300 * US)  # re-phase: 0.3 ms earlier
    second = sched.wait_next()
    assert (first.index, second.index) == (1, 2)
    assert second.deadline_ns == t0 + 2 * MS - 300 * US == sched.deadline_ns(2)
    assert 0 <= second.lateness_ns <= clock.tick_ns and second.missed == 0
    assert sched.cycles == 2 and sched.overruns == 0


@pytest.mark.parametrize(
    ("rate_hz", "spin_s", "spin_ns"),
    [(1000, 200e-6, 200 * US), (2000, 200e-6, 100 * US), (4000, 200e-6, 50 * US), (4000, 20e-6, 20 * US)],
)
def test_the_spin_leaves_four_fifths_of_each_period_to_the_sleep(
    rate_hz: int, spin_s: float, spin_ns: int
) -> None:
    sched, clock = make(rate_hz=rate_hz, spin_s=spin_s)
    assert sched.spin_ns == spin_ns
    sched.start()
    sched.wait_next()
    for _ in range(20):
        timing = sched.wait_next()
        slept_ns = round(clock.sleeps[-1] * 1e9)
        # the sleep ends where the spin begins: spin_ns before the deadline (a few clock reads' slack)
        assert abs(slept_ns - (sched.period_ns - spin_ns)) <= 10 * clock.tick_ns
        assert 0 <= timing.lateness_ns <= clock.tick_ns
