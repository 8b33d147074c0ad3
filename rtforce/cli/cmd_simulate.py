"""``rtforce simulate``: gains through the offline simulator.

    rtforce simulate --gains M,K,B [--duration S] [--json OUT] [--plot OUT.png]
    rtforce simulate --csv FILE    [--duration S] [--json OUT]   one JSON object per row, keys of --gains
    rtforce simulate --adapt       [--duration S] [--memory FILE] [--json OUT] [--plot OUT.png]

``--adapt`` runs the adapter (rtforce.adaptation) windows back to back against the simulator: the
true spring from ``[plant]`` (``k_env_schedule``), the controller's belief from ``[model]``;
``--memory`` is the gain memory read before and written after (docs/adaptation.md).
"""

from __future__ import annotations

import argparse
from typing import Any

from rtforce.cli.common import (
    add_config_argument,
    announce_compile,
    check_gains,
    check_plot_file,
    collection_paused,
    config_from_args,
    duration,
    parse_gains,
)
from rtforce.core.errors import UsageError
from rtforce.core.node_io import check_output_file, write_json

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("simulate", help="simulate gains offline (one set, a CSV, or adapting)")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--gains", metavar="M,K,B", help="impedance mass, spring, damper")
    what.add_argument(
        "--csv", metavar="FILE", help="many gain sets: CSV columns mass,spring,damper ('-' = stdin)"
    )
    what.add_argument("--adapt", action="store_true", help="adapt to the environment, windows back to back")
    parser.add_argument("--memory", metavar="FILE", help="--adapt: gain memory JSON, read and rewritten")
    parser.add_argument("--no-hybrid", action="store_true", help="switch the bang-bang safety layer off")
    add_config_argument(parser)
    parser.add_argument("--duration", type=duration, metavar="S", help="seconds (default: one window)")
    parser.add_argument("--json", metavar="OUT", help="write the metrics as JSON ('-' = stdout)")
    parser.add_argument("--plot", metavar="OUT.png", help="write a plot of force, command and mode")
    parser.set_defaults(handler=_run, exits_without_teardown=True)


def _run(args: argparse.Namespace) -> int:
    if args.memory and not args.adapt:
        raise UsageError("--memory: only with --adapt")
    if args.csv:
        return _run_csv(args)
    if args.adapt:
        return _run_adapt(args)
    gains = parse_gains(args.gains)
    config = config_from_args(args)
    check_output_file(args.json, "--json")
    check_plot_file(args.plot)
    announce_compile("simulate", quiet_when_compiled=True)  # before check_gains imports the laws
    with collection_paused():  # the start: imports, the loads; one run of at most an hour's samples
        check_gains(gains, config)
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


def _run_csv(args: argparse.Namespace) -> int:
    """Every row of the CSV through ``simulate``, one process; a JSON list, one object per row."""
    from rtforce.cli.cmd_check_gains import read_gain_rows

    config = config_from_args(args)
    if args.plot:
        raise UsageError("--plot: not with --csv")
    check_output_file(args.json, "--json")
    rows = [row[:3] for row in read_gain_rows(args.csv)]  # the whole file checked before the first run
    announce_compile("simulate", quiet_when_compiled=True)  # before check_gains imports the laws
    for gains in rows:
        check_gains(gains, config, "--csv")
    from rtforce.metrics import metrics_to_json
    from rtforce.simulate import simulate
    from rtforce.system import build_system

    system = build_system(config, hybrid=False if args.no_hybrid else None)
    results = []
    for gains in rows:
        result = simulate(system, gains, args.duration)
        results.append({**metrics_to_json(result["metrics"]), **_safety_stop_json(result["stop"])})
    _write_json_list(args.json or "-", results)
    return 0


def _write_json_list(path: str, payload: list) -> None:
    import json
    import sys
    from pathlib import Path

    text = json.dumps(payload, indent=2, allow_nan=False) + "\n"
    if path == "-":
        sys.stdout.write(text)
        return
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as err:
        raise UsageError(f"--json: cannot write {path}: {err.strerror}") from None


def _run_adapt(args: argparse.Namespace) -> int:
    """The adapter against the simulator; JSON: k_env_estimate, windows, events."""
    config = config_from_args(args)
    if args.no_hybrid:
        raise UsageError("--no-hybrid: not with --adapt (the safety layer holds the band while it learns)")
    check_output_file(args.json, "--json")
    check_plot_file(args.plot)
    if args.memory:
        check_output_file(args.memory, "--memory")
    announce_compile("simulate", quiet_when_compiled=True)
    from rtforce.adaptive_run import run_adaptive
    from rtforce.gain_memory import load_memory, save_memory

    memory = load_memory(args.memory) if args.memory else None
    duration_s = args.duration if args.duration is not None else 10 * config.reference.window
    run = run_adaptive(config, duration_s, memory=memory, seed=config.pso.seed)
    if args.memory:
        save_memory(run.memory, args.memory)
    payload = run.to_json()
    if args.json:
        write_json(args.json, payload)
    if args.json != "-":
        _print_adaptation(payload)
    if args.plot:
        from rtforce.plots import plot_adaptation

        title = (
            f"simulate --adapt: {duration_s:g} s, prior k_env {config.model.k_env:g} N/rad, "
            f"sensor noise {config.sensor.force_noise_std:g} N"
        )
        try:
            plot_adaptation(
                run, args.plot, band=config.hybrid.band, title=title, envelope=config.model.k_env_range
            )
        except OSError as err:
            raise UsageError(f"--plot: cannot write {args.plot}: {err.strerror}") from None
    return 0


def _print_adaptation(payload: dict) -> None:
    for window in payload["windows"]:
        gains = ",".join(f"{g:.4g}" for g in window["gains"])
        print(
            f"  t={window['t_start']:6.1f} s  k_true={window['k_true']:7.1f}  "
            f"k_est={window['k_estimate']:7.1f}  gains={gains:28s} fitness={window['fitness']:9.1f}  "
            f"beyond band={window['max_excursion_beyond_band_after_entry']:.3f} N"
        )
    for event in payload["events"]:
        detail = {k: v for k, v in event.items() if k in ("reason", "k_estimate", "gains", "interval")}
        print(f"  event t={event['t']:6.2f} s  {event['kind']:16s} {detail}")
    print(f"  k_env_estimate (final)  {payload['k_env_estimate']}")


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
        plot_response(traces, path, title=title, band=config.hybrid.band, events=events, model=config.model)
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
