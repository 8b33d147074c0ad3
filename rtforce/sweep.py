"""Tuning campaigns: ``rtforce tune --offline`` over a grid of environments x seeds.

One task is one (environment, seed): the same PSO, swarm screen and certificate as
``rtforce tune --offline`` with ``[plant] k_env`` (and ``[model] k_env`` where the configuration
has that section) set to the environment's stiffness, so a task's gains and fitness are the ones
that command prints, on every backend. After tuning, a task certifies its gains over its
environment's stiffness interval (:func:`certification_cells`), which the gain memory records.

Backends: a local process pool (:func:`run_pool`, default: every core) or a Ray cluster
(:func:`run_ray`). A task's input is its configuration, stiffness interval and seed (about 3 kB
pickled); its output one row (under 1 kB): see docs/performance.md for the cost per task.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
import os
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtforce.core.config import Config
from rtforce.core.errors import UsageError
from rtforce.gain_memory import GainMemory, MemoryEntry, save_memory

__all__ = [
    "Environment",
    "Task",
    "certification_cells",
    "environment_config",
    "gain_memory",
    "local_ray_options",
    "make_tasks",
    "parse_environments",
    "run_pool",
    "run_ray",
    "run_task",
    "write_campaign",
]


Progress = Callable[[int, int], None]

_NUMBER = r"\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?"
_INTERVAL = re.compile(rf"^\s*({_NUMBER})\s*-\s*({_NUMBER})\s*$")


@dataclass(frozen=True)
class Environment:
    """A stiffness value (``k_lo == k_hi``) or interval [k_lo, k_hi] (N/rad)."""

    k_lo: float
    k_hi: float

    @property
    def is_interval(self) -> bool:
        return self.k_hi > self.k_lo

    @property
    def k_env(self) -> float:
        """The stiffness the PSO tunes at (N/rad): the value, or the interval's geometric middle."""
        return self.k_lo if not self.is_interval else math.sqrt(self.k_lo * self.k_hi)

    @property
    def label(self) -> str:
        return f"{self.k_lo:g}-{self.k_hi:g}" if self.is_interval else f"{self.k_lo:g}"


def parse_environments(text: str, option: str = "--k-env") -> tuple[Environment, ...]:
    """'500,1000,2000-4000' -> environments (values and LO-HI intervals, N/rad), or UsageError."""
    environments = []
    for part in text.split(","):
        match = _INTERVAL.match(part)
        try:
            lo, hi = (float(match[1]), float(match[2])) if match else (float(part),) * 2
        except ValueError:
            raise UsageError(
                f"{option}: expected stiffness values or LO-HI intervals, got {part!r}"
            ) from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo > 0):
            raise UsageError(f"{option}: stiffness must be finite and > 0, got {part!r}")
        if hi < lo:
            raise UsageError(f"{option}: interval {part.strip()!r} has LO > HI")
        environments.append(Environment(lo, hi))
    if len(set(environments)) != len(environments):
        raise UsageError(f"{option}: an environment is listed twice in {text!r}")
    return tuple(environments)


def certification_cells(
    environments: Sequence[Environment], envelope: tuple[float, float]
) -> list[tuple[float, float] | None]:
    """For each environment, the stiffness interval its gains are certified over (N/rad).

    An interval is its own cell. The values split the envelope at the geometric middles between
    neighbours (the first and last cells end as far beyond their value as the nearest middle lies
    on the other side), clipped to ``envelope``; a lone value, a value outside the envelope, or
    one whose cell is empty after the clip, gets None: certified at that stiffness only.
    """
    values = sorted({e.k_lo for e in environments if not e.is_interval})
    edges = {}
    for i, k in enumerate(values):
        if not envelope[0] <= k <= envelope[1]:
            edges[k] = None  # outside the envelope: no interval certificate, the value alone
            continue
        below = math.sqrt(values[i - 1] * k) if i > 0 else None
        above = math.sqrt(k * values[i + 1]) if i + 1 < len(values) else None
        below = below if below is not None else (k * k / above if above is not None else None)
        above = above if above is not None else (k * k / below if below is not None else None)
        if below is None:
            edges[k] = None
            continue
        lo, hi = max(below, envelope[0]), min(above, envelope[1])
        edges[k] = (lo, hi) if lo < hi else None
    return [(e.k_lo, e.k_hi) if e.is_interval else edges[e.k_lo] for e in environments]


@dataclass(frozen=True)
class Task:
    """One campaign task: tune ``config`` at ``environment`` with ``seed``, certify over ``cell``."""

    index: int
    config: Config
    environment: Environment
    seed: int
    cell: tuple[float, float] | None


