"""Start-up of the commands (wall and CPU: cold, numba cache, installed, warm) and the first progress line.

Each command runs as its own process, as a user runs it: ``python -m rtforce.cli.main ...``.
Cold is the first run with an empty compile cache (a fresh ``NUMBA_CACHE_DIR``: numba compiles);
"numba cache" the runs after it (median), which load numba's cached code; installed is the first
run after an install (the README's install runs ``rtforce compile``: a fresh cache filled by it,
with the module compiled ahead of time, no certificate stored yet), and warm the runs after that
(median): no numba imported. Two floors: a process that imports numba and scipy.linalg (what a run
from the numba cache needs) and one that imports numpy and scipy.linalg (a run from the module;
a warm simulate needs only numpy, a warm tune scipy.linalg too, for its certificate's check).
Goals (issue 12): simulate <= 0.6 s warm; tune --offline (gate on) <= 1.0 s warm and <= 5 s cold
(the first run after install); the first progress line within 1 s.

CPU time (user + system of the child) is what the goals mean on a quiet machine: on a loaded one
the wall time also counts the waits for a core. The breakdown then says where a warm
``simulate``'s CPU goes, phase by phase, in one process (the median of ``--repeat`` processes).

    .venv/bin/python benchmarks/bench_startup.py [--repeat 3] [--no-breakdown]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GAINS = "0.01,0.1,9.263"
COMMANDS = {
    "simulate (one 2 s window)": ["simulate", "--gains", GAINS],
    "tune --offline (gate on)": ["tune", "--offline", "--seed", "1"],
    "tune --offline --no-gate": ["tune", "--offline", "--seed", "1", "--no-gate"],
}
GOALS_S = {  # (warm, cold) goals of issue 12
    "simulate (one 2 s window)": (0.6, None),
    "tune --offline (gate on)": (1.0, 5.0),
}
FIRST_LINE_GOAL_S = 1.0
# What a command that simulates imports before any of its own work, as rtforce's start imports it:
# one BLAS thread, collection paused, the objects frozen out of the exit's collections.
FLOORS = {
    "numba, scipy.linalg (a run from the numba cache)": "numba, scipy.linalg",
    "numpy, scipy.linalg (a run from the module compiled ahead of time)": "numpy, scipy.linalg",
}
FLOOR_ENV = dict.fromkeys(("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"), "1")
# A warm `rtforce simulate`, phase by phase in one process (CPU s): prints one JSON object.
BREAKDOWN = f"""
import gc, json, os, sys, time
for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(name, "1")
phases, last = {{}}, 0.0
def mark(name):
    global last
    now = time.process_time()
    phases[name] = now - last
    last = now
mark("python start")
gc.disable()
import numpy
mark("import numpy")
from rtforce.cli.main import _build_parser
_build_parser()
from rtforce.core.config import load_config
config = load_config(None)
mark("command line and configuration")
from rtforce.core.jit import ahead_of_time_folder
from rtforce.core.aot import load
load(ahead_of_time_folder())
mark("the module compiled ahead of time loaded")
from rtforce.simulate import simulate
from rtforce.system import build_system
system = build_system(config)
mark("rtforce modules, the system")
simulate(system, ({GAINS}))
FIRST, RUN = "the first run's extra (first run less the second)", "the run (a 2 s window, monitor, metrics)"
mark(FIRST)
simulate(system, ({GAINS}))
mark(RUN)
phases[FIRST] -= phases[RUN]
assert "numba" not in sys.modules, "the breakdown ran with numba: no module compiled ahead of time"
assert "scipy.linalg" not in sys.modules, "a warm simulate imported scipy.linalg"
gc.freeze()
print(json.dumps(phases))
"""


@dataclass(frozen=True)
class Run:
    wall_s: float
    cpu_s: float  # user + system CPU time of the process: near its wall time on an idle machine
    first_line_s: float | None  # None: the command printed nothing on stderr


def _breakdown(repeat: int, cache: Path) -> dict[str, float]:
    """The median CPU per phase of ``repeat`` warm processes (after ``rtforce compile`` and a first one)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(cache)}
    env.pop("RTFORCE_NUMBA_CACHE", None)
    env.pop("RTFORCE_AOT", None)
    _run(_cli(["compile"]), cache)
    runs = []
    for _ in range(repeat + 1):
        done = subprocess.run(
            [sys.executable, "-c", BREAKDOWN], cwd=ROOT, env=env, capture_output=True, text=True, check=True
        )
        runs.append(json.loads(done.stdout))
    warm = runs[1:]
    return {name: statistics.median(run[name] for run in warm) for name in warm[0]}


def _run(command: list[str], cache: Path, extra_env: dict[str, str] | None = None) -> Run:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(cache)}
    for name in ("RTFORCE_NUMBA_CACHE", "RTFORCE_AOT"):
        env.pop(name, None)
    env.update(extra_env or {})
    cpu_before = _children_cpu_s()
    start = time.perf_counter()
    process = subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    first = process.stderr.readline()
    first_line_s = time.perf_counter() - start if first else None
    rest = process.stderr.read()
    if process.wait() != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{first}{rest}")
    return Run(time.perf_counter() - start, _children_cpu_s() - cpu_before, first_line_s)


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _cli(arguments: list[str]) -> list[str]:
    return [sys.executable, "-m", "rtforce.cli.main", *arguments]


