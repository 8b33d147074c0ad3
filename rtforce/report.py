"""The paper reproduction: docs/reproduction.md and its figures, regenerated from the code."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from rtforce.core.config import Config
from rtforce.metrics import tracking_metrics
from rtforce.plots import plot_comparison, plot_convergence
from rtforce.simulate import LoopState, simulate_swarm, swarm_fitness
from rtforce.system import build_system
from rtforce.tune import TuneResult, tune_offline

__all__ = ["write_reproduction"]

PAPER_OPTIMUM = (0.01, 0.1, 9.263)
LEARNING_PARTICLES = 6  # first particles of the first PSO iteration shown as the learning period
RANDOM_PARTICLES = 1000


def _learning_period(config: Config, result: TuneResult, out: Path) -> dict:
    """Fig. 3: the first particles of iteration 1, one window each, back to back as online."""
    particles = result.positions[0][:LEARNING_PARTICLES]
    series, stats = {}, {}
    for label, hybrid in (("non-hybrid", False), ("hybrid", True)):
        traces = simulate_swarm(build_system(config, hybrid=hybrid), particles, chained=LoopState())
        series[label] = traces.force.ravel()
        stats[label] = tracking_metrics(traces, config)
    reference = np.tile(traces.reference, LEARNING_PARTICLES)
    t = np.arange(len(reference)) * traces.ts
    finite = np.concatenate([f[np.isfinite(f)] for f in series.values()])
    ylim = (max(finite.min(), -30.0) - 1.0, min(finite.max(), 40.0) + 1.0)
    plot_comparison(
        t,
        reference,
        series,
        out / "fig3_learning_period.png",
        title=f"Learning period: first {LEARNING_PARTICLES} particles of PSO iteration 1 (seed 1)",
        band=config.hybrid.band,
        ylim=ylim,
    )
    return {"particles": particles, "stats": stats}


def _learned_period(config: Config, best: tuple[float, float, float], out: Path) -> dict:
    """Fig. 4: the learned gains over one window, hybrid vs non-hybrid."""
    series, stats = {}, {}
    for label, hybrid in (("non-hybrid", False), ("hybrid", True)):
        traces = simulate_swarm(build_system(config, hybrid=hybrid), np.array([best]))
        series[label] = traces.force[0]
        stats[label] = {k: v[0] for k, v in tracking_metrics(traces, config).items()}
    t = np.arange(len(traces.reference)) * traces.ts
    plot_comparison(
        t,
        traces.reference,
        series,
        out / "fig4_learned_period.png",
        title="Learned period: PSO optimum (seed 1)",
        band=config.hybrid.band,
    )
    return stats


def _random_particles(config: Config) -> dict:
    rng = np.random.default_rng(2026)
    n = RANDOM_PARTICLES
    gains = np.column_stack(
        [
            rng.uniform(*config.pso.mass, n),
            rng.uniform(*config.pso.spring, n),
            rng.uniform(*config.pso.damper, n),
        ]
    )
    out = {}
    for label, hybrid in (("non-hybrid", False), ("hybrid", True)):
        m = tracking_metrics(simulate_swarm(build_system(config, hybrid=hybrid), gains), config)
        excursion = m["max_excursion_beyond_band_after_entry"]
        out[label] = {
            "violating": int(np.count_nonzero((excursion > 0.25) | ~m["stable"])),
            "diverged": int(np.count_nonzero(~m["stable"])),
            "max_excursion": float(np.max(excursion)),
        }
    return out


def _row(name: str, gains: tuple[float, float, float], m: dict) -> str:
    return (
        f"| {name} | {gains[0]:.4g} | {gains[1]:.4g} | {gains[2]:.4g} | {m['fitness']:.1f} | {m['ise']:.1f} "
        f"| {m['sd']:.3f} | {m['overshoot_pct']:.1f} | {m['settling_time_s']:.3f} "
        f"| {m['max_excursion_beyond_band_after_entry']:.3f} | {m['bang_bang_fraction']:.3f} |"
    )


def write_reproduction(
    out_dir: str | Path = "report",
    config: Config | None = None,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Run the reproduction and write ``out_dir/reproduction.md`` with figures under figures/.

    ``progress(step)`` is told each step as it starts (the whole takes tens of seconds). The paper
    is reproduced with its own hand-back from bang-bang (``[hybrid] handover = "track"``: the law
    runs on under bang-bang); rtforce's default (``"hold"``) is tuned and compared after it.
    """
    config = _as_in_the_paper(config or Config())
    say = progress or (lambda step: None)
    out = Path(out_dir)
    figures = out / "figures"
    (figures / "paper").mkdir(parents=True, exist_ok=True)
    system = build_system(config)
    say("loading the stability gate (cvxpy)...")
    from rtforce.stability import StabilityGate

    gate = StabilityGate(config)
    say("tuning (PSO, seed 1, gate on)...")
    result = tune_offline(system, seed=1, screen=gate.screen)
    paper_verdict = gate.check(*PAPER_OPTIMUM)
    found_verdict = gate.check(*result.best)
    paper_fitness = float(swarm_fitness(system, np.array([PAPER_OPTIMUM]))[0])
    say("simulating the learning and learned periods, writing the figures...")
    plot_convergence(result.history, figures / "fig5_convergence.png", reference=paper_fitness)
    learning = _learning_period(config, result, figures)
    learned = _learned_period(config, result.best, figures)
    paper = _learned_period(config, PAPER_OPTIMUM, figures / "paper")
    say(f"simulating {RANDOM_PARTICLES} random particles...")
    random = _random_particles(config)
    say("tuning again with the default hand-back (hold)...")
    held = _with_handover(config, "hold", gate)
    text = _markdown(
        config, result, paper_fitness, learning, learned, paper, random, (paper_verdict, found_verdict)
    ) + _handover_section(config, held)
    path = out / "reproduction.md"
    path.write_text(text, encoding="utf-8")
    return path


