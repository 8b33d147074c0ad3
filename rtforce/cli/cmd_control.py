"""``rtforce control``: the controller node alone, with fixed gains (no supervisor)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from rtforce.cli.common import add_config_argument, check_gains, config_from_args, duration, parse_gains
from rtforce.core.node_io import check_output_file, write_json

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("control", help="run the controller node with fixed gains")
    parser.add_argument(
        "--bus", required=True, metavar="SPEC", help="socketcan:vcan0, remote:ws://127.0.0.1:PORT, ..."
    )
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--gains", metavar="M,K,B", help="impedance gains (default: [gains] initial)")
    parser.add_argument(
        "--duration",
        type=duration,
        metavar="S",
        help="stop after S seconds (default: run until stopped)",
    )
    parser.add_argument("--dbc", metavar="PATH", help="frame definitions (default: bus/rtforce.dbc)")
    parser.add_argument("--json", metavar="OUT", help="write the controller's report as JSON")
    parser.add_argument(
        "--faults", metavar="SPEC", help="inject bus faults, e.g. rx.drop=0.05,seed=1 (docs/safety.md)"
    )
    add_config_argument(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from rtforce.controller_process import controller_main

    config = config_from_args(args)
    gains = parse_gains(args.gains) if args.gains else config.gains.initial
    check_gains(gains, config)
    check_output_file(args.json, "--json")
    report = controller_main(
        config,
        args.bus,
        None,
        gains=gains,
        mode=args.mode,
        dbc=args.dbc,
        faults=args.faults,
        duration=args.duration,
        detach=False,
    )
    if args.json:
        write_json(args.json, dataclasses.asdict(report))
    if report.fault != "none":
        print(
            f"rtforce control: safe state after {report.cycles} cycles: {report.fault}: {report.exit_reason}",
            file=sys.stderr,
        )
        return 1
    print(f"rtforce control: {report.cycles} cycles, {report.exit_reason}")
    return 0
