"""The ``rtforce`` process's end: the code, the buffered output and the exit handlers survive the
exit without the interpreter's teardown, and a command that raised ends the usual way."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# A command with a parser that sets exits_without_teardown, run through rtforce.cli.main.run.
COMMAND = """
import argparse, atexit, sys
from pathlib import Path
from rtforce.cli import main as cli

marker, outcome = Path(sys.argv[1]), sys.argv[2]

def handler(args):
    atexit.register(lambda: marker.write_text("exit handler ran"))
    sys.stdout.write("x" * 100_000)  # left in the buffer
    if outcome == "raise":
        raise RuntimeError("the command failed")
    return int(outcome)

def build():
    parser = argparse.ArgumentParser()
    parser.set_defaults(handler=handler, exits_without_teardown=True, command="test")
    return parser

cli._build_parser = build
sys.argv = sys.argv[:1]
cli.run()
"""


def _run(tmp_path: Path, outcome: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", COMMAND, str(tmp_path / "marker"), outcome],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_a_command_that_skips_the_teardown_keeps_its_code_output_and_exit_handlers(tmp_path):
    done = _run(tmp_path, "3")
    assert done.returncode == 3, done.stderr
    assert done.stdout == "x" * 100_000
    assert (tmp_path / "marker").read_text() == "exit handler ran"


def test_a_command_that_raised_ends_the_usual_way(tmp_path):
    done = _run(tmp_path, "raise")
    assert done.returncode == 1
    assert "RuntimeError: the command failed" in done.stderr
    assert done.stdout == "x" * 100_000
    assert (tmp_path / "marker").read_text() == "exit handler ran"
