"""``rtforce check-gains``: the stability gate's verdict on one gain set or a CSV of them.

    rtforce check-gains --gains M,K,B [--k-env-range LO,HI] [--config FILE] [--json]
    rtforce check-gains --csv FILE    [--k-env-range LO,HI] [--config FILE] [--json]

Exit codes: single gains: 0 accepted, 1 rejected; batch (``--csv``): 0 once every row has a verdict,
accepted or not (the verdicts are the output). Bad input (missing file, missing columns, a value
that is not a finite number > 0 or outside the gains' bounds, an unterminated quote): one line on
stderr, exit 2. The CSV is read strictly and row by row (UTF-8, with or without a BOM), never
held whole: a file is checked to its end before the first verdict; on stdin a bad row ends the
batch there, after the verdicts of the rows before it.

The batch form reads the columns ``mass``, ``spring`` and ``damper`` (others are ignored; ``-``
reads stdin) and writes one verdict per row to stdout: CSV by default, JSON lines with ``--json``.

With ``--k-env-range LO,HI`` (N/rad), or per row with the CSV columns ``k_lo`` and ``k_hi``, the
verdict is for every stiffness of the interval, which must lie in the envelope ``[model]
k_env_range`` (docs/stability.md, section 11); the result names the interval (``k_lo``, ``k_hi``).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from rtforce.cli.common import add_config_argument, config_from_args, parse_gains, progress
from rtforce.core.config import gains_problem
from rtforce.core.errors import UsageError

__all__ = ["read_gain_rows", "register"]

GAIN_COLUMNS = ("mass", "spring", "damper")
INTERVAL_COLUMNS = ("k_lo", "k_hi")
MAX_CSV_LINE = 65536  # characters of one CSV line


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
        rows = _checked_rows(args.csv, interval, config)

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


def _checked_rows(path: str, interval, config) -> Iterator[tuple]:
    """(M, K, B, interval or None) per CSV row, streamed. A file is read twice, row by row:
    once to check every row before the first verdict, once for the verdicts (stdin, once)."""
    if path != "-":
        for row in read_gain_rows(path):
            _row_interval(row, interval, config, path)
    return (_row_interval(row, interval, config, path) for row in read_gain_rows(path))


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
    from rtforce.stability.verdicts import VERDICT_KEYS

    keys = list(payload) if payload is not None else list(VERDICT_KEYS)
    return list(GAIN_COLUMNS) + [key for key in keys if key not in GAIN_COLUMNS]


def read_gain_rows(path: str) -> Iterator[tuple]:
    """The CSV's rows, one at a time (the file is never held whole): (M, K, B, bounds, line).

    The file is opened and its header checked now; each row is read and checked when the
    iterator reaches it."""
    name = "<stdin>" if path == "-" else path
    handle = _open_csv(path)
    try:
        reader = csv.reader(_bounded_lines(handle, name), skipinitialspace=True, strict=True)
        columns = _read_header(reader, name)
    except BaseException:
        if path != "-":
            handle.close()
        raise
    return _rows(handle, reader, columns, name)


def _open_csv(path: str) -> TextIO:
    if path == "-":
        stdin = getattr(sys.stdin, "buffer", None)
        return io.TextIOWrapper(stdin, encoding="utf-8-sig", newline="") if stdin else sys.stdin
    try:
        return Path(path).open(newline="", encoding="utf-8-sig")  # _rows closes it
    except FileNotFoundError:
        raise UsageError(f"--csv: no such file: {path}") from None
    except IsADirectoryError:
        raise UsageError(f"--csv: is a directory: {path}") from None
    except OSError as err:
        raise UsageError(f"--csv: cannot read {path}: {err.strerror}") from None


def _bounded_lines(handle: TextIO, name: str) -> Iterator[str]:
    """The handle's lines, each at most MAX_CSV_LINE characters (a file with no line breaks
    would otherwise be read whole)."""
    number = 0
    try:
        while line := handle.readline(MAX_CSV_LINE + 1):
            number += 1
            if len(line) > MAX_CSV_LINE and not line.endswith("\n"):
                raise UsageError(f"--csv: {name} line {number}: longer than {MAX_CSV_LINE:,} characters")
            yield line
    except UnicodeDecodeError:
        raise UsageError(f"--csv: {name} line {number + 1}: not UTF-8 text") from None
    except OSError as err:
        raise UsageError(f"--csv: cannot read {name}: {err.strerror}") from None


def _read_header(reader, name: str) -> dict[str, int]:
    """The gain columns (and k_lo, k_hi when present) -> their index; UsageError when missing."""
    header = [h.strip() for h in (_next_record(reader, name) or [])]
    if header:
        header[0] = header[0].removeprefix("\ufeff")  # a BOM the decoder did not take (stdin)
    missing = [c for c in GAIN_COLUMNS if c not in header]
    if missing:
        found = ",".join(header) if header else "nothing (empty file)"
        raise UsageError(
            f"--csv: {name}: needs columns mass,spring,damper; missing {','.join(missing)}; found {found}"
        )
    with_interval = [c for c in INTERVAL_COLUMNS if c in header]
    if len(with_interval) == 1:
        raise UsageError(f"--csv: {name}: has column {with_interval[0]} but not the other of k_lo,k_hi")
    return {column: header.index(column) for column in (*GAIN_COLUMNS, *with_interval)}


def _rows(handle: TextIO, reader, columns: dict[str, int], name: str) -> Iterator[tuple]:
    """(M, K, B, (k_lo, k_hi) or None, line) per row; an unterminated quote is an error naming
    the line its record starts on. Closes ``handle`` at the end."""
    with_interval = [c for c in INTERVAL_COLUMNS if c in columns]
    with contextlib.nullcontext() if name == "<stdin>" else handle:
        while True:
            line = reader.line_num + 1
            record = _next_record(reader, name)
            if record is None:
                return
            if not record:  # a blank line
                continue
            row = {column: record[i] if i < len(record) else None for column, i in columns.items()}
            yield _row_values(row, with_interval, name, line)


def _next_record(reader, name: str) -> list[str] | None:
    line = reader.line_num + 1
    try:
        return next(reader)
    except StopIteration:
        return None
    except csv.Error as err:
        problem = "unterminated quoted field" if "end of data" in str(err) else f"malformed CSV: {err}"
        raise UsageError(f"--csv: {name} line {line}: {problem}") from None


def _row_values(row: dict[str, str | None], with_interval: list[str], name: str, line: int) -> tuple:
    values = []
    for column in GAIN_COLUMNS:
        text = row.get(column)
        try:
            value = float((text or "").strip())
        except ValueError:
            raise UsageError(f"--csv: {name} line {line}: {column} is not a number: {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"--csv: {name} line {line}: {column} must be finite and > 0, got {text!r}")
        values.append(value)
    problem = gains_problem(tuple(values))
    if problem:
        raise UsageError(f"--csv: {name} line {line}: {problem}")
    bounds = None
    if with_interval:
        bounds = tuple(_bound(row.get(c), c, name, line) for c in INTERVAL_COLUMNS)
    return (*values, bounds, line)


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
