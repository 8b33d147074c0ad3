"""``rtforce simulate``: one gain set through the offline simulator."""

from __future__ import annotations

import argparse
from typing import Any

from rtforce.cli.common import (
    add_config_argument,
    announce_compile,
    check_gains,
    check_plot_file,
    config_from_args,
    duration,
    parse_gains,
)
from rtforce.core.errors import UsageError
from rtforce.core.node_io import check_output_file, write_json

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
    metrics = {**metrics_to_json(result["metrics"]), **_safety_stop_json(result["stop"])}
    hybrid = not args.no_hybrid and config.hybrid.enabled
    if args.json:
        write_json(args.json, metrics)
    if args.json != "-":
        _print_summary(gains, metrics, hybrid=hybrid)
    if args.plot:
        _plot(args.plot, result["traces"], gains, metrics, config, hybrid=hybrid)
    return 0


def _safety_stop_json(stop: Any) -> dict[str, Any]:
    """Where the safety monitor stopped the run, as the live loop would have (rtforce.simulate)."""
    if stop is None:
        return {"fault": "none", "fault_reason": None, "stopped_at_s": None, "fitness_partial": False}
    return {
        "fault": stop.fault.name,
        "fault_reason": stop.fault.reason,
        "stopped_at_s": stop.time_s,
        "fitness_partial": True,  # over the samples up to the stop, not the whole run
    }


def _plot(
    path: str, traces, gains: tuple[float, float, float], metrics: dict, config, *, hybrid: bool
) -> None:
    """Force plot titled with the gains, the (absent) bus, the mode and the fitness; a safety
    stop or a divergence (the simulator stops the particle there) is marked and labels the fitness
    as partial or as the penalty."""
    import numpy as np

    from rtforce.plots import plot_response, response_title

    stopped = np.flatnonzero(~np.isfinite(traces.force[0]))
    events, note = [], None
    if stopped.size:
        at = stopped[0] * traces.ts
        events.append((at, f"diverged: |F| > {config.fitness.divergence_force:g} N"))
        note = f"the penalty: diverged at {at:.3g} s"
    elif metrics["fault"] != "none":
        at = metrics["stopped_at_s"]
        events.append((at, f"stopped: {metrics['fault']}"))
        note = f"partial: stopped by {metrics['fault']} at {at:.3g} s"
    title = response_title(
        "simulate",
        ", ".join(f"{g:g}" for g in gains),
        bus="none (offline simulator)",
        mode=f"offline, hybrid {'on' if hybrid else 'off'}",
        fitness=metrics["fitness"],
        note=note,
    )
    try:
        plot_response(traces, path, title=title, band=config.hybrid.band, events=events)
    except OSError as err:
        raise UsageError(f"--plot: cannot write {path}: {err.strerror}") from None


def _print_summary(gains: tuple[float, float, float], metrics: dict, *, hybrid: bool) -> None:
    print(f"gains M={gains[0]:g} K={gains[1]:g} B={gains[2]:g}  hybrid={'on' if hybrid else 'off'}")
    if metrics["fault"] != "none":
        print(
            f"  stopped by the safety monitor at {metrics['stopped_at_s']:g} s: {metrics['fault']}: "
            f"{metrics['fault_reason']} (the metrics are partial: up to the stop)"
        )
    for key, value in metrics.items():
        if key in ("fault_reason", "stopped_at_s"):
            continue
        print(f"  {key:40s} {value:.6g}" if isinstance(value, float) else f"  {key:40s} {value}")
