"""``rtforce simulate``: one gain set through the offline simulator."""

from __future__ import annotations

import argparse

from rtforce.cli.common import (
    add_config_argument,
    announce_compile,
    check_gains,
    check_output_file,
    check_plot_file,
    config_from_args,
    duration,
    parse_gains,
    write_json,
)
from rtforce.errors import UsageError

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("simulate", help="simulate one gain set offline")
    parser.add_argument("--gains", required=True, metavar="M,K,B", help="impedance mass, spring, damper")
    parser.add_argument("--no-hybrid", action="store_true", help="switch the bang-bang safety layer off")
    add_config_argument(parser)
    parser.add_argument("--duration", type=duration, metavar="S", help="seconds (default: one window)")
    parser.add_argument("--json", metavar="OUT", help="write the metrics as JSON ('-' = stdout)")
    parser.add_argument("--plot", metavar="OUT.png", help="write a plot of force, command and mode")
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    gains = parse_gains(args.gains)
    config = config_from_args(args)
    check_gains(gains, config)
    check_output_file(args.json, "--json")
    check_plot_file(args.plot)
    announce_compile("simulate", quiet_when_compiled=True)
    from rtforce.metrics import metrics_to_json
    from rtforce.simulate import simulate
    from rtforce.system import build_system

    system = build_system(config, hybrid=False if args.no_hybrid else None)
    result = simulate(system, gains, args.duration)
    metrics = metrics_to_json(result["metrics"])
    if args.json:
        write_json(args.json, metrics)
    if args.json != "-":
        _print_summary(gains, metrics, hybrid=not args.no_hybrid and config.hybrid.enabled)
    if args.plot:
        from rtforce.plots import plot_response

        try:
            plot_response(
                result["traces"], args.plot, title=f"M, K, B = {args.gains}", band=config.hybrid.band
            )
        except OSError as err:
            raise UsageError(f"--plot: cannot write {args.plot}: {err.strerror}") from None
    return 0


def _print_summary(gains: tuple[float, float, float], metrics: dict, *, hybrid: bool) -> None:
    print(f"gains M={gains[0]:g} K={gains[1]:g} B={gains[2]:g}  hybrid={'on' if hybrid else 'off'}")
    for key, value in metrics.items():
        print(f"  {key:40s} {value:.6g}" if isinstance(value, float) else f"  {key:40s} {value}")
