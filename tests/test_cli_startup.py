"""Start-up of the commands: no library a command does not need, and a first line before the heavy ones."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300
HEAVY = ("numba", "scipy.linalg", "cvxpy", "control", "matplotlib")

# Runs main(argv) and prints, as the last line, which of HEAVY were imported by then.
IMPORTED_AFTER = """
import json, sys
from rtforce.cli.main import main
try:
    main(json.loads(sys.argv[1]))
except SystemExit:
    pass
print(json.dumps([name for name in json.loads(sys.argv[2]) if name in sys.modules]))
"""
# A warm simulate: numba only where the laws are not compiled ahead of time (rtforce compile,
# rtforce/core/aot.py); scipy.linalg not at all, since the plant's discretization is stored (and a
# tune without the gate needs no more). numba itself imports scipy, not scipy.linalg.
SIMULATING = {"loaded": [], "numba": ["numba"]}
# Stops at the first progress line and prints which of HEAVY were imported by then.
IMPORTED_AT_FIRST_LINE = """
import json, sys
from rtforce.cli import common

def first_line(command, message):
    print(json.dumps([name for name in json.loads(sys.argv[2]) if name in sys.modules]))
    raise SystemExit(0)

common.progress = first_line
from rtforce.cli.main import main
main(json.loads(sys.argv[1]))
"""


def _imported(script: str, argv: list[str], env: dict[str, str] | None = None, *, warm: bool = False) -> list:
    """Which of HEAVY ``script`` found imported; ``warm``: in a second run, after one that may
    have filled the caches (the compiled laws, the plant's discretization)."""
    if warm:
        _imported(script, argv, env)
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    done = subprocess.run(
        [sys.executable, "-c", script, json.dumps(argv), json.dumps(HEAVY)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_help_imports_no_heavy_library():
    assert _imported(IMPORTED_AFTER, ["simulate", "--help"]) == []


@pytest.mark.parametrize("laws", ["ahead of time if built", "numba"])
@pytest.mark.slow
def test_simulate_imports_no_plotting_and_no_gate(laws):
    argv = ["simulate", "--gains", "0.01,0.1,9.263", "--json", os.devnull]
    env = {"RTFORCE_AOT": "0"} if laws == "numba" else {}
    assert _imported(IMPORTED_AFTER, argv, env, warm=True) == SIMULATING[_laws_state(env)]


@pytest.mark.parametrize(
    "argv",
    [
        ["tune", "--offline", "--seed", "1"],
        ["tune", "--offline", "--no-gate"],
        ["check-gains", "--gains", "0.01,0.1,9.263"],
        ["report", "--out", "{tmp}"],
    ],
    ids=lambda argv: " ".join(argv[:2]),
)
@pytest.mark.slow
def test_a_long_command_says_what_it_does_before_any_heavy_import(argv, tmp_path):
    argv = [arg.format(tmp=tmp_path) for arg in argv]
    assert _imported(IMPORTED_AT_FIRST_LINE, argv) == []


@pytest.mark.parametrize("laws", ["ahead of time if built", "numba"])
@pytest.mark.slow
def test_tuning_without_the_gate_imports_no_cvxpy(laws):
    argv = ["tune", "--offline", "--no-gate", "--json", os.devnull]
    env = {"RTFORCE_AOT": "0"} if laws == "numba" else {}
    assert _imported(IMPORTED_AFTER, argv, env, warm=True) == SIMULATING[_laws_state(env)]


def _laws_state(env: dict[str, str]) -> str:
    """ "loaded" or "numba": how this environment's processes get the compiled laws."""
    code = "from rtforce import laws\nfrom rtforce.core import jit\nprint(jit.ahead_of_time_state())"
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**os.environ, **env},
                          capture_output=True, text=True, timeout=TIMEOUT_S, check=True)  # fmt: skip
    return done.stdout.strip()


# What run() leaves for main(): the BLAS thread variables as main() sees them.
THREADS_SEEN_BY_MAIN = """
import json, os
from rtforce.cli import main

def seen():
    print(json.dumps({name: os.environ.get(name) for name in main.BLAS_THREAD_VARIABLES}))
    return 0

main.main = seen
main.run()
"""


@pytest.mark.slow
def test_the_process_runs_one_blas_thread_unless_told_otherwise():
    env = {key: value for key, value in os.environ.items() if "NUM_THREADS" not in key}
    env = {**env, "PYTHONPATH": str(ROOT)}
    outcomes = []
    for extra in ({}, {"OPENBLAS_NUM_THREADS": "4"}):
        done = subprocess.run(
            [sys.executable, "-c", THREADS_SEEN_BY_MAIN],
            cwd=ROOT,
            env={**env, **extra},
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
            check=True,
        )
        outcomes.append(json.loads(done.stdout))
    default, told = outcomes
    assert default == {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    assert told["OPENBLAS_NUM_THREADS"] == "4"
