"""``rtforce hil``: the whole system on a bus (hub, plant, controller, supervisor) and a report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from rtforce.cli.common import add_config_argument, check_gains, config_from_args, duration, parse_gains
from rtforce.core.config import Config
from rtforce.core.errors import UsageError

if TYPE_CHECKING:
    from rtforce.tune import Screen

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("hil", help="hardware-in-the-loop run over CAN, optionally tuning online")
    parser.add_argument(
        "--bus",
        default="auto",
        metavar="auto|hub|SPEC",
        help="auto = vcan0 if present, else a private local bus; hub = a python-can-remote hub (opt-in); "
        "SPEC = socketcan:vcan0, local:DIR, remote:ws://127.0.0.1:PORT/TOKEN, ... (default: auto)",
    )
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument(
        "--duration", type=duration, default=10.0, metavar="S", help="seconds (without --tune)"
    )
    parser.add_argument(
        "--tune", action="store_true", help="run the paper's PSO online, one window per particle"
    )
    parser.add_argument(
        "--adapt",
        action="store_true",
        help="adapt to the environment, windows back to back (docs/adaptation.md)",
    )
    parser.add_argument("--memory", metavar="FILE", help="--adapt: gain memory JSON, read and rewritten")
    parser.add_argument("--seed", type=int, help="PSO seed (default: [pso] seed)")
    parser.add_argument("--gains", metavar="M,K,B", help="fixed gains (default: [gains] initial)")
    parser.add_argument("--report", default="out", metavar="DIR", help="report folder (default: out)")
    parser.add_argument("--dbc", metavar="PATH", help="frame definitions (default: bus/rtforce.dbc)")
    parser.add_argument(
        "--no-plot",
        action="store_true",
        help="no force.png in the report folder (report.json and traces only)",
    )
    parser.add_argument(
        "--no-gate", action="store_true", help="with --tune: do not screen particles with the gate"
    )
    parser.add_argument(
        "--faults",
        metavar="SPEC",
        help="inject faults on the controller's bus: tx = its commands, rx = what it receives, "
        "e.g. drop=0.05,rx.burst=5@2,seed=1 (grammar: docs/safety.md)",
    )
    parser.add_argument(
        "--plant-faults", metavar="SPEC", help="inject faults on the plant's bus (same grammar)"
    )
    add_config_argument(parser)
    parser.set_defaults(handler=_run)


def _progress(line: str) -> None:
    print(f"[hil] {line}", file=sys.stderr, flush=True)


def _run(args: argparse.Namespace) -> int:
    from bus.codec import FrameCodec
    from bus.errors import BusError
    from bus.faults import parse_fault_spec
    from bus.transport import parse_bus_spec
    from rtforce.hil import HilOptions, prepare_report_dir, run_hil

    config = config_from_args(args)
    gains = parse_gains(args.gains) if args.gains else None
    check_gains(gains or config.gains.initial, config)
    if args.adapt and (args.tune or args.gains):
        raise UsageError("--adapt: not with --tune or --gains (the adapter chooses the gains)")
    if args.memory:
        _check_memory(args.memory, adapt=args.adapt)
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    try:
        if args.bus not in ("auto", "hub"):
            parse_bus_spec(args.bus)
        if args.dbc:
            FrameCodec(args.dbc)
        for option, spec in (("--faults", args.faults), ("--plant-faults", args.plant_faults)):
            if spec is not None:
                try:
                    parse_fault_spec(spec)
                except BusError as err:
                    raise BusError(f"{option}: {err}") from err
    except BusError as err:
        raise UsageError(str(err)) from err
    prepare_report_dir(Path(args.report))
    screen = None
    if args.tune and not args.no_gate:
        screen = _gate_screen(config)
    options = HilOptions(
        bus=args.bus, mode=args.mode, duration=args.duration, tune=args.tune, adapt=args.adapt,
        memory=Path(args.memory) if args.memory else None, seed=args.seed,
        gains=gains, report_dir=Path(args.report), dbc=Path(args.dbc) if args.dbc else None,
        faults=args.faults, plant_faults=args.plant_faults, plot=not args.no_plot,
    )  # fmt: skip
    try:
        report = run_hil(config, options, screen=screen, progress=_progress)
    except BusError as err:
        raise UsageError(str(err)) from err
    _summary(report, Path(args.report))
    return exit_code(report)


def _check_memory(path: str, *, adapt: bool) -> None:
    """``--memory``: only with ``--adapt``, a file that can be written, and (if it exists) a valid
    gain memory, refused in one line before any process starts."""
    from rtforce.core.node_io import check_output_file
    from rtforce.gain_memory import load_memory

    if not adapt:
        raise UsageError("--memory: only with --adapt")
    check_output_file(path, "--memory")
    load_memory(path)


def exit_code(report: dict) -> int:
    """0 done, 1 stopped by a fault, 128 + signal number when stopped by SIGINT/SIGTERM."""
    import signal

    for fault in report["faults"]:
        if fault["source"] == "user":
            return 128 + int(signal.Signals[fault["reason"]])
    return 1 if report["faults"] else 0


def _summary(report: dict, folder: Path) -> None:
    print(
        f"{report['cycles']} cycles over {report['bus']} ({report['mode']}), report in {folder}/report.json"
    )
    for key in ("fitness", "max_abs_error", "max_excursion_beyond_band_after_entry", "bang_bang_fraction"):
        if key in report:
            note = f"  ({report['fitness_note']})" if key == "fitness" and "fitness_note" in report else ""
            print(f"  {key:40s} {report[key]}{note}")
    if "tune" in report:
        best = report["tune"]["best"]
        print(
            f"  best gains M={best['mass']:.6g} K={best['spring']:.6g} B={best['damper']:.6g}"
            f"  fitness {report['tune']['best_fitness']:.6g}"
        )
    for fault in report["faults"]:
        print(f"  fault: {fault['source']}: {fault['fault']}: {fault['reason']}", file=sys.stderr)
    if "host_stall" in report:
        print(f"  why: {report['host_stall']} (a shared VM does this: docs/timing.md)", file=sys.stderr)


def _gate_screen(config: Config) -> Screen:
    from rtforce.stability import make_gate_screen

    return make_gate_screen(config)
