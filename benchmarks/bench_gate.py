"""Time the stability gate per candidate: median and p95, over candidates drawn from the PSO box.

    .venv/bin/python benchmarks/bench_gate.py [--candidates 300] [--seed 0] [--cross-check] [--tightness]

Reports three figures: every candidate (as ``screen`` sees them: the eigenvalue pre-filter answers
the unstable ones without a solve), only the candidates that reach the solver, and the cvxpy +
solver part alone. Wall-clock and CPU times are both printed; on a shared machine the wall-clock
figures are noisy (the load average is printed with them). Run it with OPENBLAS_NUM_THREADS=1 too:
on a loaded 2-core machine a multi-threaded OpenBLAS turns some 3x3 LAPACK calls (scipy's expm in
``impedance_coefficients``) into several milliseconds each.

``--tightness`` also prints how close the certified margins come to python-control's margins of
the same loop, over the accepted candidates (the table in docs/stability.md).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from rtforce.core.config import Config
from rtforce.stability import StabilityGate


def _line(name: str, values_ms: list[float]) -> str:
    if not values_ms:
        return f"{name:34s} (none)"
    v = np.asarray(values_ms)
    return (
        f"{name:34s} n={len(v):5d}  median {np.median(v):7.2f} ms  p95 {np.percentile(v, 95):7.2f} ms"
        f"  max {np.max(v):7.2f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cross-check", action="store_true", help="include python-control's margins")
    parser.add_argument("--tightness", action="store_true", help="certified vs python-control margins")
    args = parser.parse_args()

    config = Config()
    box = config.pso
    rng = np.random.default_rng(args.seed)
    lows = np.array([box.mass[0], box.spring[0], box.damper[0]])
    highs = np.array([box.mass[1], box.spring[1], box.damper[1]])
    candidates = rng.uniform(lows, highs, size=(args.candidates, 3))

    start = time.perf_counter()
    gate = StabilityGate(config)
    gate.check(*config.gains.initial, cross_check=args.cross_check)  # compiles the cvxpy problem
    first_ms = (time.perf_counter() - start) * 1e3

    wall, cpu, solved_wall, solver_only = [], [], [], []
    accepted = 0
    verdicts = []
    for row in candidates:
        t0, c0 = time.perf_counter(), time.process_time()
        verdict = gate.check(*row, cross_check=args.cross_check)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        accepted += verdict.accepted
        verdicts.append(verdict)
        if verdict.solver:
            solved_wall.append(wall[-1])
            solver_only.append(verdict.solve_ms)

    print(f"stability gate, {args.candidates} candidates from the PSO box (seed {args.seed}),")
    load = os.getloadavg()[0]
    print(
        f"cross-check {'on' if args.cross_check else 'off'}; load average {load:.2f} on {os.cpu_count()} CPUs"
    )
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', '(unset)')}")
    print(f"construction + first check (cvxpy compile): {first_ms:.0f} ms")
    print(_line("per candidate, wall", wall))
    print(_line("per candidate, CPU", cpu))
    print(_line("reaching the solver, wall", solved_wall))
    print(_line("cvxpy + solver only, wall", solver_only))
    print(f"accepted {accepted} / {args.candidates}")
    if args.tightness:
        _tightness(gate, [v for v in verdicts if v.gamma < float("inf")], config.gains.initial)


def _tightness(gate: StabilityGate, verdicts: list, paper: tuple[float, float, float]) -> None:
    """Certified / python-control ratios (1 = exact) over the candidates with a certified gamma."""
    checked = [gate.check(v.mass, v.spring, v.damper, cross_check=True) for v in verdicts]
    ratios = {
        "modulus margin": [v.modulus_margin / v.pc_modulus_margin for v in checked],
        "gain margin": [v.gain_margin / v.pc_gain_margin for v in checked],
        "phase margin": [v.phase_margin_deg / v.pc_phase_margin_deg for v in checked],
    }
    print(f"\ncertified / python-control, {len(checked)} candidates with a certified gamma")
    print("| margin | min | median | max | certified > python-control |")
    print("|---|---|---|---|---|")
    for name, values in ratios.items():
        v = np.asarray(values)
        above = int(np.count_nonzero(v > 1.0 + 1e-6))
        print(f"| {name} | {v.min():.4f} | {np.median(v):.4f} | {v.max():.6f} | {above} |")
    v = gate.check(*paper, cross_check=True)
    print(
        f"\npaper's optimum {paper}: gamma {v.gamma:.4f}; modulus {v.modulus_margin:.4f} "
        f"(pc {v.pc_modulus_margin:.4f}); GM {v.gain_margin:.3f} (pc {v.pc_gain_margin:.3f}); "
        f"PM {v.phase_margin_deg:.2f} deg (pc {v.pc_phase_margin_deg:.2f} deg)"
    )


if __name__ == "__main__":
    main()
