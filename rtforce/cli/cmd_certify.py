"""``rtforce certify``: gains from a tuning run -> a certified gains file for ``rtforce gateway``.

    rtforce certify --from tune.json|report.json|gains.json --config FILE --out gains.json
    rtforce certify --gains M,K,B                           --config FILE --out gains.json
    ... [--k-env-range LO,HI]     also certify every k_env in [LO, HI] N/rad (written into the file)

The stability gate checks the gains for the configuration given (the gateway's own: what it
certifies is the rate, plant model, the assumed k_env ([model]), PI gains and the gate's thresholds).
Exit codes: 0 certified (the file is written), 1 rejected by the gate (nothing written), 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rtforce.cli.common import add_config_argument, config_from_args, parse_gains
from rtforce.core.node_io import write_json

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "certify",
        help="certify gains with the stability gate into a file for rtforce gateway",
        description="Run the stability gate on gains from a tuning run (or given) and write a certified "
        "gains file: gains, verdict, what they were certified for, hashes. Exit 0 certified, "
        "1 rejected (no file), 2 bad input.",
    )
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--from",
        dest="source",
        metavar="FILE",
        help="rtforce tune --json result, rtforce hil --tune report.json, or a certified gains file",
    )
    what.add_argument("--gains", metavar="M,K,B", help="impedance mass, spring, damper")
    add_config_argument(parser)
    parser.add_argument("--out", required=True, metavar="FILE", help="certified gains file to write")
    parser.add_argument(
        "--k-env-range",
        metavar="LO,HI",
        help="also certify every k_env in [LO, HI] N/rad ([model] k_env_range)",
    )
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from rtforce.certify import certify, gains_from_file

    config = config_from_args(args)
    k_env_range = None
    if args.k_env_range is not None:
        from rtforce.stability.interval_gate import parse_k_env_range

        k_env_range = parse_k_env_range(args.k_env_range, config)
    if args.source is not None:
        gains, kind = gains_from_file(args.source)
        source = {"kind": kind, "file": str(Path(args.source).resolve())}
    else:
        gains = parse_gains(args.gains)
        source = {"kind": "gains"}
    if args.config:
        source["config"] = str(Path(args.config).resolve())
    accepted, payload = certify(config, gains, source=source, k_env_range=k_env_range)
    verdict = payload["verdict"]
    text = f"M={gains[0]:g} K={gains[1]:g} B={gains[2]:g}"
    if not accepted:
        interval = payload.get("certified_interval")
        reason = interval["reason"] if verdict["accepted"] and interval is not None else verdict["reason"]
        print(f"rtforce certify: {text}: REJECTED ({reason}); nothing written", file=sys.stderr)
        return 1
    write_json(args.out, payload)
    conditions = payload["certified_for"]
    print(
        f"{text}: certified ({verdict['reason']}, modulus margin >= {verdict['modulus_margin']:.4f}) for "
        f"{conditions['rate_hz']:g} Hz, k_env {conditions['k_env']:g}, plant {conditions['plant_model']}"
        f"{_interval_text(payload.get('certified_interval'))}; wrote {args.out}"
    )
    return 0


def _interval_text(interval: dict | None) -> str:
    if interval is None:
        return ""
    return f", and every k_env in [{interval['k_lo']:g}, {interval['k_hi']:g}]"