def make_tasks(config: Config, environments: Sequence[Environment], seeds: Iterable[int]) -> list[Task]:
    """Every (environment, seed), environments outermost; UsageError for an interval outside the
    envelope (``[model] k_env_range``)."""
    from rtforce.stability.interval_gate import check_interval_bounds, k_env_envelope

    envelope = k_env_envelope(config)
    for environment in environments:
        if environment.is_interval:
            try:
                check_interval_bounds(environment.k_lo, environment.k_hi, envelope)
            except UsageError as err:
                raise UsageError(f"--k-env: {err}") from None
    cells = certification_cells(environments, envelope)
    seeds = list(seeds)
    return [
        Task(len(seeds) * i + j, config, environment, seed, cell)
        for i, (environment, cell) in enumerate(zip(environments, cells, strict=True))
        for j, seed in enumerate(seeds)
    ]


def environment_config(config: Config, k_env: float) -> Config:
    """``config`` with the environment's stiffness: ``[plant] k_env``, and ``[model] k_env`` if the
    configuration has a ``[model]`` section with that key."""
    config = config.with_values("plant", k_env=k_env)
    model = getattr(config, "model", None)
    if model is not None and hasattr(model, "k_env"):
        config = config.with_values("model", k_env=k_env)
    return config


def run_task(task: Task) -> dict[str, Any]:
    """Tune and certify one task (as ``rtforce tune --offline``); one row of the campaign table."""
    from rtforce.stability.screen import CertifiedGate
    from rtforce.system import build_system
    from rtforce.tune import tune_offline

    start = time.perf_counter()
    environment = task.environment
    config = environment_config(task.config, environment.k_env)
    gate = CertifiedGate(config)
    result = tune_offline(build_system(config), seed=task.seed, screen=gate.screen, certify=gate.certify)
    mass, spring, damper = result.best
    row: dict[str, Any] = {
        "index": task.index,
        "k_env": environment.k_env,
        "k_lo": environment.k_lo,
        "k_hi": environment.k_hi,
        "seed": task.seed,
        "mass": mass,
        "spring": spring,
        "damper": damper,
        "fitness": result.best_fitness,
        "certified": result.certificate is not None,
        "certified_k_lo": None,
        "certified_k_hi": None,
        "certificate": None,
        "rejected": result.rejected,
        "certificates_solved": 0,
        "wall_s": 0.0,
        "worker": f"{os.uname().nodename}:{os.getpid()}",
    }
    if result.certificate is not None:
        row["certified_k_lo"] = row["certified_k_hi"] = environment.k_env
        row["certificate"] = _point_certificate(result.certificate)
        if task.cell is not None:
            verdict = gate.certify_interval(result.best, *task.cell)
            if verdict.accepted:
                row["certified_k_lo"], row["certified_k_hi"] = task.cell
                row["certificate"] = _interval_certificate(verdict)
    row["certificates_solved"] = gate.solved
    row["wall_s"] = time.perf_counter() - start
    return row


def _point_certificate(verdict: dict) -> dict:
    return {
        "kind": "point",
        "k_env": verdict["k_env"],
        "gamma": verdict["gamma"],
        "modulus_margin": verdict["modulus_margin"],
        "spectral_radius": verdict["spectral_radius"],
        "rho": verdict["rho"],
        "solver": verdict["solver"],
        "reason": verdict["reason"],
    }


def _interval_certificate(verdict) -> dict:
    return {
        "kind": "interval",
        "accepted": verdict.accepted,
        "status": verdict.status,
        "k_lo": verdict.k_lo,
        "k_hi": verdict.k_hi,
        "gamma": verdict.gamma,
        "modulus_margin": verdict.modulus_margin,
        "spectral_radius": verdict.spectral_radius,
        "rho": verdict.rho,
        "solver": verdict.solver,
        "pieces": [list(piece) for piece in verdict.pieces],
        "p_digest": verdict.p_digest,
        "reason": verdict.reason,
    }


def run_pool(tasks: Sequence[Task], workers: int, progress: Progress | None = None) -> list[dict]:
    """Every task on a local pool of ``workers`` processes (spawned: no state shared with the
    caller); rows in task order."""
    from rtforce.stability.screen_parallel import single_threaded_children

    rows = []
    context = multiprocessing.get_context("spawn")
    with single_threaded_children():
        pool = context.Pool(processes=min(workers, len(tasks)) or 1)
    with pool:
        for row in pool.imap_unordered(run_task, tasks):
            rows.append(row)
            if progress is not None:
                progress(len(rows), len(tasks))
    return sorted(rows, key=lambda row: row["index"])


def local_ray_options(workers: int | None) -> dict[str, Any]:
    """``ray.init`` options of a local Ray cluster of ``workers`` CPUs (None: all) started by this
    process: no dashboard, and its workers import the same rtforce as this process."""
    options: dict[str, Any] = {"include_dashboard": False, "num_cpus": workers}
    if os.environ.get("PYTHONPATH"):
        options["runtime_env"] = {"env_vars": {"PYTHONPATH": os.environ["PYTHONPATH"]}}
    return options


