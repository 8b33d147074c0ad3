"""The ``rtforce`` command: one module per subcommand, each adding its own parser.

A subcommand module defines ``register(subparsers)``, which adds a parser and sets its handler
with ``parser.set_defaults(handler=...)``; the handler takes the parsed arguments and returns
the exit code. User errors (:class:`rtforce.core.errors.UsageError`) print one line and exit 2.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import gc
import importlib
import os
import sys
from collections.abc import Sequence

from rtforce import __version__
from rtforce.core.errors import UsageError

__all__ = ["main", "run"]

#: One BLAS/OpenMP thread unless the environment says otherwise: rtforce's matrices are 3x3 to 7x7,
#: where threads gain nothing and, on a busy host, wait for cores (480 scipy expm of 3x3, a tune's
#: impedance filters: 1.9 s wall with OpenBLAS' default threads, 0.04 s with one, 2 loaded cores).
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

SUBCOMMANDS = (
    "simulate",
    "tune",
    "report",
    "check_gains",
    "plant",
    "control",
    "hil",
    "bench",
    "certify",
    "gateway",
    "sweep",
    "compile",
)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtforce", description="Hybrid adaptive impedance force control over CAN."
    )
    parser.add_argument("--version", action="version", version=f"rtforce {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"rtforce.cli.cmd_{name}")
        except ModuleNotFoundError as err:
            if err.name != f"rtforce.cli.cmd_{name}":
                raise
            continue  # a subcommand not built yet
        module.register(subparsers)
    return parser


#: Set by :func:`main` when a command that closes everything it writes has returned its code: the
#: process then ends after the exit handlers, without the interpreter's teardown.
_exit_status_without_teardown: list[int] = []


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.handler(args) or 0)
        if getattr(args, "exits_without_teardown", False):
            _exit_status_without_teardown[:] = [code]
        return code
    except UsageError as err:
        print(f"rtforce {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rtforce {args.command}: interrupted", file=sys.stderr)
        return 130


def _end_without_teardown() -> None:
    if not _exit_status_without_teardown:
        return
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe: nothing more can reach it
            stream.flush()
    os._exit(_exit_status_without_teardown[0])


def run() -> None:
    """The ``rtforce`` process: one BLAS thread (:data:`BLAS_THREAD_VARIABLES`, set before numpy
    loads), :func:`main`, then exit without the interpreter's last collections and teardown.

    At exit python collects every object left, numba's compiled code among them: 0.15 to 0.3 s
    of CPU after a simulation (a fifth to a third of a warm ``rtforce simulate``). The process
    is ending, so the objects alive then are frozen out of those collections, after every other
    exit handler (files and pools are closed as before), and the system frees them. A command
    whose parser sets ``exits_without_teardown`` (it closes every file it writes before it
    returns: simulate, tune) also skips the teardown of the modules, numba's and llvmlite's
    objects among them (about 0.04 s of a warm simulate): after the last exit handler the
    process flushes stdout and stderr and ends with its code. A command that raised ends the
    usual way.
    """
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
    atexit.register(_end_without_teardown)  # registered first, runs last
    atexit.register(gc.freeze)
    sys.exit(main())


if __name__ == "__main__":
    run()
