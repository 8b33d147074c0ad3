"""``rtforce bench``: the real-time loop against the plant emulator on each bus, beside the bare
timer of the same run (see :mod:`rtforce.bench` and docs/timing.md)."""

from __future__ import annotations

import argparse
import math
import sys

from rtforce.cli.common import add_config_argument, config_from_args
from rtforce.core.errors import RtforceError, UsageError
from rtforce.core.node_io import check_output_file, write_json

__all__ = ["register"]

_MAX_DURATION_S = 3600.0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench", help="time the control loop against the plant emulator on each bus, beside a bare timer"
    )
    parser.add_argument(
        "--rate", nargs="+", default=["1000"], metavar="HZ", help="loop rate(s) in Hz (default: 1000)"
    )
    parser.add_argument(
        "--duration", default="10", metavar="S", help="seconds per bare timer and per loop (default: 10)"
    )
    parser.add_argument(
        "--bus",
        default="all",
        metavar="all|KIND[,KIND]|SPEC",
        help="all (default: virtual, local, hub, and vcan where vcan0 exists), virtual, local "
        "(a private local bus, the plant a process), hub, vcan, or a bus spec such as "
        "remote:ws://127.0.0.1:PORT",
    )
    parser.add_argument("--json", metavar="OUT", help="write every run as JSON ('-' = stdout)")
    parser.add_argument("--plot", metavar="OUT.png", help="histograms of every run in one PNG")
    parser.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    add_config_argument(parser)
    parser.set_defaults(handler=_run)


def _number(option: str, text: str, lo: float, hi: float) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{option}: expected a number, got {text!r}") from None
    if not (math.isfinite(value) and lo <= value <= hi):
        raise UsageError(f"{option}: expected a number in [{lo:g}, {hi:g}], got {text!r}")
    return value


def _progress(line: str) -> None:
    print(f"[bench] {line}", file=sys.stderr, flush=True)


def _run(args: argparse.Namespace) -> int:
    from bus.errors import BusError
    from rtforce.bench import format_bench_table, parse_bus_argument, run_bench

    config = config_from_args(args)
    rates = [_number("--rate", text, 10.0, 20000.0) for text in args.rate]
    duration = _number("--duration", args.duration, 0.1, _MAX_DURATION_S)
    targets = parse_bus_argument(args.bus)
    if args.plot and not args.plot.lower().endswith(".png"):
        raise UsageError(f"--plot: expected a .png path, got {args.plot!r}")
    check_output_file(args.plot, "--plot")
    check_output_file(args.json, "--json")
    try:
        document, runs = run_bench(config, targets, rates, duration, progress=_progress)
    except BusError as err:
        raise UsageError(str(err)) from err
    except UsageError:
        raise
    except RtforceError as err:  # the plant emulator failed: not the user's input
        print(f"rtforce bench: error: {err}", file=sys.stderr)
        return 1
    out = sys.stderr if args.json == "-" else sys.stdout
    print(format_bench_table(document["runs"], markdown=args.markdown), file=out)
    load = document["loadavg_before"], document["loadavg_after"]
    print(f"load average (1, 5, 15 min) before {load[0]}, after {load[1]}", file=out)
    if args.json:
        write_json(args.json, document)
    if args.plot:
        from rtforce.core.runtime import plot_bench_runs

        titles = [f"{r.record['bus']} {r.record['rate_hz']:g} Hz" for r in runs]
        plot_bench_runs([(t, r.loop, r.bare) for t, r in zip(titles, runs, strict=True)], args.plot)
    faults = [r for r in document["runs"] if r["fault"] != "none"]
    if any(r["fault"] == "user_stop" for r in faults):
        return 130
    return 1 if faults else 0
