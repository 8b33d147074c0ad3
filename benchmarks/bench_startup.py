"""Start-up of the commands: wall time cold (empty compile cache) and warm, and the first progress line.

Each command runs as its own process, as a user runs it: ``python -m rtforce.cli.main ...``.
Cold is the first run with an empty compile cache (a fresh ``NUMBA_CACHE_DIR``), warm the runs
after it (median). The floor is a process that only imports numba and scipy.linalg, which
every command that simulates needs. Goals (issue 12): simulate <= 0.6 s warm; tune --offline
(gate on) <= 1.0 s warm and <= 5 s cold; the first progress line within 1 s.

    .venv/bin/python benchmarks/bench_startup.py [--repeat 3]
"""

from __future__ import annotations

import argparse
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
FLOOR = [sys.executable, "-c", "import numba, scipy.linalg"]


@dataclass(frozen=True)
class Run:
    wall_s: float
    cpu_s: float  # user + system CPU time of the process: near its wall time on an idle machine
    first_line_s: float | None  # None: the command printed nothing on stderr


def _run(command: list[str], cache: Path) -> Run:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(cache)}
    env.pop("RTFORCE_NUMBA_CACHE", None)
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


def _measure(arguments: list[str], repeat: int) -> tuple[Run, list[Run]]:
    with tempfile.TemporaryDirectory(prefix="rtforce-bench-cache-") as folder:
        cold = _run(_cli(arguments), Path(folder))
        warm = [_run(_cli(arguments), Path(folder)) for _ in range(repeat)]
    return cold, warm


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
    args = parser.parse_args()
    print(f"load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as folder:
        floor = [_run(FLOOR, Path(folder)) for _ in range(args.repeat)]
    floor_wall, floor_cpu = _median(floor, "wall_s"), _median(floor, "cpu_s")
    print(
        f"floor (a process importing numba and scipy.linalg): wall {floor_wall:.2f} s, cpu {floor_cpu:.2f} s"
    )
    print("seconds; wall and cpu (user + system) of the process; warm: median of the warm runs")
    header = (
        "command",
        "run",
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
        cold, warm = _measure(arguments, args.repeat)
        warm_goal, cold_goal = GOALS_S.get(label, (None, None))
        for run, runs, goal in (("cold", [cold], cold_goal), ("warm", warm, warm_goal)):
            wall, cpu = _median(runs, "wall_s"), _median(runs, "cpu_s")
            name = label if run == "cold" else ""
            ratios = (
                f"{wall / floor_wall:.2f}",
                f"{cpu / floor_cpu:.2f}",
                _against(wall, goal),
                _against(cpu, goal),
            )
            rows.append((name, run, f"{wall:.2f}", f"{cpu:.2f}", _first_line(runs), *ratios))
        warm_cpu[label] = _median(warm, "cpu_s")
    widths = [max(len(str(row[i])) for row in (header, *rows)) for i in range(len(header))]
    for row in (header, *rows):
        print("  ".join(str(cell).ljust(width) for cell, width in zip(row, widths, strict=True)))
    gated, ungated = warm_cpu["tune --offline (gate on)"], warm_cpu["tune --offline --no-gate"]
    print(
        f"the gate (cvxpy import and screening) in warm tune: {gated - ungated:.2f} s cpu, "
        f"{1 - ungated / gated:.0%} of it"
    )
    print(f"first progress line goal: {FIRST_LINE_GOAL_S:g} s (simulate prints one only when it compiles)")
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
