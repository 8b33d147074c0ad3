"""A CSV of N gain sets for ``rtforce check-gains --csv``: log-uniform in the PSO box, seeded.

.venv/bin/python benchmarks/make_gain_rows.py 100000 rows.csv [--seed 7]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from rtforce.core.config import Config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rows", type=int)
    parser.add_argument("out", type=Path)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    pso = Config().pso
    low = np.log([pso.mass[0], pso.spring[0], pso.damper[0]])
    high = np.log([pso.mass[1], pso.spring[1], pso.damper[1]])
    gains = np.exp(np.random.default_rng(args.seed).uniform(low, high, size=(args.rows, 3)))
    with args.out.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["mass", "spring", "damper"])
        writer.writerows((f"{m:.6g}", f"{k:.6g}", f"{b:.6g}") for m, k, b in gains)


if __name__ == "__main__":
    main()
