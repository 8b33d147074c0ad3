"""Argument helpers shared by the subcommands: gains, config, output files."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from rtforce.config import Config, load_config
from rtforce.errors import UsageError

__all__ = ["add_config_argument", "config_from_args", "parse_gains", "write_json"]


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
