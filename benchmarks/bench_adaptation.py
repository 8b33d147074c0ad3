"""The re-adaptation goal: a 60 s run whose spring changes at window boundaries, unknown to the controller.

    .venv/bin/python benchmarks/bench_adaptation.py [--config configs/adaptation-demo.toml] [--duration 60]

The truth (``[plant] k_env_schedule``: 1000 -> 3000 at 10 s -> 500 at 24 s -> 1000 at 40 s, 0.02 N
sensor noise) is read by the simulator's plant only; the controller assumes ``[model] k_env``. Printed,
per environment (a run of windows with one true stiffness):

- detection: the first ``change_detected`` after the change, in seconds after the start of the
  first window in it (goal <= 0.5 s);
- certified gains in the loop: the ``gains_applied`` that follows, and whether it came by the start
  of the next window (goal: yes), with the certified interval and whether it contains the truth;
- recalled or re-tuned (goal: the return to 1000 recalls, with no re-tune), and the online
  refinement that followed (particles run on the loop, particles adopted);
- the best window after the new gains against the offline optimum for the true stiffness
  (``rtforce tune --offline`` with [plant] and [model] both at it, the stability gate on, as the
  command runs by default), two ways: (a) against its chained ``best_fitness`` (a window that
  followed another particle's window, which no loop running those gains reproduces), and (b)
  against its ``best_repeated``, the offline optimum a loop reproduces (the swarm's best distinct
  particles run window after window of their own; goal: <= 10 % above);
- the band: the largest excursion beyond the band after entry over every window (goal 0, the
  safety monitor stops at 0.25 N).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rtforce.adaptive_run import belief_config, run_adaptive
from rtforce.core.config import load_config
from rtforce.stability.screen import make_swarm_gate
from rtforce.system import build_system
from rtforce.tune import score_repeated, tune_offline

REFINE_KINDS = ("refine_trial", "refined", "refine_kept", "refine_refused")


def environments(run) -> list[dict]:
    """The windows grouped by true stiffness: [{k_true, first, windows}]."""
    groups: list[dict] = []
    for index, window in enumerate(run.windows):
        if not groups or groups[-1]["k_true"] != window["k_true"]:
            groups.append({"k_true": window["k_true"], "first": index, "windows": []})
        groups[-1]["windows"].append(window)
    return groups


def goal_figures(run, config, optimum: dict[float, dict]) -> list[dict]:
    """Per environment after the first: the figures the goal names. ``optimum``: k_true -> the
    :func:`offline_optimum` there."""
    window = config.reference.window
    figures = []
    for group in environments(run)[1:]:
        t0 = group["windows"][0]["t_start"]
        t_end = group["windows"][-1]["t_start"] + window
        inside = [e for e in run.events if t0 <= e["t"] < t_end]
        detected = next((e for e in inside if e["kind"] == "change_detected"), None)
        applied = next((e for e in inside if e["kind"] == "gains_applied"), None)
        how = [e["kind"] for e in inside if e["kind"] in ("recalled", "retuned", "retune_refused")]
        after = [w for w in group["windows"] if applied is not None and w["t_start"] >= applied["t"]]
        best = min((w["fitness"] for w in after), default=float("nan"))
        offline = optimum[group["k_true"]]
        figures.append(
            {
                "k_true": group["k_true"],
                "detected_after_s": None if detected is None else detected["t"] - t0,
                "applied_at_s": None if applied is None else applied["t"],
                "applied_by_next_window": applied is not None and applied["t"] <= t0 + window + 1e-9,
                "interval": None if applied is None else applied["interval"],
                "interval_contains_truth": applied is not None
                and applied["interval"][0] <= group["k_true"] <= applied["interval"][1],
                "how": how,
                "refinement": {kind: sum(e["kind"] == kind for e in inside) for kind in REFINE_KINDS},
                "best_after": best,
                "first_after": after[0]["fitness"] if after else float("nan"),
                **{f"offline_{key}": value for key, value in offline.items()},
                "vs_offline_best_pct": 100.0 * (best / offline["best_fitness"] - 1.0),
                "vs_offline_best_repeated_pct": 100.0 * (best / offline["best_repeated"] - 1.0),
            }
        )
    return figures


def offline_optimum(config, k_true: float) -> dict[str, float]:
    """``rtforce tune --offline`` (the gate on) with [plant] and [model] at ``k_true``: its chained
    ``best_fitness``, its ``repeated_fitness`` (those gains run window after window of their own)
    and its ``best_repeated`` fitness (the best of the swarm's best distinct particles run so)."""
    belief = belief_config(config, k_true)
    system = build_system(belief)
    screen, certify = make_swarm_gate(belief)
    result = tune_offline(system, seed=config.pso.seed, screen=screen, certify=certify)
    score_repeated(system, result, certify)
    repeated = result.best_repeated["repeated_fitness"] if result.best_repeated else float("nan")
    return {
        "best_fitness": result.best_fitness,
        "repeated_fitness": result.repeated_fitness,
        "best_repeated": repeated,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/adaptation-demo.toml")
    parser.add_argument("--duration", type=float, default=60.0)
    args = parser.parse_args()
    config = load_config(args.config)
    start = time.perf_counter()
    run = run_adaptive(config, args.duration, seed=config.pso.seed)
    wall = time.perf_counter() - start
    truths = sorted({w["k_true"] for w in run.windows})
    optimum = {k: offline_optimum(config, k) for k in truths}
    beyond = max(w["max_excursion_beyond_band_after_entry"] for w in run.windows)
    print(f"{args.duration:g} s adaptive run, {len(run.windows)} windows, {wall:.1f} s wall (host shared)")
    print(f"band: largest excursion beyond it after entry, all windows: {beyond:.3f} N")
    for fig in goal_figures(run, config, optimum):
        refine = fig["refinement"]
        print(
            f"k_true {fig['k_true']:6g}: detected {fig['detected_after_s']} s into its first window; "
            f"{'+'.join(fig['how'])}; gains applied at {fig['applied_at_s']} s "
            f"(by the next window: {fig['applied_by_next_window']}), certified over {fig['interval']} "
            f"(contains the truth: {fig['interval_contains_truth']}); refinement: "
            f"{refine['refine_trial']} particles on the loop, {refine['refined']} adopted, "
            f"{refine['refine_refused']} boundaries with every try refused"
        )
        print(
            f"    best window after: {fig['best_after']:.1f} (the first: {fig['first_after']:.1f}); "
            f"tune --offline best_fitness (chained) {fig['offline_best_fitness']:.1f} "
            f"({fig['vs_offline_best_pct']:+.1f} %), best_repeated (reproducible) "
            f"{fig['offline_best_repeated']:.1f} ({fig['vs_offline_best_repeated_pct']:+.1f} %), "
            f"its best's repeated_fitness {fig['offline_repeated_fitness']:.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
