"""Command line of the plant emulator: ``rtforce plant`` and ``python -m firmware_model``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["add_arguments", "main", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--bus", required=True, metavar="SPEC", help="socketcan:vcan0, remote:ws://127.0.0.1:PORT, ..."
    )
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--config", metavar="FILE", help="TOML configuration (defaults when omitted)")
    parser.add_argument(
        "--dbc", metavar="PATH", help="frame definitions (default: the shipped bus/rtforce.dbc)"
    )
    parser.add_argument("--report-json", metavar="OUT", help="write the node's counters here when it stops")
    parser.add_argument(
        "--faults", metavar="SPEC", help="inject bus faults, e.g. tx.drop=0.05,seed=1 (docs/safety.md)"
    )
    parser.add_argument(
        "--profile-clock",
        action="store_true",
        help="[plant] k_env_schedule follows the run's profile clock read from stdin (lines "
        "'PROFILE_SAMPLE END_SAMPLE', as rtforce hil sends them); default: the emulator's own clock",
    )
    parser.add_argument(
        "--parent-pid", type=int, metavar="PID", help="stop (0 V, final status) when this parent process ends"
    )


def run(args: argparse.Namespace) -> int:
    """Run the node until SIGTERM/SIGINT; user errors raise UsageError (exit 2 in the CLI)."""
    from firmware_model.node import PlantNode
    from rtforce.core.config import load_config
    from rtforce.core.node_io import check_output_file, node_payload, open_node_bus, write_json

    if args.parent_pid is not None:
        from rtforce.core.lifeline import die_with_parent

        die_with_parent(args.parent_pid)
    config = load_config(args.config)
    if args.report_json:
        check_output_file(args.report_json, "--report-json")
    bus, codec = open_node_bus(args.bus, args.dbc, args.faults, args.mode)
    try:
        clock = sys.stdin.fileno() if args.profile_clock else None
        report = PlantNode(config, bus, mode=args.mode, codec=codec, profile_clock=clock).run()
    finally:
        bus.shutdown()
    if args.report_json:
        write_json(args.report_json, node_payload(report, bus))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from rtforce.core.errors import UsageError

    parser = argparse.ArgumentParser(prog="python -m firmware_model", description="Plant emulator node.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UsageError as err:
        print(f"firmware_model: error: {err}", file=sys.stderr)
        return 2
