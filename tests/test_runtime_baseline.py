"""Bare-timer baseline, its table, the histogram PNG, and import hygiene."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rtforce.core.runtime.baseline import format_table, measure_bare_timer, measure_sleep_timer
from rtforce.core.runtime.plot import plot_loop_histograms
from rtforce.core.runtime.stats import LoopStatistics


class FakeClock:
    def __init__(self) -> None:
        self.now = 10**9

    def __call__(self) -> int:
        self.now += 50
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += round(seconds * 1e9)


def test_bare_timer_with_fake_clock_is_exact() -> None:
    clock = FakeClock()
    result = measure_bare_timer(2000, 0.1, warmup_s=0.01, clock=clock, sleep=clock.sleep)
    json.dumps(result, allow_nan=False)
    assert result["overruns"] == 0
    assert abs(result["cycles"] - result["expected_cycles"]) <= 1
    assert abs(result["period_error_us"]["max"]) < 1.0
    assert result["realtime"] is None


def test_sleep_timer_reports_no_overruns_column() -> None:
    clock = FakeClock()
    result = measure_sleep_timer(1000, 0.05, warmup_s=0.0, clock=clock, sleep=clock.sleep)
    json.dumps(result, allow_nan=False)
    assert result["overruns"] is None
    assert result["cycles"] > 0


def test_format_table_has_one_row_per_result() -> None:
    clock = FakeClock()
    results = [
        measure_sleep_timer(1000, 0.02, warmup_s=0.0, clock=clock, sleep=clock.sleep),
        measure_bare_timer(4000, 0.02, warmup_s=0.0, clock=clock, sleep=clock.sleep),
    ]
    text = format_table(results)
    assert len(text.splitlines()) == 3
    assert "p99.9 us" in text
    markdown = format_table(results, markdown=True)
    assert markdown.splitlines()[1].startswith("|---")


def test_plot_writes_png(tmp_path: Path) -> None:
    clock = FakeClock()
    stats = LoopStatistics(capacity=1000, rate_hz=1000)
    measure_bare_timer(1000, 0.2, warmup_s=0.0, stats=stats, clock=clock, sleep=clock.sleep)
    for k in range(100):
        stats.record_exec_ns(100_000 + 37 * k)
    out = plot_loop_histograms(stats, tmp_path / "sub" / "timing.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_handles_empty_statistics(tmp_path: Path) -> None:
    out = plot_loop_histograms(LoopStatistics(capacity=8), tmp_path / "empty.png")
    assert out.stat().st_size > 0


@pytest.mark.slow
def test_import_has_no_side_effects() -> None:
    code = (
        "import gc, os, sys; import rtforce.core.runtime; "
        "assert 'matplotlib' not in sys.modules; assert gc.isenabled(); "
        "assert not hasattr(os, 'sched_getscheduler') or os.sched_getscheduler(0) == 0"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
