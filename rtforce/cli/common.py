"""Argument helpers shared by the subcommands: gains, config, durations, plot files.

A node's bus and the output files and folders are checked and opened by :mod:`rtforce.core.node_io`.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import math
import sys
from collections.abc import Iterator

from rtforce.core.config import Config, gains_problem, load_config
from rtforce.core.errors import UsageError
from rtforce.core.node_io import check_output_file

__all__ = [
    "MAX_DURATION_S",
    "add_config_argument",
    "announce_compile",
    "check_gains",
    "check_plot_file",
    "collection_paused",
    "config_from_args",
    "duration",
    "parse_gains",
    "positive_float",
    "progress",
]

#: Longest run a command accepts (s): a run's samples are held in memory (about 40 bytes each).
MAX_DURATION_S = 3600.0
_PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")


def parse_gains(text: str, option: str = "--gains") -> tuple[float, float, float]:
    """'M,K,B' -> three finite positive floats within GAIN_BOUNDS, or UsageError."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"{option}: expected M,K,B as three numbers, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) and v > 0 for v in values):
        raise UsageError(f"{option}: expected M,K,B as three finite numbers > 0, got {text!r}")
    problem = gains_problem(values)
    if problem:
        raise UsageError(f"{option}: {problem}")
    return values  # type: ignore[return-value]


def check_gains(gains: tuple[float, float, float], config: Config, option: str = "--gains") -> None:
    """Gains within GAIN_BOUNDS whose impedance filter is finite at the loop rate, or UsageError
    (a filter that is not finite would only ever command 0 V)."""
    from rtforce.laws import impedance_coefficients

    problem = gains_problem(gains)
    if problem:
        raise UsageError(f"{option}: {problem}")
    coefficients = impedance_coefficients(*gains, config.loop.ts)
    if not all(math.isfinite(c) for c in coefficients):
        raise UsageError(
            f"{option}: M, K, B = {gains} give no finite impedance filter at {config.loop.rate_hz:g} Hz"
        )


def check_plot_file(path: str | None, option: str = "--plot") -> None:
    check_output_file(path, option, _PLOT_SUFFIXES)


def progress(command: str, message: str) -> None:
    """One line on stderr, at once: what a long command does before its first result."""
    print(f"rtforce {command}: {message}", file=sys.stderr, flush=True)


def announce_compile(command: str, *, quiet_when_compiled: bool = False) -> None:
    """Say whether the control laws load from the compile cache or compile now (seconds).

    Call it before the first import of the laws: it looks at the cache without importing numba.
    """
    from rtforce.core.jit import cache_state

    state = cache_state()
    if state == "compiled":
        if not quiet_when_compiled:
            progress(command, "loading the compiled control laws...")
    elif state == "empty":
        progress(command, "compiling the control laws (a few seconds; cached for the next runs)...")
    else:
        progress(command, "compiling the control laws (a few seconds; the compile cache is off)...")


@contextlib.contextmanager
def collection_paused() -> Iterator[None]:
    """Garbage collection off inside, on again after (when it was on before).

    For a command's start: imports and the compiled laws' loads make objects that live to the
    end, so the collections python runs meanwhile free nothing (0.06 to 0.14 s of CPU of a warm
    ``rtforce simulate`` on a loaded 2-core host).
    """
    if not gc.isenabled():
        yield
        return
    gc.disable()
    try:
        yield
    finally:
        gc.enable()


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
