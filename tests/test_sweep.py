"""Tuning campaigns: one task = `rtforce tune --offline` at that stiffness and seed, on every backend."""

from __future__ import annotations

import json
import math

import pytest

from rtforce.core.config import Config
from rtforce.core.errors import UsageError
from rtforce.gain_memory import load_memory
from rtforce.sweep import (
    Environment,
    certification_cells,
    make_tasks,
    parse_environments,
    run_pool,
    write_campaign,
)

SMALL_PSO = "[pso]\nparticles = 6\niterations = 2\n"


def test_environments_parse_values_and_intervals() -> None:
    parsed = parse_environments("500, 1e3,2000-4000,1.5e3-2e3")
    assert parsed == (
        Environment(500.0, 500.0),
        Environment(1000.0, 1000.0),
        Environment(2000.0, 4000.0),
        Environment(1500.0, 2000.0),
    )
    assert parsed[2].k_env == pytest.approx(math.sqrt(2000.0 * 4000.0))


@pytest.mark.parametrize("text", ["", "x", "500,500", "-5", "4000-2000", "inf", "1-2-3"])
def test_bad_environment_lists_are_usage_errors(text: str) -> None:
    with pytest.raises(UsageError, match="--k-env"):
        parse_environments(text)


def test_cells_split_the_envelope_at_geometric_middles() -> None:
    environments = parse_environments("250,1000,4000,300-600")
    cells = certification_cells(environments, (200.0, 5000.0))
    assert cells[0] == pytest.approx((200.0, 500.0))  # 250/2 clipped to the envelope
    assert cells[1] == pytest.approx((500.0, 2000.0))
    assert cells[2] == pytest.approx((2000.0, 5000.0))  # 8000 clipped
    assert cells[3] == (300.0, 600.0)
    assert certification_cells(parse_environments("1000"), (200.0, 5000.0)) == [None]
    assert certification_cells(parse_environments("100,1000"), (200.0, 5000.0))[0] is None  # outside


def test_an_interval_outside_the_envelope_is_refused() -> None:
    with pytest.raises(UsageError, match="envelope"):
        make_tasks(Config(), parse_environments("100-300"), [1])


def _tune_cli(tmp_path, k_env: float, seed: int) -> dict:
    from rtforce.cli.main import main

    config = tmp_path / f"k{k_env:g}.toml"
    config.write_text(f"[plant]\nk_env = {k_env!r}\n\n[model]\nk_env = {k_env!r}\n\n" + SMALL_PSO)
    out = tmp_path / f"tune-{k_env:g}-{seed}.json"
    assert main(["tune", "--offline", "--seed", str(seed), "--config", str(config), "--json", str(out)]) == 0
    return json.loads(out.read_text())


def _assert_rows_match_tune(rows, tmp_path) -> None:
    for row in rows:
        tuned = _tune_cli(tmp_path, row["k_env"], row["seed"])
        assert (row["mass"], row["spring"], row["damper"]) == tuple(tuned["best"].values())
        assert row["fitness"] == tuned["best_fitness"]
        assert row["certified"] and tuned["certificate"]["accepted"]


def _small_config(tmp_path) -> Config:
    from rtforce.core.config import load_config

    path = tmp_path / "small.toml"
    path.write_text(SMALL_PSO)
    return load_config(path)


@pytest.mark.slow
def test_the_pool_gives_what_tune_offline_gives(tmp_path) -> None:
    """Two tasks on a pool of two spawned processes, each equal to `rtforce tune --offline`."""
    tasks = make_tasks(_small_config(tmp_path), parse_environments("700,1500"), [3])
    seen = []
    rows = run_pool(tasks, workers=2, progress=lambda done, total: seen.append((done, total)))
    assert [row["index"] for row in rows] == [0, 1] and seen[-1] == (2, 2)
    _assert_rows_match_tune(rows, tmp_path)
    assert rows[0]["certified_k_hi"] == pytest.approx(math.sqrt(700.0 * 1500.0))  # the cells meet


def test_campaign_files(tmp_path) -> None:
    rows = [
        _row(0, 500.0, 1, 10.0, (353.0, 707.0)),
        _row(1, 500.0, 2, 9.0, (353.0, 707.0)),
        _row(2, 1000.0, 1, 8.0, (1000.0, 1000.0)),
        _row(3, 2000.0, 1, math.inf, None),
    ]
    paths = write_campaign(rows, Config(), tmp_path / "out", {"seeds": 2})
    assert all(path.stat().st_size > 0 for path in paths.values())
    table = paths["csv"].read_text().splitlines()
    assert table[0].startswith("k_env,k_lo,k_hi,seed,mass,spring,damper,fitness,certified")
    assert len(table) == 1 + len(rows)
    memory = load_memory(paths["gain_memory"])  # the file the supervisor and the gateway read
    # the lower fitness of the two seeds; a row certified at its stiffness only covers no interval
    assert [(e.k_lo, e.k_hi, e.fitness, e.source) for e in memory.entries] == [
        (353.0, 707.0, 9.0, "rtforce sweep, seed 2")
    ]
    assert memory.recall(500.0).gains == (2.0, 2.0, 30.0)
    assert json.loads(paths["json"].read_text())["rows"][3]["fitness"] is None


def _certificate(interval: tuple[float, float]) -> dict:
    kind = "interval" if interval[0] < interval[1] else "point"
    return {"kind": kind, "accepted": True, "status": "certified", "k_lo": interval[0], "k_hi": interval[1],
            "gamma": 2.0, "p_digest": "ab" * 32}  # fmt: skip


def _row(index, k_env, seed, fitness, certified):
    lo, hi = certified or (None, None)
    return {
        "index": index, "k_env": k_env, "k_lo": k_env, "k_hi": k_env, "seed": seed,
        "mass": 1.0 + index, "spring": 2.0, "damper": 30.0, "fitness": fitness,
        "certified": certified is not None, "certified_k_lo": lo, "certified_k_hi": hi,
        "certificate": _certificate(certified) if certified else None,
        "rejected": 0, "wall_s": 0.1, "worker": "test",
    }  # fmt: skip


@pytest.mark.slow
def test_ray_local_gives_what_tune_offline_gives(tmp_path) -> None:
    pytest.importorskip("ray")
    from rtforce.sweep import run_ray

    tasks = make_tasks(_small_config(tmp_path), parse_environments("700,1500"), [3])
    rows = run_ray(tasks, "auto", workers=2)
    assert [row["index"] for row in rows] == [0, 1]
    _assert_rows_match_tune(rows, tmp_path)


@pytest.mark.slow
def test_cli_sweep_writes_the_campaign(tmp_path) -> None:
    from rtforce.cli.main import main

    config = tmp_path / "small.toml"
    config.write_text(SMALL_PSO)
    out = tmp_path / "campaign"
    argv = ["sweep", "--k-env", "600,1200", "--seeds", "1", "--workers", "2", "--config", str(config)]
    assert main([*argv, "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"sweep.csv", "sweep.json", "gain_memory.json", "sweep.png"}


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--k-env", "abc"], "--k-env"),
    ],
)
def test_cli_sweep_bad_input(tmp_path, capsys, extra, message) -> None:
    from rtforce.cli.main import main

    argv = ["sweep", "--k-env", "1000", "--out", str(tmp_path / "out"), *extra]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