def _measure(arguments: list[str], repeat: int) -> dict[str, list[Run]]:
    """A command's runs: cold and from the numba cache (a fresh cache), then installed (after
    ``rtforce compile`` into another fresh cache) and warm."""
    with tempfile.TemporaryDirectory(prefix="rtforce-bench-cache-") as folder:
        cold = _run(_cli(arguments), Path(folder))
        from_cache = [_run(_cli(arguments), Path(folder)) for _ in range(repeat)]
    with tempfile.TemporaryDirectory(prefix="rtforce-bench-cache-") as folder:
        _run(_cli(["compile"]), Path(folder))
        installed = _run(_cli(arguments), Path(folder))
        warm = [_run(_cli(arguments), Path(folder)) for _ in range(repeat)]
    return {"cold": [cold], "numba cache": from_cache, "installed": [installed], "warm": warm}


def _compile_run() -> Run:
    """``rtforce compile`` into an empty cache: what the install adds."""
    with tempfile.TemporaryDirectory(prefix="rtforce-bench-cache-") as folder:
        return _run(_cli(["compile"]), Path(folder))


def _first_line(runs: list[Run]) -> str:
    seen = [run.first_line_s for run in runs if run.first_line_s is not None]
    return f"{max(seen):.2f}" if seen else "-"


def _against(value: float, goal: float | None) -> str:
    return f"{value / goal:.2f} x {goal:g} s" if goal else ""


def _median(runs: list[Run], field: str) -> float:
    return statistics.median(getattr(run, field) for run in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="warm runs per command (median)")
    parser.add_argument(
        "--no-breakdown", action="store_true", help="skip the phase-by-phase CPU of a warm simulate"
    )
    args = parser.parse_args()
    print(f"load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    floors = {}
    with tempfile.TemporaryDirectory() as folder:
        for label, modules in FLOORS.items():
            code = f"import gc; gc.disable(); import {modules}; gc.freeze()"
            runs = [_run([sys.executable, "-c", code], Path(folder), FLOOR_ENV) for _ in range(args.repeat)]
            floors[label] = (_median(runs, "wall_s"), _median(runs, "cpu_s"))
            wall, cpu = floors[label]
            print(f"floor, a process importing {label}: wall {wall:.2f} s, cpu {cpu:.2f} s")
    # a run from the numba cache against the first floor, one from the module against the second
    floor_of = {"cold": 0, "numba cache": 0, "installed": 1, "warm": 1}
    print("seconds; wall and cpu (user + system) of the process; numba cache and warm: medians")
    header = (
        "command",
        "run",
        "load",
        "wall",
        "cpu",
        "1st line",
        "wall/floor",
        "cpu/floor",
        "wall vs goal",
        "cpu vs goal",
    )
    rows = []
    warm_cpu = {}
    for label, arguments in COMMANDS.items():
        measured = _measure(arguments, args.repeat)
        warm_goal, cold_goal = GOALS_S.get(label, (None, None))
        goals = {"installed": cold_goal, "warm": warm_goal}
        for run, runs in measured.items():
            wall, cpu = _median(runs, "wall_s"), _median(runs, "cpu_s")
            floor_wall, floor_cpu = list(floors.values())[floor_of[run]]
            name = label if run == "cold" else ""
            ratios = (
                f"{wall / floor_wall:.2f}",
                f"{cpu / floor_cpu:.2f}",
                _against(wall, goals.get(run)),
                _against(cpu, goals.get(run)),
            )
            load = f"{os.getloadavg()[0]:.1f}"
            rows.append((name, run, load, f"{wall:.2f}", f"{cpu:.2f}", _first_line(runs), *ratios))
        warm_cpu[label] = _median(measured["warm"], "cpu_s")
    widths = [max(len(str(row[i])) for row in (header, *rows)) for i in range(len(header))]
    for row in (header, *rows):
        print("  ".join(str(cell).ljust(width) for cell, width in zip(row, widths, strict=True)))
    compiled = _compile_run()
    print(
        f"the install's rtforce compile (empty cache): wall {compiled.wall_s:.2f} s, "
        f"cpu {compiled.cpu_s:.2f} s"
    )
    gated, ungated = warm_cpu["tune --offline (gate on)"], warm_cpu["tune --offline --no-gate"]
    print(
        f"the gate (cvxpy import and screening) in warm tune: {gated - ungated:.2f} s cpu, "
        f"{1 - ungated / gated:.0%} of it"
    )
    print(f"first progress line goal: {FIRST_LINE_GOAL_S:g} s (simulate prints one only when it compiles)")
    if not args.no_breakdown:
        _print_breakdown(args.repeat)
    print(f"load average at end {os.getloadavg()[0]:.2f}")


def _print_breakdown(repeat: int) -> None:
    with tempfile.TemporaryDirectory(prefix="rtforce-bench-cache-") as folder:
        phases = _breakdown(repeat, Path(folder))
    total = sum(phases.values())
    print(f"warm simulate, CPU by phase in one process (median of {repeat}; s):")
    for name, seconds in phases.items():
        print(f"  {name:52s} {seconds:6.3f}  {seconds / total:4.0%}")
    print(f"  {'total (the process exits in about 0.01 s more)':52s} {total:6.3f}")


if __name__ == "__main__":
    main()
