"""``rtforce compile``: compile every jitted function ahead of time, into the compile cache.

    rtforce compile [--config FILE]

numba compiles the laws, the drive, the simulator and the safety monitor on their first call (about
7 s of CPU). Run at install (the README's install line does), this leaves the first real command
loading them from the cache (:mod:`rtforce.core.jit`) instead. It runs what the commands run: one
short window of the offline simulator (the laws, the drive, the monitor, the metrics, the stiffness
estimate) and the live loop's warm-up (the laws a late or missing command calls). Then it checks
that every function of ``JITTED_MODULES`` has code, and names any that has none.

Last, it builds the signatures so compiled into one extension module (:mod:`rtforce.core.aot`),
which later commands load without importing numba. ``RTFORCE_AOT=0`` skips that; a build that
fails (no C compiler) is reported and leaves the cache as it is, which the commands then use.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from typing import TYPE_CHECKING, Any

from rtforce.cli.common import add_config_argument, collection_paused, config_from_args, progress
from rtforce.core.errors import UsageError

if TYPE_CHECKING:
    from rtforce.core.config import Config

__all__ = ["jitted_functions", "register"]

_SCRATCH_SECONDS = 0.2  # one short window: every function is called, the run itself is ms


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("compile", help="compile the control laws into the cache (at install)")
    add_config_argument(parser)
    parser.set_defaults(handler=_run)


def jitted_functions() -> dict[str, Any]:
    """Every function made by :func:`rtforce.core.jit.njit` in :data:`rtforce.core.jit.JITTED_MODULES`
    (a numba dispatcher, or an :class:`~rtforce.core.aot.AheadOfTimeFunction`), by qualified name."""
    from rtforce.core.aot import AheadOfTimeFunction
    from rtforce.core.jit import JITTED_MODULES

    found = {}
    for module_name in JITTED_MODULES:
        module = importlib.import_module(module_name)
        for name, value in vars(module).items():
            py_func = getattr(value, "py_func", None)
            is_jitted = isinstance(value, AheadOfTimeFunction) or type(value).__name__ == "CPUDispatcher"
            if is_jitted and getattr(py_func, "__module__", None) == module_name:
                found[f"{module_name}.{name}"] = value
    return found


def _run(args: argparse.Namespace) -> int:
    from rtforce.core.jit import ahead_of_time_state, cache_folder, cache_state, has_cached_code

    config = config_from_args(args)
    before = cache_state()
    folder = None if before == "off" else cache_folder()
    if folder is None:
        raise UsageError("the compile cache is off ($RTFORCE_NUMBA_CACHE) or has no folder: nothing to keep")
    jitted_functions()  # made now: the module compiled ahead of time is loaded, or is not there
    if ahead_of_time_state() == "loaded":
        return _check_ahead_of_time()
    progress("compile", f"compiling the control laws into {folder} ..." if before != "compiled"
             else f"the control laws are in {folder}; loading them to check ...")  # fmt: skip
    started = time.monotonic()
    with collection_paused():
        _exercise(config)
    functions = jitted_functions()
    missing = sorted(name for name, dispatcher in functions.items() if not has_cached_code(dispatcher))
    count = len(functions)
    print(f"rtforce compile: {count - len(missing)} of {count} functions have code in the cache, "
          f"{time.monotonic() - started:.1f} s")  # fmt: skip
    if missing:
        print(f"rtforce compile: not called, so compiled at their first use: {', '.join(missing)}")
    _build_ahead_of_time(functions)
    return 0


def _check_ahead_of_time() -> int:
    """This digest's module is there and loaded: say what it holds."""
    from rtforce.core.jit import ahead_of_time_folder

    functions = jitted_functions()
    built = sorted(name for name, function in functions.items() if function.variants)
    signatures = sum(len(function.variants) for function in functions.values())
    print(f"rtforce compile: {len(built)} of {len(functions)} functions ({signatures} signatures) "
          f"compiled ahead of time, in {ahead_of_time_folder()}")  # fmt: skip
    left = sorted(functions.keys() - set(built))
    if left:
        print(f"rtforce compile: not in it, so numba compiles them at their first use: {', '.join(left)}")
    return 0


def _build_ahead_of_time(functions: dict[str, Any]) -> None:
    """Build the module from the signatures numba compiled (skipped with ``RTFORCE_AOT=0``)."""
    from rtforce.core import aot
    from rtforce.core.jit import AOT_ENV, ahead_of_time_folder

    folder = ahead_of_time_folder()
    if os.environ.get(AOT_ENV, "").strip().lower() in {"0", "false", "no", "off"} or folder is None:
        print(f"rtforce compile: nothing built ahead of time (${AOT_ENV} is off)")
        return
    progress("compile", f"building them ahead of time (numba.pycc) into {folder} ...")
    started = time.monotonic()
    try:
        count, not_built = aot.build(functions, folder)
    except Exception as err:  # a C compiler or a header missing: the cache above still serves
        print(f"rtforce compile: building ahead of time failed, so the commands import numba and load "
              f"the cache: {type(err).__name__}: {err}", file=sys.stderr)  # fmt: skip
        return
    print(f"rtforce compile: {count} signatures of {len(functions) - len(not_built)} functions "
          f"built ahead of time, {time.monotonic() - started:.1f} s")  # fmt: skip


def _exercise(config: Config) -> None:
    """Call every jitted function the commands call, as they call it (the same argument types)."""
    from rtforce.control_loop import ControlLoop
    from rtforce.core.drive import compile_now
    from rtforce.simulate import simulate
    from rtforce.system import build_system

    system = build_system(config)
    gains = config.gains.initial
    simulate(system, gains, _SCRATCH_SECONDS)
    ControlLoop(system, gains).warm_up()
    compile_now()  # the drive's and the plant's, as the plant emulator calls them
