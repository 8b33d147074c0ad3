"""``rtforce check-gains``: the stability gate's verdict on one gain set or a CSV of them.

    rtforce check-gains --gains M,K,B [--k-env-range LO,HI] [--config FILE] [--json]
    rtforce check-gains --csv FILE    [--k-env-range LO,HI] [--config FILE] [--json]

Exit codes: single gains: 0 accepted, 1 rejected; batch (``--csv``): 0 once every row has a verdict,
accepted or not (the verdicts are the output). Bad input (missing file, missing columns, a value
that is not a finite number > 0): one line on stderr, exit 2.

The batch form reads the columns ``mass``, ``spring`` and ``damper`` (others are ignored; ``-``
reads stdin) and writes one verdict per row to stdout: CSV by default, JSON lines with ``--json``.

With ``--k-env-range LO,HI`` (N/rad), or per row with the CSV columns ``k_lo`` and ``k_hi``, the
verdict is for every stiffness of the interval, which must lie in the envelope ``[model]
k_env_range`` (docs/stability.md, section 11); the result names the interval (``k_lo``, ``k_hi``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path

from rtforce.cli.common import add_config_argument, config_from_args, parse_gains, progress
from rtforce.core.errors import UsageError

__all__ = ["register"]

GAIN_COLUMNS = ("mass", "spring", "damper")
INTERVAL_COLUMNS = ("k_lo", "k_hi")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "check-gains",
        help="certify (M, K, B) with the stability gate",
        description="Certify impedance gains: a decay-rate LMI and a bounded-real bound on the sensitivity "
        "at the force measurement (cvxpy), cross-checked by the eigenvalues and python-control's margins. "
        "Exit 0 accepted / 1 rejected for --gains; 0 for --csv; 2 for bad input.",
    )
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--gains", metavar="M,K,B", help="impedance mass, spring, damper")
    what.add_argument("--csv", metavar="FILE", help="CSV with columns mass,spring,damper ('-' = stdin)")
    add_config_argument(parser)
    parser.add_argument(
        "--k-env-range",
        metavar="LO,HI",
        help="certify for every k_env in [LO, HI] N/rad (inside [model] k_env_range); "
        "a CSV's k_lo,k_hi columns override it per row",
    )
    parser.add_argument("--json", action="store_true", help="JSON (one object per line with --csv)")
    parser.add_argument(
        "--no-cross-check", action="store_true", help="skip python-control's margins (faster batches)"
    )
    parser.add_argument(
        "--workers", type=int, metavar="N", help="--csv: processes certifying rows (default: every core)"
    )
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    config = config_from_args(args)
    interval = None
    if args.k_env_range is not None:
        from rtforce.stability.interval_gate import parse_k_env_range

        interval = parse_k_env_range(args.k_env_range, config)
    if args.gains is not None:
        gains = parse_gains(args.gains)
        rows = None
    else:
        gains = None
        rows = _read_rows(args.csv)  # all rows are validated before the first verdict is printed
        rows = [_row_interval(row, interval, config, args.csv) for row in rows]

    progress("check-gains", "loading the stability gate (cvxpy)...")
    cross_check = not args.no_cross_check
    if gains is not None:
        from rtforce.stability.gate import StabilityGate

        gate = StabilityGate(config)
        if interval is not None:
            return _single_interval(gate, gains, interval, args.json)
        verdict = gate.check(*gains, cross_check=cross_check)
        if args.json:
            sys.stdout.write(json.dumps(verdict.to_json(), indent=2, allow_nan=False) + "\n")
        else:
            _print_verdict(verdict, config.gate.decay_rate)
        return 0 if verdict.accepted else 1

    from rtforce.stability.screen_parallel import verdict_stream

    writer = None
    for payload in verdict_stream(rows, config, cross_check=cross_check, workers=args.workers):
        if args.json:
            sys.stdout.write(json.dumps(payload, allow_nan=False) + "\n")
            continue
        if writer is None:
            writer = csv.DictWriter(sys.stdout, fieldnames=_csv_columns(payload), lineterminator="\n")
            writer.writeheader()
        writer.writerow({key: _csv_cell(value) for key, value in payload.items()})
    if writer is None and not args.json:
        sys.stdout.write(",".join(_csv_columns(None)) + "\n")
    return 0


def _row_interval(row, interval, config, name: str):
    """(M, K, B, interval or None) for one CSV row: its own k_lo,k_hi if given, else ``interval``."""
    gains, bounds, line = row[:3], row[3], row[4]
    if bounds is None:
        return (*gains, interval)
    from rtforce.stability.interval_gate import check_interval_bounds, k_env_envelope

    try:
        return (*gains, check_interval_bounds(*bounds, k_env_envelope(config)))
    except UsageError as err:
        raise UsageError(f"--csv: {name} line {line}: {err}") from None


def _single_interval(gate, gains, interval, as_json: bool) -> int:
    verdict = gate.check_interval(*gains, *interval)
    if as_json:
        sys.stdout.write(json.dumps(verdict.to_json(), indent=2, allow_nan=False) + "\n")
    else:
        state = "ACCEPTED" if verdict.accepted else "REJECTED"
        print(f"M={verdict.mass:g} K={verdict.spring:g} B={verdict.damper:g}: {state} ({verdict.reason})")
        print(f"  {'k_env interval':20s} [{verdict.k_lo:g}, {verdict.k_hi:g}] N/rad")
        print(
            f"  {'spectral radius':20s} <= {verdict.spectral_radius:.7f} at the sampled k "
            f"(rho {verdict.rho:.7f})"
        )
        if verdict.accepted:
            print(
                f"  {'||S||inf <=':20s} {verdict.gamma:.4f}  (modulus margin >= {verdict.modulus_margin:.4f})"
            )
            print(f"  {'Lyapunov matrices':20s} {len(verdict.pieces)} ({verdict.p_digest})")
        print(f"  {'time':20s} {verdict.solve_ms:.1f} ms in solvers, {verdict.check_ms:.1f} ms in all")
    return 0 if verdict.accepted else 1


def _csv_cell(value: object) -> object:
    if value is None:
        return ""
    if isinstance(value, list | tuple):
        return json.dumps(value)  # an interval's pieces: [[k_a, k_b], ...]
    return value


def _csv_columns(payload: dict | None) -> list[str]:
    from rtforce.stability.gate import VERDICT_KEYS

    keys = list(payload) if payload is not None else list(VERDICT_KEYS)
    return list(GAIN_COLUMNS) + [key for key in keys if key not in GAIN_COLUMNS]


def _read_rows(path: str) -> list[tuple]:
    if path == "-":
        return list(_parse_csv(sys.stdin, "<stdin>"))
    try:
        with Path(path).open(newline="", encoding="utf-8") as handle:
            return list(_parse_csv(handle, path))
    except FileNotFoundError:
        raise UsageError(f"--csv: no such file: {path}") from None
    except IsADirectoryError:
        raise UsageError(f"--csv: is a directory: {path}") from None
    except UnicodeDecodeError:
        raise UsageError(f"--csv: {path} is not UTF-8 text") from None
    except OSError as err:
        raise UsageError(f"--csv: cannot read {path}: {err.strerror}") from None


def _parse_csv(handle, name: str) -> Iterator[tuple]:
    """(M, K, B, (k_lo, k_hi) or None, line) per row; k_lo,k_hi are optional columns, both or none."""
    try:
        reader = csv.DictReader(handle, skipinitialspace=True)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in GAIN_COLUMNS if c not in header]
        if missing:
            found = ",".join(header) if header else "nothing (empty file)"
            raise UsageError(
                f"--csv: {name}: needs columns mass,spring,damper; missing {','.join(missing)}; found {found}"
            )
        reader.fieldnames = header
        with_interval = [c for c in INTERVAL_COLUMNS if c in header]
        if len(with_interval) == 1:
            raise UsageError(f"--csv: {name}: has column {with_interval[0]} but not the other of k_lo,k_hi")
        for line, row in enumerate(reader, start=2):
            values = []
            for column in GAIN_COLUMNS:
                text = row.get(column)
                try:
                    value = float((text or "").strip())
                except ValueError:
                    raise UsageError(
                        f"--csv: {name} line {line}: {column} is not a number: {text!r}"
                    ) from None
                if not (math.isfinite(value) and value > 0):
                    raise UsageError(
                        f"--csv: {name} line {line}: {column} must be finite and > 0, got {text!r}"
                    )
                values.append(value)
            bounds = None
            if with_interval:
                bounds = tuple(_bound(row.get(c), c, name, line) for c in INTERVAL_COLUMNS)
            yield (*values, bounds, line)
    except csv.Error as err:
        raise UsageError(f"--csv: {name}: malformed CSV: {err}") from None


def _bound(text: str | None, column: str, name: str, line: int) -> float:
    try:
        return float((text or "").strip())
    except ValueError:
        raise UsageError(f"--csv: {name} line {line}: {column} is not a number: {text!r}") from None


def _print_verdict(verdict, decay_rate: float) -> None:
    state = "ACCEPTED" if verdict.accepted else "REJECTED"
    print(f"M={verdict.mass:g} K={verdict.spring:g} B={verdict.damper:g}: {state} ({verdict.reason})")
    rows = [
        ("spectral radius", f"{verdict.spectral_radius:.7f}  (rho {verdict.rho:.7f}: {decay_rate:g} 1/s)")
    ]
    if math.isfinite(verdict.gamma):
        rows += [
            ("||S||inf <=", f"{verdict.gamma:.4f}  (S = e/r, the loop broken at the force measurement)"),
            (
                "modulus margin >=",
                f"{verdict.modulus_margin:.4f}  (python-control: {verdict.pc_modulus_margin:.4f})",
            ),
            ("gain margin >=", f"{verdict.gain_margin:.4g}  (python-control: {verdict.pc_gain_margin:.4g})"),
            (
                "phase margin >=",
                f"{verdict.phase_margin_deg:.2f} deg  (python-control: {verdict.pc_phase_margin_deg:.2f})",
            ),
        ]
    else:
        rows.append(("||S||inf", "no bound certified"))
        if math.isfinite(verdict.pc_modulus_margin):
            pc = (
                f"modulus margin {verdict.pc_modulus_margin:.4f}, gain margin {verdict.pc_gain_margin:.4g}, "
                f"phase margin {verdict.pc_phase_margin_deg:.2f} deg"
            )
            rows.append(("python-control", pc + " (not a certificate)"))
        elif not verdict.spectral_radius < 1.0:
            rows.append(("python-control", "no margins: the closed loop is unstable"))
    solver = f"in {verdict.solver}" if verdict.solver else "no solve"
    rows.append(("time", f"{verdict.solve_ms:.1f} ms {solver}, {verdict.check_ms:.1f} ms in all"))
    for label, text in rows:
        print(f"  {label:20s} {text}")
