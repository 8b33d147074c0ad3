"""The interval gate's goals: false accepts, time per certificate, conservatism.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_interval_gate.py [--candidates 1000] [--seed 0]

Candidates uniform in the PSO box, each with an interval [LO, HI] drawn in the envelope (two
log-uniform stiffnesses, sorted). Each verdict is compared with a dense sweep (``--sweep`` points,
linear in k, ends included) of an independent python-control model of the loop
(tests/stability_reference.py). Printed:

- false accepts: accepted, yet the sweep finds a spectral radius >= 1 at some k of the interval
  (goal 0);
- the time per certificate (``check_ms``: the whole check, wall clock; goal <= 30 ms median), the
  same in this process's CPU time, and the solver time alone, with the load average: on a shared
  machine the wall-clock figures move with the load, the CPU figures much less;
- conservatism: of the candidates the sweep finds decaying faster than rho over the whole
  interval, the fraction refused, by reason (a modulus-margin refusal is the gate's threshold, not
  the certificate's looseness; ``--min-modulus-margin 0`` measures the stability part alone).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rtforce.core.config import Config
from rtforce.stability import StabilityGate
from rtforce.stability.interval_gate import k_env_envelope
from tests.stability_reference import draw_candidates, independent_loop, sweep_radius


def run(gate: StabilityGate, gains: np.ndarray, intervals: np.ndarray, sweep: int) -> dict:
    """Every verdict against the sweep; the figures the goals name."""
    rows = []
    for (mass, spring, damper), (lo, hi) in zip(gains, intervals, strict=True):
        cpu = time.process_time()
        verdict = gate.check_interval(mass, spring, damper, lo, hi)
        cpu_ms = (time.process_time() - cpu) * 1e3
        reference = independent_loop(mass, spring, damper, kp=gate.config.pi.kp, ki=gate.config.pi.ki)
        worst = float(np.max(sweep_radius(reference, np.linspace(lo, hi, sweep))))
        rows.append((verdict, worst, cpu_ms))
    cpu_ms = [c for _, _, c in rows]
    rows = [(v, r) for v, r, _ in rows]
    accepted = [(v, r) for v, r in rows if v.accepted]
    decaying = [(v, r) for v, r in rows if r < gate.rho]
    refused = Counter(v.status for v, _ in decaying if not v.accepted)
    return {
        "candidates": len(rows),
        "accepted": len(accepted),
        "false_accepts": [(v.mass, v.spring, v.damper, v.k_lo, v.k_hi, r) for v, r in accepted if r >= 1.0],
        "unstable_by_sweep": sum(1 for _, r in rows if r >= 1.0),
        "decaying_by_sweep": len(decaying),
        "refused_of_decaying": refused,
        "check_ms": [v.check_ms for v, _ in rows],
        "cpu_ms": cpu_ms,
        "solve_ms": [v.solve_ms for v, _ in rows if v.solve_ms > 0],
        "pieces": Counter(len(v.pieces) for v, _ in accepted),
    }


def _quantiles(values: list[float]) -> str:
    if not values:
        return "(none)"
    q = np.percentile(values, [50, 95, 100])
    return f"median {q[0]:7.1f} ms   p95 {q[1]:7.1f} ms   max {q[2]:7.1f} ms   (n={len(values)})"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--candidates", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sweep", type=int, default=200, help="stiffnesses per interval in the sweep")
    parser.add_argument("--min-modulus-margin", type=float, default=None, help="override [gate]")
    args = parser.parse_args()
    config = Config()
    if args.min_modulus_margin is not None:
        config = config.with_values("gate", min_modulus_margin=args.min_modulus_margin)
    gate = StabilityGate(config)
    gains, intervals = draw_candidates(args.candidates, args.seed, k_env_envelope(config))
    gate.check_interval(*gains[0], *intervals[0])  # first use builds the problems; not timed below
    started, cpu = time.perf_counter(), time.process_time()
    result = run(gate, gains, intervals, args.sweep)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    decaying = result["decaying_by_sweep"]
    refused = sum(result["refused_of_decaying"].values())
    print(
        f"interval gate: {result['candidates']} candidates (seed {args.seed}), "
        f"envelope {k_env_envelope(config)} N/rad"
    )
    print(
        f"  min_modulus_margin {config.gate.min_modulus_margin:g}, decay_rate {config.gate.decay_rate:g} 1/s"
    )
    print(
        f"  OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'default')}, load average "
        f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}, {wall:.0f} s wall, {cpu:.0f} s CPU"
    )
    print(f"  false accepts:        {len(result['false_accepts'])}  (goal 0) {result['false_accepts'][:3]}")
    print(f"  accepted:             {result['accepted']}  (pieces: {dict(sorted(result['pieces'].items()))})")
    print(f"  unstable by sweep:    {result['unstable_by_sweep']}")
    print(f"  time per certificate: {_quantiles(result['check_ms'])}  (goal <= 30 ms median)")
    print(f"  CPU time per check:   {_quantiles(result['cpu_ms'])}  (this process only)")
    print(f"  solver time alone:    {_quantiles(result['solve_ms'])}  (wall)")
    share = refused / decaying if decaying else float("nan")
    print(
        f"  conservatism:         {refused} of {decaying} that decay faster than rho over the whole "
        f"interval by the sweep are refused ({share:.1%}): {dict(result['refused_of_decaying'])}"
    )


if __name__ == "__main__":
    main()
