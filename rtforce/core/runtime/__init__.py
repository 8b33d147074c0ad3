"""Real-time runtime core: fixed-rate scheduling, timing statistics, real-time set-up.

Importing this package has no side effects (no scheduling change, no matplotlib import).
"""

from rtforce.core.runtime.baseline import format_table, measure_bare_timer, measure_sleep_timer
from rtforce.core.runtime.plot import plot_bench_runs, plot_loop_histograms
from rtforce.core.runtime.realtime import RtConfig, RtSetup, frozen_gc, realtime_section
from rtforce.core.runtime.scheduler import DEFAULT_SPIN_S, CycleTiming, FixedRateScheduler
from rtforce.core.runtime.stats import LatencyRecorder, LoopStatistics, RunningStats, StallLog, stall_near

__all__ = [
    "DEFAULT_SPIN_S",
    "CycleTiming",
    "FixedRateScheduler",
    "LatencyRecorder",
    "LoopStatistics",
    "RtConfig",
    "RtSetup",
    "RunningStats",
    "StallLog",
    "format_table",
    "frozen_gc",
    "measure_bare_timer",
    "measure_sleep_timer",
    "plot_bench_runs",
    "plot_loop_histograms",
    "realtime_section",
    "stall_near",
]
