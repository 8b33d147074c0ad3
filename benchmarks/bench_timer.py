"""Bare-timer benchmark: how well can this machine keep a 1/2/4 kHz grid with no work at all?

Runs, for each rate, a naive ``time.sleep(period)`` loop and the FixedRateScheduler (sleep then
spin) without and with SCHED_FIFO (``--spin-us 200 0`` adds deadline sleep without spin), prints
the period error (actual - nominal period, microseconds) p50/p99/p99.9/max and the overruns.
This is the baseline the control loop is judged against: measure it in the same session.

    .venv/bin/python benchmarks/bench_timer.py                 # 10 s per run
    .venv/bin/python benchmarks/bench_timer.py --duration 2 --rates 1000 --markdown
    .venv/bin/python benchmarks/bench_timer.py --spin-us 200 0 --json out/timer.json \\
        --plot-dir out/timer
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

from rtforce.core.runtime.baseline import format_table, measure_bare_timer, measure_sleep_timer
from rtforce.core.runtime.plot import plot_loop_histograms
from rtforce.core.runtime.realtime import RtConfig
from rtforce.core.runtime.stats import LoopStatistics

VARIANTS = ("sleep", "other", "fifo")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per run [10]")
    parser.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0, 4000.0])
    parser.add_argument(
        "--spin-us", type=float, nargs="+", default=[200.0], help="spin windows, 0 = none [200]"
    )
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority [80]")
    parser.add_argument("--cpu", type=int, nargs="*", default=None, help="pin to these CPUs")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--json", type=Path, default=None, help="write all results here")
    parser.add_argument("--plot-dir", type=Path, default=None, help="PNG histograms here")
    parser.add_argument("--markdown", action="store_true", help="print a Markdown table")
    return parser.parse_args(argv)


def cpu_ticks() -> list[int] | None:
    """Aggregate /proc/stat cpu ticks (user nice system idle iowait irq softirq steal ...)."""
    try:
        with open("/proc/stat", encoding="ascii") as stat:
            return [int(x) for x in stat.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def busy_and_steal(before: list[int] | None, after: list[int] | None) -> dict[str, float | None]:
    """Share of all CPU time that was busy (not idle/iowait) and stolen, over the run."""
    if not before or not after:
        return {"busy_pct": None, "steal_pct": None}
    delta = [b - a for a, b in zip(before, after, strict=False)]
    total = sum(delta[:8]) or 1
    idle = delta[3] + delta[4]
    steal = delta[7] if len(delta) > 7 else 0
    return {"busy_pct": 100.0 * (total - idle) / total, "steal_pct": 100.0 * steal / total}


def run_variant(variant: str, rate_hz: float, spin_us: float, args: argparse.Namespace) -> dict[str, Any]:
    """One timer run; ``variant`` is sleep (naive), other (SCHED_OTHER) or fifo (SCHED_FIFO)."""
    stats = LoopStatistics(int(rate_hz * args.duration) + 16, rate_hz=rate_hz)
    cpus = tuple(args.cpu) if args.cpu else None
    ticks = cpu_ticks()
    if variant == "sleep":
        result = measure_sleep_timer(rate_hz, args.duration, stats=stats)
    else:
        config = RtConfig(fifo=variant == "fifo", priority=args.priority, cpus=cpus)
        result = measure_bare_timer(
            rate_hz, args.duration, spin_s=spin_us * 1e-6, realtime=config, stats=stats
        )
    result["variant"] = variant
    result["machine"] = busy_and_steal(ticks, cpu_ticks())
    if args.plot_dir is not None:
        name = f"timer_{variant}{'' if variant == 'sleep' else f'_spin{spin_us:g}us'}"
        path = args.plot_dir / f"{name}_{rate_hz:g}hz.png"
        plot_loop_histograms(stats, path, title=f"bare {name.removeprefix('timer_')} at {rate_hz:g} Hz")
    return result


def runs(args: argparse.Namespace) -> list[tuple[str, float, float]]:
    """(variant, rate, spin) in run order: per rate, the sleep loop then each spin x policy."""
    plan = []
    for rate_hz in args.rates:
        for variant in args.variants:
            spins = [0.0] if variant == "sleep" else args.spin_us
            plan.extend((variant, rate_hz, spin) for spin in spins)
    return plan


def header() -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    now = dt.datetime.now().astimezone().isoformat(timespec="seconds")
    return (
        f"# bare timer benchmark {now} on {platform.node()} ({platform.machine()}, "
        f"{os.cpu_count()} CPUs, Linux {platform.release()}, Python {platform.python_version()})"
        f"\n# load average before: {load}"
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    print(header(), flush=True)
    results = []
    for variant, rate_hz, spin_us in runs(args):
        result = run_variant(variant, rate_hz, spin_us, args)
        results.append(result)
        setup = result["realtime"]["describe"] if result["realtime"] else "no set-up"
        machine = result["machine"]
        print(
            f"# {variant} {rate_hz:g} Hz spin {spin_us:g} us: {setup}; machine busy "
            f"{machine['busy_pct']:.0f}%, steal {machine['steal_pct']:.1f}%",
            flush=True,
        )
    print(format_table(results, markdown=args.markdown))
    print(f"# load average after: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
