"""RunningStats (Welford), LatencyRecorder (ring buffer, percentiles, histogram), LoopStatistics."""

from __future__ import annotations

import json
import math
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtforce.core.runtime.stats import PERCENTILE_METHOD, LatencyRecorder, LoopStatistics, RunningStats

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=1, max_size=500))
def test_welford_matches_numpy_mean_and_std(values: list[float]) -> None:
    stats = RunningStats()
    for x in values:
        stats.add(x)
    data = np.asarray(values)
    scale = max(1.0, float(np.max(np.abs(data))))
    assert stats.count == len(values)
    assert stats.min == data.min()
    assert stats.max == data.max()
    assert stats.mean == pytest.approx(float(np.mean(data)), abs=1e-9 * scale)
    assert stats.stddev == pytest.approx(float(np.std(data)), abs=1e-6 * scale)  # ddof=0


def test_welford_is_stable_with_a_large_offset() -> None:
    rng = np.random.default_rng(1)
    data = 1e9 + rng.normal(0.0, 1.0, 10_000)  # naive sum-of-squares loses all digits here
    stats = RunningStats()
    for x in data:
        stats.add(float(x))
    assert stats.stddev == pytest.approx(float(np.std(data)), rel=1e-6)


def test_empty_running_stats_report_null() -> None:
    stats = RunningStats()
    assert math.isnan(stats.stddev)
    assert stats.to_dict() == {"count": 0, "min": None, "mean": None, "max": None, "stddev": None}


def test_percentiles_on_known_data() -> None:
    recorder = LatencyRecorder(2000)
    for x in range(1, 1001):
        recorder.add(float(x))
    p50, p99, p999 = recorder.percentiles()
    # numpy "linear" method (Hyndman & Fan type 7): position (n - 1) * q / 100.
    assert PERCENTILE_METHOD == "linear"
    assert p50 == pytest.approx(500.5)
    assert p99 == pytest.approx(990.01)
    assert p999 == pytest.approx(999.001)


def test_percentiles_match_numpy_on_random_data() -> None:
    data = np.random.default_rng(7).lognormal(2.0, 1.0, 12_345)
    recorder = LatencyRecorder(20_000)
    for x in data:
        recorder.add(float(x))
    expected = np.percentile(data, [50, 99, 99.9], method="linear")
    assert recorder.percentiles() == pytest.approx(tuple(expected))
    summary = recorder.summary()
    assert (summary["p50"], summary["p99"], summary["p999"]) == pytest.approx(tuple(expected))


def test_ring_buffer_keeps_the_latest_window_and_stats_cover_everything() -> None:
    recorder = LatencyRecorder(100)
    for x in range(250):
        recorder.add(float(x))
    assert recorder.count == 250
    assert recorder.stored == 100
    np.testing.assert_array_equal(recorder.samples(), np.arange(150, 250, dtype=float))
    assert recorder.percentiles((50.0,))[0] == pytest.approx(np.percentile(np.arange(150, 250), 50))
    assert recorder.stats.min == 0.0
    assert recorder.stats.max == 249.0
    assert recorder.stats.mean == pytest.approx(124.5)


@settings(max_examples=50, deadline=None)
@given(st.lists(finite, min_size=1, max_size=300), st.integers(min_value=1, max_value=64))
def test_histogram_counts_sum_to_count(values: list[float], bins: int) -> None:
    recorder = LatencyRecorder(len(values))
    for x in values:
        recorder.add(x)
    counts, edges = recorder.histogram(bins=bins)
    assert counts.sum() == recorder.count
    assert len(edges) == bins + 1


def test_histogram_after_wrap_sums_to_stored() -> None:
    recorder = LatencyRecorder(64)
    for x in range(1000):
        recorder.add(float(x % 17))
    counts, _ = recorder.histogram(bins=10)
    assert counts.sum() == recorder.stored == 64


def test_add_ns_converts_to_microseconds() -> None:
    recorder = LatencyRecorder(4)
    recorder.add_ns(1_500)
    assert recorder.samples()[0] == 1.5


def test_reset_keeps_buffer_and_forgets_samples() -> None:
    recorder = LatencyRecorder(8)
    for x in range(20):
        recorder.add(float(x))
    recorder.reset()
    assert recorder.count == 0
    assert recorder.stored == 0
    assert recorder.summary()["p50"] is None