def run_ray(
    tasks: Sequence[Task], address: str, workers: int | None = None, progress: Progress | None = None
) -> list[dict]:
    """Every task on a Ray cluster at ``address`` ('auto': start a local one with ``workers``
    CPUs, default all); rows in task order. Each node needs rtforce importable (installed, or on
    PYTHONPATH)."""
    try:
        import ray
    except ModuleNotFoundError:
        raise UsageError("--ray: Ray is not installed (pip install 'rtforce[ray]')") from None
    import logging

    options: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address == "auto":
        options |= local_ray_options(workers)
    else:
        options["address"] = address
    started = not ray.is_initialized()
    if started:
        ray.init(**options)
    try:
        remote = ray.remote(num_cpus=1)(run_task)
        pending = [remote.remote(task) for task in tasks]
        rows = []
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            rows.extend(ray.get(done))
            if progress is not None:
                progress(len(rows), len(tasks))
    finally:
        if started:
            ray.shutdown()
    return sorted(rows, key=lambda row: row["index"])


def gain_memory(rows: Sequence[dict]) -> GainMemory:
    """Per stiffness interval, the best gains of the campaign certified over all of it.

    The memory the adaptive supervisor and the gateway read (rtforce.gain_memory, format in
    docs/adaptation.md): one entry per certified interval, the lowest-fitness seed's row. A row
    certified at its stiffness only covers no interval and is not remembered.
    """
    best: dict[tuple[float, float], dict] = {}
    for row in rows:
        certificate = row["certificate"]
        if not certificate or certificate.get("kind") != "interval":
            continue
        key = (row["certified_k_lo"], row["certified_k_hi"])
        incumbent = best.get(key)
        if incumbent is None or row["fitness"] < incumbent["fitness"]:
            best[key] = row
    memory = GainMemory()
    for (k_lo, k_hi), row in sorted(best.items()):
        entry = MemoryEntry(
            k_lo, k_hi, row["k_env"], (row["mass"], row["spring"], row["damper"]), row["fitness"],
            row["certificate"], source=f"rtforce sweep, seed {row['seed']}",
        )  # fmt: skip
        memory.remember(entry)
    return memory


TABLE_COLUMNS = (
    "k_env", "k_lo", "k_hi", "seed", "mass", "spring", "damper", "fitness",
    "certified", "certified_k_lo", "certified_k_hi", "gamma", "rejected", "wall_s", "worker",
)  # fmt: skip


def write_campaign(rows: Sequence[dict], config: Config, out: Path, meta: dict[str, Any]) -> dict[str, Path]:
    """sweep.csv, sweep.json, gain_memory.json and sweep.png in ``out``; their paths by kind."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "csv": out / "sweep.csv",
        "json": out / "sweep.json",
        "gain_memory": out / "gain_memory.json",
        "figure": out / "sweep.png",
    }
    with paths["csv"].open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=TABLE_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            gamma = row["certificate"]["gamma"] if row["certificate"] else None
            writer.writerow(
                {key: _cell(row.get(key, gamma if key == "gamma" else None)) for key in TABLE_COLUMNS}
            )
    _write_json(paths["json"], meta | {"rows": list(rows)})
    save_memory(gain_memory(rows), paths["gain_memory"])
    plot_campaign(rows, paths["figure"])
    return paths


def _cell(value: object) -> object:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return value


def _write_json(path: Path, payload: dict) -> None:
    path.write_text(json.dumps(_strict(payload), indent=2, allow_nan=False) + "\n", encoding="utf-8")


def _strict(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(item) for item in value]
    return value


def plot_campaign(rows: Sequence[dict], path: Path) -> None:
    """Optimum M, K, B and fitness against the stiffness (log axes), every seed a dot, the best
    seed per environment a line; the certified interval of each row as a horizontal bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("mass", "M (kg)"), ("spring", "K (N/m)"), ("damper", "B (N s/m)"), ("fitness", "fitness"))
    figure, axes = plt.subplots(len(panels), 1, figsize=(7.0, 9.0), sharex=True)
    best: dict[float, dict] = {}
    for row in rows:
        if row["certified"] and (row["k_env"] not in best or row["fitness"] < best[row["k_env"]]["fitness"]):
            best[row["k_env"]] = row
    for axis, (key, label) in zip(axes, panels, strict=True):
        for row in rows:
            value = row[key]
            if not math.isfinite(value):
                continue
            color = "tab:blue" if row["certified"] else "tab:red"
            axis.plot(row["k_env"], value, "o", color=color, alpha=0.5, markersize=4)
            if row["certified"] and row["certified_k_hi"] > row["certified_k_lo"]:
                axis.hlines(value, row["certified_k_lo"], row["certified_k_hi"], color=color, alpha=0.35)
        ks = sorted(best)
        axis.plot(ks, [best[k][key] for k in ks], "-", color="black", linewidth=1.0, label="best seed")
        axis.set_ylabel(label)
        axis.set_xscale("log")
        if key != "fitness" and all(best[k][key] > 0 for k in ks):
            axis.set_yscale("log")
        axis.grid(True, which="both", alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title("Tuned gains per environment (dots: seeds; bars: certified k_env interval)")
    axes[-1].set_xlabel("environment stiffness k_env (N/rad)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