def _as_in_the_paper(config: Config) -> Config:
    """The paper's setting: the spring is known (an envelope of +-0.1 % around the prior) and the
    law runs on under bang-bang (handover "track")."""
    k = config.model.k_env
    known = config.with_values("model", k_env_range=(k * 0.999, k * 1.001))
    return known.with_values("hybrid", handover="track")


def _with_handover(config: Config, handover: str, gate) -> dict:
    """The PSO and the paper's optimum under another hand-back from bang-bang."""
    other = config.with_values("hybrid", handover=handover)
    system = build_system(other)
    result = tune_offline(system, seed=1, screen=gate.screen)
    best = np.array([result.best])
    alone = build_system(other, hybrid=False)
    return {
        "result": result,
        "paper": float(swarm_fitness(system, np.array([PAPER_OPTIMUM]))[0]),
        "found_from_rest": float(swarm_fitness(system, best)[0]),
        "found_alone": float(swarm_fitness(alone, best)[0]),
    }


def _handover_section(config: Config, held: dict) -> str:
    result = held["result"]
    m, k, b = result.best
    return f"""
## With rtforce's default hand-back from bang-bang

The tables above use the paper's switch (`[hybrid] handover = "track"`): under
bang-bang the impedance filter and the PI integrator run on, the integrator tracking the applied
command. rtforce's default (`"hold"`, docs/adaptation.md) holds the law at the plant while bang-bang
acts, so that leaving it never pulls the force back (no hammering of the object). With it (the spring
still known) the paper's
optimum scores **{held["paper"]:.1f}** from rest, and the PSO (seed 1) finds (M, K, B) = ({m:.4g}, {k:.4g},
{b:.4g}) at **{result.best_fitness:.1f}** chained ({held["found_from_rest"]:.1f} from rest). That optimum leans on the
layer: without it the same gains score {held["found_alone"]:.4g}. Under "hold" the layer does the fast part of
every step, so slow, heavily damped particles score as well as fast ones; the paper's fitness (ISE and
SD of the error) does not tell the two apart.
"""


