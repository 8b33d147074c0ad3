"""The offline tune reaches the paper's optimum (or better) under the same configuration."""

import numpy as np
import pytest

from rtforce.core.config import Config
from rtforce.simulate import LoopState, swarm_fitness
from rtforce.system import build_system
from rtforce.tune import tune_offline

PAPER_OPTIMUM = (0.01, 0.1, 9.263)
FROM_REST_TOLERANCE = 1.15  # the chained optimum, evaluated from rest, against the paper's from rest


@pytest.mark.slow
def test_seed_1_is_no_worse_than_the_papers_optimum():
    """As `rtforce tune --offline` runs it: chained windows, particles screened by the gate."""
    from rtforce.stability import make_gate_screen

    system = build_system(Config())
    paper = _after_the_papers_window(system, PAPER_OPTIMUM)
    result = tune_offline(system, seed=1, screen=make_gate_screen(system.config))
    assert result.evaluations == 24 * 20
    assert len(result.history) == 20
    assert np.all(np.diff(result.history) <= 0)
    assert result.best_fitness <= paper
    # from rest (the first window starts before any stiffness data, the layer at the envelope's
    # stiffest spring) the found gains stay close to the paper's
    from_rest = float(swarm_fitness(system, np.array([result.best]))[0])
    assert from_rest <= FROM_REST_TOLERANCE * float(swarm_fitness(system, np.array([PAPER_OPTIMUM]))[0])


def _after_the_papers_window(system, gains) -> float:
    """Fitness of ``gains`` in the window after one of the paper's optimum, as the chain runs it."""
    state = LoopState()
    swarm_fitness(system, np.array([PAPER_OPTIMUM]), chained=state)
    return float(
        swarm_fitness(system, np.array([gains]), chained=state, start_sample=system.window_samples)[0]
    )


def test_from_rest_evaluation_reproduces_the_best_exactly():
    system = build_system(Config().with_values("pso", evaluation="from_rest", iterations=3))
    result = tune_offline(system, seed=1)
    assert float(swarm_fitness(system, np.array([result.best]))[0]) == result.best_fitness


def test_a_screen_rejects_particles_with_the_penalty():
    system = build_system(Config().with_values("pso", iterations=2))
    result = tune_offline(system, seed=0, screen=lambda positions: positions[:, 2] < 350.0)
    rejected = np.concatenate(result.positions)[:, 2] >= 350.0
    assert result.rejected == int(rejected.sum()) > 0
    assert np.all(np.concatenate(result.fitness)[rejected] == system.config.fitness.penalty)


@pytest.mark.slow
def test_cli_tune_offline_seed_1_with_the_gate_beats_the_papers_optimum(tmp_path):
    """The issue's contract: `rtforce tune --offline --seed 1` (gate on), 24 x 20, JSON keys."""
    import json

    from rtforce.cli.main import main

    out = tmp_path / "tune.json"
    assert main(["tune", "--offline", "--seed", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result) >= {"best", "best_fitness", "history", "evaluations", "wall_s"}
    assert result["evaluations"] == 480 and len(result["history"]) == 20
    assert all(b <= a for a, b in zip(result["history"], result["history"][1:], strict=False))
    paper = _after_the_papers_window(build_system(Config()), PAPER_OPTIMUM)
    assert result["best_fitness"] <= paper
    best = result["best"]
    assert set(best) == {"mass", "spring", "damper"}
