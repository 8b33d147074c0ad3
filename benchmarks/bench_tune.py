"""Offline tuning speed: the paper's budget (24 x 20 evaluations of a 2 s window at 1 kHz).

Prints the wall time of `tune_offline` (numba compiled beforehand, compile time shown apart),
plant steps per second, and the same with the stability gate screening every particle.
Target (issue 2): <= 0.5 s for the simulation part on this machine.

    .venv/bin/python benchmarks/bench_tune.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from rtforce.core.config import Config
from rtforce.simulate import swarm_fitness
from rtforce.system import build_system
from rtforce.tune import tune_offline


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    system = build_system(Config())
    start = time.perf_counter()
    swarm_fitness(system, np.array([[0.01, 0.1, 9.263]]))
    compile_s = time.perf_counter() - start
    walls = []
    for _ in range(args.repeat):
        result = tune_offline(system, seed=args.seed)
        walls.append(result.wall_s)
    steps = result.evaluations * system.window_samples
    median = statistics.median(walls)
    print(f"load average {os.getloadavg()[0]:.2f}; numba compile (once per process) {compile_s:.2f} s")
    print(f"tune --offline (no gate): {result.evaluations} evaluations x {system.window_samples} steps")
    spread = f"min {min(walls):.3f}, max {max(walls):.3f}"
    print(f"  wall median {median:.3f} s ({spread}) over {args.repeat} runs")
    print(f"  plant steps per second {steps / median:,.0f}  (target: wall <= 0.5 s)")
    from rtforce.stability import make_gate_screen

    gated = tune_offline(system, seed=args.seed, screen=make_gate_screen(system.config))
    print(f"tune --offline with the stability gate: wall {gated.wall_s:.2f} s, {gated.rejected} rejected")


if __name__ == "__main__":
    main()
