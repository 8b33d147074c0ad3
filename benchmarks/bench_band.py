"""The hybrid layer for an unknown spring: band held, and no hammering of particles stable alone.

    .venv/bin/python benchmarks/bench_band.py [--particles 1000] [--seed 3] [--duration 6]

For each true stiffness (``[plant] k_env``) with the controller's prior at 1000 N/rad, with and
without 0.02 N of force noise, ``--particles`` gain sets uniform in the PSO ranges run from rest
with the layer on and off (the compiled swarm simulator). Printed per case:

- the worst excursion beyond the band after entry with the layer, and how many particles
  diverged or went non-finite;
- over the particles stable without the layer (spectral radius < 1 of the independent 7-state
  model at the true stiffness, and no divergence in the layer-off run): the largest excess of the
  layer-on trace's force reversals on a plateau after entry over the layer-off trace's, in any
  0.5 s window (sliding by 10 ms), its median, and the share of particles with an excess above 2;
- the median reversals in the 0.5 s window with the layer, the median mode switches and the
  median bang-bang share.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rtforce.core.config import Config
from rtforce.metrics import reversals_after_entry, tracking_metrics
from rtforce.simulate import simulate_swarm
from rtforce.stability.model import closed_loop
from rtforce.system import build_system

STIFFNESSES = (200.0, 300.0, 500.0, 1000.0, 2000.0, 3000.0, 5000.0)
WINDOW_S = 0.5
STRIDE_S = 0.01
ALLOWED_EXCESS = 2


def _particles(config: Config, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pso = config.pso
    return np.column_stack(
        [rng.uniform(*pso.mass, count), rng.uniform(*pso.spring, count), rng.uniform(*pso.damper, count)]
    )


def _stable_alone(config: Config, particles: np.ndarray, k_true: float) -> np.ndarray:
    plant = build_system(config).plant
    radius = np.empty(len(particles))
    for i, (m, k, b) in enumerate(particles):
        loop = closed_loop(plant, kp=config.pi.kp, ki=config.pi.ki, k_env=k_true, mass=m, spring=k, damper=b)
        radius[i] = np.max(np.abs(np.linalg.eigvals(loop.a)))
    return radius < 1.0


def _worst_window_excess(on: np.ndarray, off: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Per particle: max over 0.5 s windows of (reversals on - reversals off), and of reversals on."""
    width, stride = round(WINDOW_S / ts), round(STRIDE_S / ts)
    zero = np.zeros((on.shape[0], 1))
    cum_on = np.concatenate([zero, np.cumsum(on, axis=1)], axis=1)
    cum_off = np.concatenate([zero, np.cumsum(off, axis=1)], axis=1)
    starts = np.arange(0, on.shape[1] - width + 1, stride)
    count_on = cum_on[:, starts + width] - cum_on[:, starts]
    count_off = cum_off[:, starts + width] - cum_off[:, starts]
    return np.max(count_on - count_off, axis=1), np.max(count_on, axis=1)


def _case(config: Config, particles: np.ndarray, duration: float, k_true: float) -> dict:
    systems = {hybrid: build_system(config, hybrid=hybrid) for hybrid in (True, False)}
    traces = {hybrid: simulate_swarm(system, particles, duration) for hybrid, system in systems.items()}
    metrics = tracking_metrics(traces[True], config)
    off_metrics = tracking_metrics(traces[False], config)
    band = config.hybrid.band
    on_marks = reversals_after_entry(traces[True].force, traces[True].reference, band)
    off_marks = reversals_after_entry(traces[False].force, traces[False].reference, band)
    excess, reversals_on = _worst_window_excess(on_marks, off_marks, config.loop.ts)
    alone = _stable_alone(config, particles, k_true) & off_metrics["stable"]
    finite = np.all(np.isfinite(traces[True].force), axis=1)
    return {
        "excursion": float(np.max(metrics["max_excursion_beyond_band_after_entry"])),
        "diverged": int(np.count_nonzero(~metrics["stable"] | ~finite)),
        "stable_alone": int(np.count_nonzero(alone)),
        "excess_max": int(np.max(excess[alone])) if alone.any() else 0,
        "excess_median": float(np.median(excess[alone])) if alone.any() else 0.0,
        "excess_over": float(np.mean(excess[alone] > ALLOWED_EXCESS)) if alone.any() else 0.0,
        "reversals_median": float(np.median(reversals_on[alone])) if alone.any() else 0.0,
        "switches_median": float(np.median(metrics["mode_switches"])),
        "bang_median": float(np.median(metrics["bang_bang_fraction"])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--duration", type=float, default=6.0, help="seconds per run (3 windows)")
    parser.add_argument("--stiffness", type=float, nargs="*", default=list(STIFFNESSES))
    args = parser.parse_args()
    base = Config()
    particles = _particles(base, args.particles, args.seed)
    print(
        f"{args.particles} particles (seed {args.seed}), {args.duration:g} s from rest, prior "
        f"[model] k_env = {base.model.k_env:g} N/rad, envelope {list(base.model.k_env_range)}"
    )
    print(
        "k_true  noise  excursion_N  diverged  stable_alone  excess_max  excess_median  share>2  "
        "rev/0.5s_med  switches_med  bang_med  s"
    )
    worst_excursion, worst_excess = 0.0, 0
    for noise in (0.0, 0.02):
        for k_true in args.stiffness:
            config = base.with_values("plant", k_env=k_true).with_values("sensor", force_noise_std=noise)
            start = time.perf_counter()
            r = _case(config, particles, args.duration, k_true)
            worst_excursion = max(worst_excursion, r["excursion"])
            worst_excess = max(worst_excess, r["excess_max"])
            print(
                f"{k_true:6g}  {noise:5.2f}  {r['excursion']:11.3f}  {r['diverged']:8d}"
                f"  {r['stable_alone']:12d}  {r['excess_max']:10d}  {r['excess_median']:13.1f}"
                f"  {r['excess_over']:7.1%}"
                f"  {r['reversals_median']:12.1f}  {r['switches_median']:12.1f}  {r['bang_median']:8.1%}"
                f"  {time.perf_counter() - start:4.1f}"
            )
    print(f"worst excursion beyond the band after entry: {worst_excursion:.3f} N (goal <= 0.25)")
    print(
        f"worst reversal excess in 0.5 s over the layer-off trace: {worst_excess} (goal <= {ALLOWED_EXCESS})"
    )


if __name__ == "__main__":
    main()
