"""Campaign throughput: ``rtforce sweep``'s tasks on a pool of 1 and of 2 processes, and on a local Ray.

The grid: 8 environments (stiffness values from 250 to 4000 N/rad) x 4 seeds, the default PSO
(24 particles x 20 iterations) unless ``--particles``/``--iterations`` say otherwise. Each backend
runs the same task list; the wall time includes starting the workers, and for ``--ray auto``
starting Ray; "running cluster" is a campaign on a local Ray that is already up (started and
stopped outside the clock), as ``--ray ADDRESS`` finds one. Every campaign starts with an empty
certificate store of its own (``$RTFORCE_CERTIFICATE_STORE``), as one over new environments
does. Goals (issue 12):
2 workers >= 1.8 x faster than 1; Ray local within 20 % of the pool of 2. The rows of every
backend must agree (same gains and fitness per task), which is checked too.

    .venv/bin/python benchmarks/bench_sweep.py [--environments 8] [--seeds 4] [--no-ray]
"""

from __future__ import annotations

import argparse
import os
import pickle
import statistics
import tempfile
import time

import numpy as np

from rtforce.core.config import Config
from rtforce.stability.store import STORE_VARIABLE
from rtforce.sweep import Environment, local_ray_options, make_tasks, run_pool, run_ray


def _grid(count: int) -> list[Environment]:
    return [Environment(k, k) for k in np.geomspace(250.0, 4000.0, count)]


def _key(rows: list[dict]) -> list[tuple]:
    return [(r["index"], r["mass"], r["spring"], r["damper"], r["fitness"]) for r in rows]


def _fresh_store() -> None:
    """A new, empty certificate store for the next campaign (its workers inherit it): a campaign
    over new environments finds no stored certificate, and the backends are compared alike."""
    os.environ[STORE_VARIABLE] = tempfile.mkdtemp(prefix="rtforce-bench-store-")


def _timed(run) -> tuple[float, list[dict]]:
    start = time.perf_counter()
    rows = run()
    return time.perf_counter() - start, rows


def _on_running_ray(tasks, workers: int):
    """A campaign on a local Ray cluster that is already up (``--ray ADDRESS``): the cluster is
    started before the clock and stopped after it; its workers start (and import rtforce) inside
    the timed campaign, as the pool's do."""
    import logging

    import ray

    def run() -> tuple[float, list[dict]]:
        ray.init(logging_level=logging.WARNING, log_to_driver=False, **local_ray_options(workers))
        try:
            return _timed(lambda: run_ray(tasks, "running", workers=workers))
        finally:
            ray.shutdown()

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--environments", type=int, default=8)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--particles", type=int, help="[pso] particles (default: the configuration's)")
    parser.add_argument("--iterations", type=int, help="[pso] iterations")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray measurement")
    parser.add_argument("--repeat", type=int, default=2, help="interleaved runs of every backend (best)")
    args = parser.parse_args()
    config = Config()
    pso = {k: v for k, v in (("particles", args.particles), ("iterations", args.iterations)) if v}
    if pso:
        config = config.with_values("pso", **pso)
    tasks = make_tasks(config, _grid(args.environments), range(1, args.seeds + 1))
    print(f"load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(
        f"{len(tasks)} tasks ({args.environments} environments x {args.seeds} seeds), "
        f"PSO {config.pso.particles} x {config.pso.iterations}"
    )
    print(f"data moved per task: {len(pickle.dumps(tasks[0]))} B in (pickled task)", end="", flush=True)
    backends = {
        "pool, 1 process": lambda: run_pool(tasks, 1),
        "pool, 2 processes": lambda: run_pool(tasks, 2),
    }
    if not args.no_ray:
        backends["Ray local, 2 CPUs"] = lambda: run_ray(tasks, "auto", workers=2)
    timed_apart = {"Ray local, running cluster": _on_running_ray(tasks, 2)} if not args.no_ray else {}
    walls: dict[str, list[float]] = {name: [] for name in (*backends, *timed_apart)}
    reference = None
    for _ in range(args.repeat):  # interleaved, so that a change of load hits every backend
        runs = [(name, lambda run=run: _timed(run)) for name, run in backends.items()]
        for name, run in [*runs, *timed_apart.items()]:
            _fresh_store()
            wall_s, rows = run()
            walls[name].append(wall_s)
            reference = rows if reference is None else reference
            assert _key(rows) == _key(reference), f"{name} disagrees with the pool of 1"
    print(f", {len(pickle.dumps(reference[0]))} B out (one row)")
    task_s = statistics.median(row["wall_s"] for row in reference)
    print(f"cost per task: median {task_s:.2f} s inside the worker")
    best = {name: min(values) for name, values in walls.items()}
    one, two = best["pool, 1 process"], best["pool, 2 processes"]
    print(f"wall s, best of {args.repeat} interleaved runs (all: {walls})")
    print(f"pool, 1 process:   {one:7.1f} s")
    print(f"pool, 2 processes: {two:7.1f} s   speed-up {one / two:.2f} x (goal >= 1.8 x)")
    if not args.no_ray:
        ray_s = best["Ray local, 2 CPUs"]
        print(
            f"Ray local, 2 CPUs: {ray_s:7.1f} s   {ray_s / two:.2f} x the pool of 2 (goal <= 1.2 x)"
            "  (--ray auto: starting the cluster included)"
        )
        running = best["Ray local, running cluster"]
        print(
            f"Ray, running cluster: {running:4.1f} s   {running / two:.2f} x the pool of 2 (goal <= 1.2 x)"
            "  (--ray ADDRESS: a local cluster already up, 2 CPUs)"
        )
    print("every backend gave the same gains and fitness for every task")
    print(f"load average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
