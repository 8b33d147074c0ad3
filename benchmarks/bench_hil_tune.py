"""The paper's whole PSO (24 x 20) online, through the bus, in lockstep; against the offline tuner.

Runs `rtforce hil --mode lockstep --tune --seed N` (plant emulator, controller and supervisor as
separate processes, local hub or vcan0), prints its wall time (goal in issue 3: <= 60 s) and its
best-fitness history beside `tune_offline`'s with the same configuration and gate.

    .venv/bin/python benchmarks/bench_hil_tune.py [--seed 1] [--config FILE] [--bus auto]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rtforce.core.config import load_config
from rtforce.stability import make_gate_screen
from rtforce.system import build_system
from rtforce.tune import tune_offline


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--config")
    parser.add_argument("--bus", default="auto")
    args = parser.parse_args()
    out = Path(tempfile.mkdtemp(prefix="rtforce-hil-tune-"))
    command = [sys.executable, "-m", "rtforce.cli.main", "hil", "--mode", "lockstep", "--tune",
               "--seed", str(args.seed), "--bus", args.bus, "--report", str(out)]  # fmt: skip
    if args.config:
        command += ["--config", args.config]
    load = os.getloadavg()[0]
    start = time.perf_counter()
    subprocess.run(command, check=True, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    report = json.loads((out / "report.json").read_text())
    online = report["tune"]
    config = load_config(args.config)
    offline = tune_offline(build_system(config), seed=args.seed, screen=make_gate_screen(config))
    print(f"load average at start {load:.2f}; report in {out}")
    print(f"online (lockstep over {report['bus']}): wall {wall:.1f} s, {report['cycles']} cycles "
          f"({report['cycles'] / wall:,.0f} cycles/s), {online['windows']} windows, "
          f"{online['rejected']} rejected by the gate")  # fmt: skip
    print(f"offline: wall {offline.wall_s:.2f} s")
    print("iteration  online best     offline best    relative difference")
    for i, (a, b) in enumerate(zip(online["history"], offline.history, strict=True), 1):
        print(f"{i:9d}  {a:14.6g}  {b:14.6g}  {abs(a - b) / b:.2e}")
    print(f"best online {online['best']} fitness {online['best_fitness']:.6g}")
    print(f"best offline {offline.best} fitness {offline.best_fitness:.6g}")


if __name__ == "__main__":
    main()
