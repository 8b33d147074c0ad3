"""``rtforce sweep``: a tuning campaign over environments x seeds, on a process pool or Ray.

    rtforce sweep --k-env 500,1000,2000-4000 --seeds 4 [--workers N] [--ray ADDRESS|auto] --out DIR

Each (environment, seed) is ``rtforce tune --offline --seed SEED`` with ``[plant] k_env`` set to
the environment's stiffness (an interval's geometric middle); seeds are 1..N. DIR receives
sweep.csv and sweep.json (the table), sweep.png (the figure) and gain_memory.json (per stiffness
interval, the certified gains: docs/performance.md). Exit 0 when every environment has certified
gains, 1 otherwise, 2 for bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from rtforce.cli.common import add_config_argument, config_from_args, progress
from rtforce.core.errors import UsageError

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sweep",
        help="tune over a grid of environments x seeds",
        description="A tuning campaign: rtforce tune --offline for every environment stiffness (values "
        "or LO-HI intervals, N/rad) and seed 1..N, on a local process pool or a Ray cluster.",
    )
    parser.add_argument("--k-env", required=True, metavar="LIST", help="e.g. 500,1000,2000-4000 (N/rad)")
    parser.add_argument("--seeds", type=int, default=1, metavar="N", help="seeds 1..N per environment")
    parser.add_argument("--workers", type=int, metavar="N", help="processes (default: every core)")
    parser.add_argument(
        "--ray", metavar="ADDRESS", help="run on the Ray cluster at ADDRESS ('auto': start a local one)"
    )
    parser.add_argument(
        "--out", required=True, metavar="DIR", help="folder for the table, figure, gain memory"
    )
    add_config_argument(parser)
    parser.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from rtforce.sweep import make_tasks, parse_environments, run_pool, run_ray, write_campaign

    if args.seeds < 1:
        raise UsageError(f"--seeds must be >= 1, got {args.seeds}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: not a folder: {out}")
    environments = parse_environments(args.k_env)
    config = config_from_args(args)
    workers = args.workers or os.cpu_count() or 1
    count = len(environments) * args.seeds
    backend = f"Ray ({args.ray})" if args.ray else f"a pool of {min(workers, count)} processes"
    progress("sweep", f"{count} tasks ({len(environments)} environments x {args.seeds} seeds) on {backend}")
    tasks = make_tasks(config, environments, range(1, args.seeds + 1))
    bar = ProgressBar(len(tasks))
    start = time.perf_counter()
    if args.ray:
        rows = run_ray(tasks, args.ray, workers=args.workers, progress=bar.update)
    else:
        rows = run_pool(tasks, workers, progress=bar.update)
    wall_s = time.perf_counter() - start
    meta = {
        "environments": [e.label for e in environments],
        "seeds": args.seeds,
        "backend": "ray" if args.ray else "pool",
        "workers": workers,
        "wall_s": wall_s,
    }
    paths = write_campaign(rows, config, out, meta)
    certified = {row["k_env"] for row in rows if row["certified"]}
    missing = [e.label for e in environments if e.k_env not in certified]
    print(f"{len(rows)} tasks in {wall_s:.1f} s; wrote " + ", ".join(str(p) for p in paths.values()))
    if missing:
        print(f"NOT CERTIFIED: no seed gave certified gains for k_env {', '.join(missing)}")
        return 1
    return 0


class ProgressBar:
    """tasks done / total on stderr: one rewritten bar on a terminal, one line per task in a log."""

    def __init__(self, total: int, width: int = 30) -> None:
        self.total, self.width = total, width
        self.start = time.perf_counter()

    def update(self, done: int, total: int) -> None:
        elapsed = time.perf_counter() - self.start
        eta = elapsed / done * (total - done) if done else 0.0
        filled = round(self.width * done / total)
        bar = "#" * filled + "." * (self.width - filled)
        line = f"[{bar}] {done}/{total} tasks, {elapsed:.0f} s, eta {eta:.0f} s"
        if sys.stderr.isatty():
            print(f"\r{line}", end="\n" if done == total else "", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)
