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


def _imported(script: str, argv: list[str]) -> list[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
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


@pytest.mark.slow
def test_simulate_imports_no_plotting_and_no_gate():
    argv = ["simulate", "--gains", "0.01,0.1,9.263", "--json", os.devnull]
    assert _imported(IMPORTED_AFTER, argv) == ["numba", "scipy.linalg"]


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


@pytest.mark.slow
def test_tuning_without_the_gate_imports_no_cvxpy():
    argv = ["tune", "--offline", "--no-gate", "--json", os.devnull]
    assert _imported(IMPORTED_AFTER, argv) == ["numba", "scipy.linalg"]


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
