"""``rtforce compile``: compile every jitted function ahead of time, into the compile cache.

    rtforce compile [--config FILE]

numba compiles the laws, the drive, the simulator and the safety monitor on their first call (about
7 s of CPU). Run at install (the README's install line does), this leaves the first real command
loading them from the cache (:mod:`rtforce.core.jit`) instead. It runs what the commands run: one
short window of the offline simulator (the laws, the drive, the monitor, the metrics, the stiffness
estimate) and the live loop's warm-up (the laws a late or missing command calls). Then it checks
that every function of ``JITTED_MODULES`` has code, and names any that has none.
"""

from __future__ import annotations

import argparse
import importlib
import time
from typing import TYPE_CHECKING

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


def jitted_functions() -> dict[str, object]:
    """Every numba dispatcher defined in :data:`rtforce.core.jit.JITTED_MODULES`, by qualified name."""
    from numba.core.registry import CPUDispatcher

    from rtforce.core.jit import JITTED_MODULES

    found = {}
    for module_name in JITTED_MODULES:
        module = importlib.import_module(module_name)
        for name, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and value.py_func.__module__ == module_name:
                found[f"{module_name}.{name}"] = value
    return found


def _run(args: argparse.Namespace) -> int:
    from rtforce.core.jit import cache_folder, cache_state, has_cached_code

    config = config_from_args(args)
    before = cache_state()
    folder = None if before == "off" else cache_folder()
    if folder is None:
        raise UsageError("the compile cache is off ($RTFORCE_NUMBA_CACHE) or has no folder: nothing to keep")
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
    return 0


def _exercise(config: Config) -> None:
    """Call every jitted function the commands call, as they call it (the same argument types)."""
    from rtforce.control_loop import ControlLoop
    from rtforce.simulate import simulate
    from rtforce.system import build_system

    system = build_system(config)
    gains = config.gains.initial
    simulate(system, gains, _SCRATCH_SECONDS)
    ControlLoop(system, gains).warm_up()
