"""The stability gate's false-accept audit on a large sample (tests/test_stability_sample.py runs
3,000 candidates of the same draw on every CI run):

    .venv/bin/python benchmarks/bench_false_accepts.py [--candidates 10000]

Prints the accepted candidates with an eigenvalue on or outside the unit circle (must be 0), the
unstable candidates (all rejected), the candidates decaying faster than rho and how many of them
got a certificate, and the fraction of the box accepted: the figures of docs/stability.md, section 7.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from tests.test_stability_sample import audit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--candidates", type=int, default=10_000, help="uniform draws (plus corners and edges)"
    )
    args = parser.parse_args()
    started = time.monotonic()
    result = audit(args.candidates)
    fast = int(np.count_nonzero(result.radius < result.rho))
    unstable = int(np.count_nonzero(result.radius >= 1.0))
    print(f"candidates: {len(result.candidates)} ({args.candidates} uniform, corners, edges)")
    print(f"false accepts (accepted, radius >= 1): {len(result.false_accepts)}")
    print(f"unstable (radius >= 1): {unstable}, rejected {unstable - len(result.false_accepts)}")
    print(f"decaying faster than rho: {fast}, certified {fast - len(result.uncertified_fast)}")
    print(f"accepted: {result.accepted.mean():.1%}")
    print(f"{time.monotonic() - started:.0f} s wall on {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
