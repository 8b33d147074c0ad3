"""Argument helpers shared by the subcommands: gains, config, output files."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from rtforce.config import Config, load_config
from rtforce.errors import UsageError

__all__ = [
    "MAX_DURATION_S",
    "add_config_argument",
    "announce_compile",
    "check_gains",
    "check_output_file",
    "check_output_folder",
    "check_plot_file",
    "config_from_args",
    "duration",
    "parse_gains",
    "positive_float",
    "progress",
    "write_json",
]

#: Longest run a command accepts (s): a run's samples are held in memory (about 40 bytes each).
MAX_DURATION_S = 3600.0
_PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")


def parse_gains(text: str) -> tuple[float, float, float]:
    """'M,K,B' -> three finite positive floats, or UsageError."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--gains: expected M,K,B as three numbers, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) and v > 0 for v in values):
        raise UsageError(f"--gains: expected M,K,B as three finite numbers > 0, got {text!r}")
    return values  # type: ignore[return-value]


def check_gains(gains: tuple[float, float, float], config: Config, option: str = "--gains") -> None:
    """Gains whose impedance filter is finite at the loop rate, or UsageError (1e-300 is a
    number > 0, but no filter: the law would only ever command 0 V)."""
    from rtforce.laws import impedance_coefficients

    coefficients = impedance_coefficients(*gains, config.loop.ts)
    if not all(math.isfinite(c) for c in coefficients):
        raise UsageError(
            f"{option}: M, K, B = {gains} give no finite impedance filter at {config.loop.rate_hz:g} Hz"
        )


def check_output_file(path: str | None, option: str, suffixes: tuple[str, ...] | None = None) -> None:
    """Before any work: ``path`` ('-' = stdout) can be written, or UsageError naming ``option``."""
    if path is None or path == "-":
        return
    target = Path(path)
    if suffixes is not None and target.suffix.lower() not in suffixes:
        raise UsageError(f"{option}: {path}: the suffix picks the format, one of {', '.join(suffixes)}")
    if target.is_dir():
        raise UsageError(f"{option}: {path} is a folder")
    folder = target.parent
    for parent in (folder, *folder.parents):
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{option}: cannot write {path}: {parent} is not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise UsageError(f"{option}: cannot write {path}: {parent} is not writable")
            return


def check_plot_file(path: str | None, option: str = "--plot") -> None:
    check_output_file(path, option, _PLOT_SUFFIXES)


def check_output_folder(path: str, option: str) -> Path:
    """Create the folder ``path`` now, or UsageError naming ``option``."""
    folder = Path(path)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UsageError(f"{option}: {path}: a file of that name exists") from None
    except OSError as err:
        raise UsageError(f"{option}: cannot create {path}: {err.strerror}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"{option}: {path} is not writable")
    return folder


def progress(command: str, message: str) -> None:
    """One line on stderr, at once: what a long command does before its first result."""
    print(f"rtforce {command}: {message}", file=sys.stderr, flush=True)


def announce_compile(command: str, *, quiet_when_compiled: bool = False) -> None:
    """Say whether the control laws load from the compile cache or compile now (seconds).

    Call it before the first import of the laws: it looks at the cache without importing numba.
    """
    from rtforce.jit import cache_state

    state = cache_state()
    if state == "compiled":
        if not quiet_when_compiled:
            progress(command, "loading the compiled control laws...")
    elif state == "empty":
        progress(command, "compiling the control laws (a few seconds; cached for the next runs)...")
    else:
        progress(command, "compiling the control laws (a few seconds; the compile cache is off)...")


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="TOML configuration (defaults when omitted)")


def config_from_args(args: argparse.Namespace) -> Config:
    return load_config(args.config)


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def duration(text: str) -> float:
    """argparse type: seconds, finite, > 0 and at most MAX_DURATION_S."""
    value = positive_float(text)
    if value > MAX_DURATION_S:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_DURATION_S:g} s, got {text!r}")
    return value


def write_json(path: str, payload: dict[str, Any]) -> None:
    """Write ``payload`` as JSON to ``path`` ('-' = stdout); strict JSON, no NaN."""
    text = json.dumps(payload, indent=2, allow_nan=False)
    if path == "-":
        sys.stdout.write(text + "\n")
        return
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n", encoding="utf-8")
    except OSError as err:
        raise UsageError(f"cannot write {path}: {err.strerror}") from None


def open_node_bus(spec: str, dbc: str | None, faults: str | None) -> tuple[Any, Any]:
    """A node's bus and codec, as ``rtforce control`` and ``python -m firmware_model`` open them:
    the DBC (default: the project's), the transport, and around it the fault injector when a SPEC
    is given. A bad spec, DBC or bus is a UsageError (one line, exit 2)."""
    from bus.codec import FrameCodec
    from bus.errors import BusError
    from bus.faults import FaultyBus, parse_fault_spec
    from bus.transport import open_bus

    try:
        codec = FrameCodec(dbc) if dbc else FrameCodec()
        injected = parse_fault_spec(faults) if faults else None
        bus = open_bus(spec)
    except BusError as err:
        raise UsageError(str(err)) from err
    return (FaultyBus(bus, injected, codec=codec) if injected is not None else bus), codec


def node_payload(report: Any, bus: Any) -> dict[str, Any]:
    """A node's report as JSON, with what the fault injector did when there was one."""
    import dataclasses

    from bus.faults import FaultyBus

    payload = dataclasses.asdict(report)
    if isinstance(bus, FaultyBus):
        payload["injected"] = bus.stats
    return payload