def _mass_sentence(config: Config, mass: float) -> str:
    if mass <= config.pso.mass[0] * (1 + 1e-6):
        return f"Like the paper, it drives the mass to its lower bound (M = {mass:.4g})."
    return f"Unlike the paper, it does not drive the mass to its lower bound (M = {mass:.4g})."


def _markdown(config, result, paper_fitness, learning, learned, paper, random, verdicts) -> str:
    header = (
        "| gains | M | K | B | fitness | ISE (N²) | SD (N) | overshoot % | settling (s) "
        "| excursion after entry (N) | bang-bang share |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    rows = "\n".join(
        [
            _row("found, hybrid", result.best, learned["hybrid"]),
            _row("found, non-hybrid", result.best, learned["non-hybrid"]),
            _row("paper's, hybrid", PAPER_OPTIMUM, paper["hybrid"]),
            _row("paper's, non-hybrid", PAPER_OPTIMUM, paper["non-hybrid"]),
        ]
    )
    lp = learning["stats"]
    learning_lines = "\n".join(
        f"| {i + 1} | {p[0]:.3g} | {p[1]:.3g} | {p[2]:.4g} "
        f"| {lp['non-hybrid']['max_excursion_beyond_band_after_entry'][i]:.2f} "
        f"| {lp['hybrid']['max_excursion_beyond_band_after_entry'][i]:.2f} "
        f"| {'yes' if lp['non-hybrid']['stable'][i] else 'no'} |"
        for i, p in enumerate(learning["particles"])
    )
    rn, rh = random["non-hybrid"], random["hybrid"]
    return f"""# Reproducing the paper

*Generated by `rtforce report --out docs/` from the code and the default configuration
(`rtforce/default.toml`) set as in the paper: the spring is known (`[model] k_env_range` within
±0.1 % of `k_env`) and the law runs on under bang-bang (`[hybrid] handover = "track"`). Every number
below is recomputed on each run; docs/adaptation.md covers an unknown, changing spring.*

Paper: M. Songthai, S. Yanyong, S. Kaitwanidvilai, "Adaptive Force Control Using a Standard
Deviation-based Hybrid Approach". Plant: eq. (8) with a spring environment (k_env = {config.plant.k_env:g}),
PI position loop (Kp = {config.pi.kp:g}, Ki = {config.pi.ki:g}), impedance 1/(M s² + B s + K), PSO over
(M, K, B) with 24 particles, 20 iterations, c1 = c2 = 2.1, inertia 0.9 → 0.6, v_max = range/2.

## What the paper leaves open, and what rtforce chose

| choice | value | why |
|---|---|---|
| sample time | {1e3 * config.loop.ts:g} ms ({config.loop.rate_hz:g} Hz) | a common CAN servo rate; the plant is discretized exactly (ZOH), so the rate is a free parameter |
| timing | command from sample k applied over [k+1, k+2] | the bus's one-sample transport delay, the same in simulation, lockstep and real time |
| evaluation window | {config.reference.window:g} s | long enough for the slowest accepted particles to settle |
| reference profile | steps {list(config.reference.steps)} (t s, N) | rises and falls, and ends at 0 N so consecutive online windows start near rest |
| fitness weights | w1 = {config.fitness.w1:g}, w2 = {config.fitness.w2:g} | ISE = Σe² and SD differ by ~10³ at the paper's optimum; w2 = 1000 makes both terms count about equally |
| bang-bang magnitude V | {build_system(config).bang_bang_voltage:.3f} V ("auto") | one sample of V moves the force band/2; 12 V would move it ~8.7 N per sample and chatter across the band |
| switching surface | predicted error at k+2 must stay inside ±(band − {config.hybrid.margin:g} N) | acts before the edge: a threshold on the measured error overshoots by one sample's motion |
| voltage limit | ±{config.drive.voltage_limit:g} V | |
| anti-windup | back-calculation toward the applied command, T_t = {1e3 * config.pi.tracking_time:g} ms | the same term handles saturation and the bang-bang override, so switches are bumpless |

## The optimum

{header}
{rows}

The PSO (seed 1, {result.evaluations} evaluations, {result.rejected} of them rejected by the stability gate
and scored with the penalty, {result.wall_s:.2f} s with the gate) finds fitness
**{result.best_fitness:.1f}**, against **{paper_fitness:.1f}** for the paper's optimum under the same
configuration. {_mass_sentence(config, result.best[0])} It differs from the paper's gains because the fitness depends on choices the paper does not state (reference, window, weights, V,
sample time): the paper's (K, B) = (0.1, 9.263) is an optimum of *its* unstated configuration, not of ours.

The stability gate (docs/stability.md) certifies both: the paper's optimum with modulus margin
{verdicts[0].modulus_margin:.3f} (gain margin ≥ {verdicts[0].gain_margin:.2f}, phase margin ≥ {verdicts[0].phase_margin_deg:.1f}°), the found
optimum with {verdicts[1].modulus_margin:.3f} (≥ {verdicts[1].gain_margin:.2f}, ≥ {verdicts[1].phase_margin_deg:.1f}°).

![Fig. 5 equivalent: convergence](figures/fig5_convergence.png)

## Learning period (Fig. 3) and learned period (Fig. 4)

The learning period shows the first {LEARNING_PARTICLES} particles of the first iteration, one window each, back
to back as on the live loop (each starts where the previous one left the plant), in the order the PSO
proposed them (not chosen): the same particles with and without the hybrid layer.

![Fig. 3 equivalent](figures/fig3_learning_period.png)

| particle | M | K | B | excursion beyond band after entry, non-hybrid (N) | hybrid (N) | non-hybrid stable |
|---|---|---|---|---|---|---|
{learning_lines}

![Fig. 4 equivalent](figures/fig4_learned_period.png)

Over {RANDOM_PARTICLES} particles drawn uniformly from the PSO ranges: without the layer {rn["violating"]} leave the
band by more than 0.25 N after entering it ({rn["diverged"]} diverge); with it the largest excursion is
{rh["max_excursion"]:.3f} N ({rh["violating"]} violate).

## The paper's discrepancies, explained

- **Table 1 does not give eq. (8).** The s³ and s² coefficients of eq. (8) need L = 5.8e-3 H, not the
  printed 5.8e-9 H; the s coefficient 0.0433 is B·R + Kb, where the textbook term is B·R + Km·Kb = 0.012846.
  rtforce takes eq. (8) as the reference plant (`[plant] model = "eq8"`: L = 5.8e-3 H and an effective
  back-emf constant Ke = (0.0433 − B·R)/Km = 1.00127 V·s/rad reproduce it exactly) and offers the textbook
  motor with Table 1 as printed as `model = "table1"`.
- **Units.** The impedance maps force error (N) to the position reference of the inner loop, which is the
  motor angle (rad); the paper's kg, N/m and N·s/m are nominal.
- **Bang-bang sign.** The pseudo-code's U = −V for e_r > e_upper means e_r = measured − reference; rtforce
  uses e = reference − measured and the same action (push the force back toward the band).
- **A plain threshold switch does not hold the band** at 1 kHz: one sample of adaptive output can move the
  force by more than the distance to the edge. rtforce's layer predicts the error at the time a command
  takes effect (nominal model, the commands already in flight) and switches before the edge.
- **The optimum.** See above: the optimum depends on unstated choices; the mass at its lower bound is
  reproduced, the convergence within about ten iterations too (the history above).
"""