def test_recording_does_not_allocate_memory() -> None:
    recorder = LatencyRecorder(10_000)
    for x in range(100):  # warm up attribute caches
        recorder.add(float(x))
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for x in range(50_000):  # wraps the ring five times
            recorder.add_ns(x)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 1024  # no growth: preallocated buffer, int index


def test_loop_statistics_to_dict_has_no_nan_when_empty() -> None:
    report = LoopStatistics(capacity=16).to_dict()
    text = json.dumps(report, allow_nan=False)  # raises on NaN/inf
    assert report["cycles"] == 0
    for name in ("period_error_us", "wake_latency_us", "exec_us", "rtt_us"):
        assert report[name]["count"] == 0
        assert report[name]["p999"] is None
        assert report[name]["mean"] is None
    assert "NaN" not in text


def test_loop_statistics_records_wakes_exec_and_rtt() -> None:
    loop = LoopStatistics(capacity=16, rate_hz=1000)
    loop.record_wake(period_error_ns=2_000, lateness_ns=500, missed=0)
    loop.record_wake(period_error_ns=5_001_000, lateness_ns=300, missed=5)
    loop.record_exec_ns(120_000)
    loop.record_rtt_ns(250_000)
    report = loop.to_dict()
    json.dumps(report, allow_nan=False)
    assert report["units"] == "us"
    assert report["cycles"] == 2
    assert report["overruns"] == 5
    assert report["period_error_us"]["max"] == pytest.approx(5001.0)
    assert report["wake_latency_us"]["min"] == pytest.approx(0.3)
    assert report["exec_us"]["mean"] == pytest.approx(120.0)
    assert report["exec_us"]["stddev"] == 0.0
    assert report["rtt_us"]["p50"] == pytest.approx(250.0)
    loop.reset()
    assert loop.to_dict()["overruns"] == 0
    assert loop.exec_us.count == 0


def test_rejects_non_positive_capacity() -> None:
    with pytest.raises(ValueError):
        LatencyRecorder(0)


def test_stall_log_keeps_only_gaps_beyond_its_threshold_with_their_end():
    from rtforce.core.runtime import StallLog

    log = StallLog(threshold_ns=3_000_000, keep=2)
    for wake in (1_000_000, 2_000_000, 3_000_000, 9_000_000, 10_000_000, 30_000_000, 31_000_000, 45_000_000):
        log.wake(wake)
    # gaps of 6, 20 and 14 ms; the oldest falls out (keep = 2)
    assert log.to_list() == [[30_000_000, 20.0], [45_000_000, 14.0]]


def test_stall_near_finds_a_gap_that_overlaps_the_window_before_a_stop():
    from rtforce.core.runtime import stall_near

    stalls = [[100_000_000, 40.0], [500_000_000, 8.0], [900_000_000, 60.0]]
    # a stop at 120 ms with a 10 ms window: the 40 ms gap (60..100 ms) ended 20 ms before: outside
    assert stall_near(stalls, 120_000_000, 10_000_000, min_ms=5.0) is None
    assert stall_near(stalls, 105_000_000, 10_000_000, min_ms=5.0) == 40.0
    # a gap still running at the stop (it ended after it) counts; a short one does not
    assert stall_near(stalls, 880_000_000, 10_000_000, min_ms=5.0) == 60.0
    assert stall_near(stalls, 505_000_000, 10_000_000, min_ms=10.0) is None


@pytest.mark.parametrize(("rate_hz", "duration_s"), [(1000.0, 2.0), (100.0, 0.5), (2000.0, 30.0)])
def test_statistics_for_a_run_keep_every_sample_of_it(rate_hz: float, duration_s: float) -> None:
    stats = LoopStatistics.for_run(rate_hz, duration_s)
    cycles = round(rate_hz * duration_s)
    for k in range(cycles):
        stats.record_wake(k, 0, 0)
    assert stats.rate_hz == rate_hz
    assert stats.period_error_us.stored == cycles  # nothing overwritten by the ring buffer
    assert stats.period_error_us.capacity > cycles  # room for the cycles a late finish adds
