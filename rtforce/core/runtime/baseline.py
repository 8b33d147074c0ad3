"""Bare timers: the baseline a control loop is judged against.

:func:`measure_bare_timer` runs :class:`FixedRateScheduler` with no work for a while and reports
the period error, wake latency and overruns it got; :func:`measure_sleep_timer` does the same
for a naive ``time.sleep(period)`` loop. Measure the bare timer in the same run (same machine,
same load) as the loop you compare it with: on a shared or virtualised machine the tail of the
distribution changes from minute to minute.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import nullcontext
from typing import Any

from rtforce.core.host import load_average
from rtforce.core.runtime.realtime import RtConfig, realtime_section
from rtforce.core.runtime.scheduler import DEFAULT_SPIN_S, NS_PER_S, FixedRateScheduler
from rtforce.core.runtime.stats import LoopStatistics

DEFAULT_WARMUP_S = 0.2


def _run_scheduler(
    scheduler: FixedRateScheduler, stats: LoopStatistics, warmup_s: float, duration_s: float
) -> None:
    """Wait on the scheduler for ``warmup_s`` (not recorded), then record for ``duration_s``."""
    wait = scheduler.wait_next
    record = stats.record_wake
    scheduler.start()
    recording_from = scheduler.start_ns + round(warmup_s * NS_PER_S)
    while wait().wake_ns < recording_from:
        pass
    end = recording_from + round(duration_s * NS_PER_S)
    while True:
        timing = wait()
        record(timing.period_error_ns, timing.lateness_ns, timing.missed)
        if timing.wake_ns >= end:
            break


def _run_sleep_loop(
    rate_hz: float,
    stats: LoopStatistics,
    warmup_s: float,
    duration_s: float,
    clock: Callable[[], int],
    sleep: Callable[[float], None],
) -> None:
    """Naive relative timer: ``sleep(period)`` after each wake (drifts, no overrun policy)."""
    period_s = 1.0 / rate_hz
    period_ns = round(NS_PER_S / rate_hz)
    previous = clock()
    recording_from = previous + round(warmup_s * NS_PER_S)
    while previous < recording_from:
        sleep(period_s)
        previous = clock()
    end = previous + round(duration_s * NS_PER_S)
    record = stats.record_wake
    while previous < end:
        sleep(period_s)
        now = clock()
        error = now - previous - period_ns
        record(error, error, 0)
        previous = now


def _result(
    timer: str, rate_hz: float, duration_s: float, spin_s: float | None, stats: LoopStatistics
) -> dict[str, Any]:
    report = stats.to_dict()
    return {
        "timer": timer,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "spin_us": None if spin_s is None else round(spin_s * 1e6, 3),
        "cycles": stats.cycles,
        "expected_cycles": round(rate_hz * duration_s),
        "overruns": stats.overruns,
        "period_error_us": report["period_error_us"],
        "wake_latency_us": report["wake_latency_us"],
    }


def measure_bare_timer(
    rate_hz: float,
    duration_s: float,
    *,
    spin_s: float = DEFAULT_SPIN_S,
    realtime: RtConfig | None = None,
    warmup_s: float = DEFAULT_WARMUP_S,
    stats: LoopStatistics | None = None,
    clock: Callable[[], int] = time.monotonic_ns,
    sleep: Callable[[float], None] = time.sleep,
) -> dict[str, Any]:
    """Run the scheduler with no work at ``rate_hz`` for ``duration_s`` and report its timing.

    ``realtime`` (None: no set-up) is applied around the run and restored after. Pass ``stats``
    to keep the raw samples (e.g. for :func:`rtforce.core.runtime.plot.plot_loop_histograms`).
    Returns a JSON-serialisable dict: period error and wake latency summaries in microseconds,
    cycles, expected cycles, overruns, the real-time set-up and the load average before the run.
    """
    stats = stats or LoopStatistics.for_run(rate_hz, duration_s)
    scheduler = FixedRateScheduler(rate_hz, spin_s=spin_s, clock=clock, sleep=sleep)
    load = load_average()
    section = realtime_section(realtime) if realtime is not None else nullcontext(None)
    with section as setup:
        _run_scheduler(scheduler, stats, warmup_s, duration_s)
    result = _result("scheduler", rate_hz, duration_s, spin_s, stats)
    result["realtime"] = setup.to_dict() if setup is not None else None
    result["loadavg_before"] = load
    return result


def measure_sleep_timer(
    rate_hz: float,
    duration_s: float,
    *,
    realtime: RtConfig | None = None,
    warmup_s: float = DEFAULT_WARMUP_S,
    stats: LoopStatistics | None = None,
    clock: Callable[[], int] = time.monotonic_ns,
    sleep: Callable[[float], None] = time.sleep,
) -> dict[str, Any]:
    """Like :func:`measure_bare_timer` for a plain ``time.sleep(1/rate)`` loop (for comparison).

    Period error is wake-to-wake time minus the period; ``overruns`` is ``None`` because such a
    loop has no deadline grid (its lag shows as ``cycles`` below ``expected_cycles``).
    """
    stats = stats or LoopStatistics.for_run(rate_hz, duration_s)
    load = load_average()
    section = realtime_section(realtime) if realtime is not None else nullcontext(None)
    with section as setup:
        _run_sleep_loop(rate_hz, stats, warmup_s, duration_s, clock, sleep)
    result = _result("sleep", rate_hz, duration_s, None, stats)
    result["overruns"] = None
    result["realtime"] = setup.to_dict() if setup is not None else None
    result["loadavg_before"] = load
    return result


def format_number(value: float | int | None, digits: int = 1) -> str:
    """A table cell: '-' for None, integers as they are, floats with ``digits`` decimals."""
    if value is None:
        return "-"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def _policy(result: dict[str, Any]) -> str:
    setup = result.get("realtime")
    if not setup:
        return "none"
    return "FIFO" if setup["fifo"] else "OTHER"


def _timer_label(result: dict[str, Any]) -> str:
    if result["timer"] == "sleep":
        return "sleep(period)"
    if not result["spin_us"]:
        return "deadline sleep"
    return f"sleep+spin {format_number(result['spin_us'], 0)}us"


TABLE_COLUMNS = (
    "timer", "rate Hz", "policy", "p50 us", "p99 us", "p99.9 us", "max us", "overruns", "cycles",
)  # fmt: skip


def table_rows(results: Iterable[dict[str, Any]]) -> list[tuple[str, ...]]:
    """One row of strings per result, in :data:`TABLE_COLUMNS` order."""
    rows = []
    for r in results:
        err = r["period_error_us"]
        rows.append(
            (
                _timer_label(r),
                format_number(r["rate_hz"], 0),
                _policy(r),
                format_number(err["p50"]),
                format_number(err["p99"]),
                format_number(err["p999"]),
                format_number(err["max"]),
                format_number(r["overruns"]),
                f"{r['cycles']}/{r['expected_cycles']}",
            )
        )
    return rows


def format_table(results: Sequence[dict[str, Any]], markdown: bool = False) -> str:
    """Period error table of bare-timer results (plain text, or a Markdown table)."""
    rows = [TABLE_COLUMNS, *table_rows(results)]
    if markdown:
        lines = ["| " + " | ".join(row) + " |" for row in rows]
        lines.insert(1, "|" + "|".join("---" for _ in TABLE_COLUMNS) + "|")
        return "\n".join(lines)
    widths = [max(len(row[i]) for row in rows) for i in range(len(TABLE_COLUMNS))]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)
