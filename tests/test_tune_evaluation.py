"""`rtforce tune` says how its windows were evaluated and why its fitness may differ from simulate's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtforce.cli.main import main
from rtforce.core.config import Config
from rtforce.simulate import swarm_fitness
from rtforce.system import build_system
from rtforce.tune import tune_offline


def _tune(tmp_path: Path, capsys, evaluation: str) -> tuple[dict, str]:
    config = tmp_path / f"{evaluation}.toml"
    config.write_text(f'[pso]\nparticles = 4\niterations = 2\nevaluation = "{evaluation}"\n')
    out = tmp_path / f"{evaluation}.json"
    assert main(["tune", "--offline", "--no-gate", "--config", str(config), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    return json.loads(out.read_text()), printed


def _simulated_fitness(tmp_path: Path, capsys, evaluation: str, best: dict) -> float:
    gains = f"{best['mass']!r},{best['spring']!r},{best['damper']!r}"
    out = tmp_path / "simulate.json"
    config = str(tmp_path / f"{evaluation}.toml")
    assert main(["simulate", "--gains", gains, "--config", config, "--json", str(out)]) == 0
    capsys.readouterr()
    return json.loads(out.read_text())["fitness"]


def test_chained_windows_are_named(tmp_path, capsys):
    payload, printed = _tune(tmp_path, capsys, "chained")
    assert payload["evaluation"] == "chained"
    assert "windows chained" in payload["fitness_note"]
    assert "windows chained" in printed and "[pso] evaluation = chained" in printed


def test_chained_scores_differ_from_scores_from_rest():
    """What the note says: the same particles scored from rest (as simulate) score otherwise."""
    system = build_system(Config().with_values("pso", particles=4, iterations=2, evaluation="chained"))
    result = tune_offline(system, seed=1)
    positions, chained = np.concatenate(result.positions), np.concatenate(result.fitness)
    from_rest = swarm_fitness(system, positions)
    assert chained[0] == pytest.approx(from_rest[0], rel=1e-12)  # the first window starts from rest
    assert np.any(np.abs(chained[1:] - from_rest[1:]) > 1e-6 * np.abs(from_rest[1:]))


def test_windows_from_rest_score_as_simulate_does(tmp_path, capsys):
    payload, printed = _tune(tmp_path, capsys, "from_rest")
    assert payload["evaluation"] == "from_rest"
    assert "windows from rest" in printed
    simulated = _simulated_fitness(tmp_path, capsys, "from_rest", payload["best"])
    assert simulated == pytest.approx(payload["best_fitness"], rel=1e-12)


def _run_window_after_window(config_file: Path, best: dict) -> float:
    """The second of two windows of ``best``'s own, back to back from rest, as a loop runs them."""
    from rtforce.core.config import load_config
    from rtforce.simulate import LoopState

    system = build_system(load_config(config_file))
    gains = np.array([[best["mass"], best["spring"], best["damper"]]])
    state = LoopState()
    swarm_fitness(system, gains, chained=state)
    return float(swarm_fitness(system, gains, chained=state, start_sample=system.window_samples)[0])


def test_the_repeated_fitness_is_what_a_loop_running_the_gains_scores(tmp_path, capsys):
    payload, printed = _tune(tmp_path, capsys, "chained")
    config_file = tmp_path / "chained.toml"
    assert payload["repeated_fitness"] == pytest.approx(
        _run_window_after_window(config_file, payload["best"]), rel=1e-12
    )
    best = payload["best_repeated"]
    assert best["repeated_fitness"] == pytest.approx(_run_window_after_window(config_file, best), rel=1e-12)
    assert best["repeated_fitness"] <= payload["repeated_fitness"]  # the best gains are among those re-scored
    assert best["certificate"] is None  # --no-gate
    assert "repeated fitness" in printed and "best repeated" in printed
