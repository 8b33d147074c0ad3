"""``rtforce compile``: every jitted function compiled ahead of time, so a first command only loads."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import rtforce.core.jit as jit
from rtforce.cli.cmd_compile import jitted_functions
from rtforce.cli.main import main
from tests.hil_support import rtforce

ROOT = Path(__file__).resolve().parents[1]
COUNT = re.compile(r"(\d+) of (\d+) functions have code in the cache")


def _njit_decorators() -> int:
    """``@njit`` lines in the source of the jitted modules: what jitted_functions must find."""
    total = 0
    for name in jit.JITTED_MODULES:
        source = jit.module_origin(name).read_text()
        total += len(re.findall(r"^@njit\b", source, re.MULTILINE))
    return total


def test_jitted_functions_finds_every_njit_of_the_jitted_modules():
    found = jitted_functions()
    assert len(found) == _njit_decorators() > 20
    assert "rtforce.laws.controller_step" in found


def test_compile_refuses_when_the_cache_is_off(monkeypatch, capsys):
    monkeypatch.setenv(jit.CACHE_ENV, "0")
    assert main(["compile"]) == 2
    assert "the compile cache is off" in capsys.readouterr().err


@pytest.mark.slow
def test_compile_into_an_empty_cache_leaves_a_tune_nothing_to_compile(compiled_cache, tmp_path):
    env, done = compiled_cache
    assert "compiling the control laws into" in done.stderr
    compiled, total = map(int, COUNT.search(done.stdout).groups())
    assert compiled == total == _njit_decorators()
    assert "not called" not in done.stdout
    assert "built ahead of time" in done.stdout

    again = rtforce("compile", env=env)
    assert again.returncode == 0, again.stderr
    assert f"{total} of {total} functions (" in again.stdout and "compiled ahead of time" in again.stdout

    no_module = rtforce("compile", env={**env, jit.AOT_ENV: "0"})
    assert no_module.returncode == 0, no_module.stderr
    assert "loading them to check" in no_module.stderr
    assert COUNT.search(no_module.stdout).groups() == (str(total), str(total))
    assert "nothing built ahead of time" in no_module.stdout

    pso = tmp_path / "pso.toml"
    pso.write_text("[pso]\nparticles = 4\niterations = 2\n")
    tune = rtforce("tune", "--offline", "--seed", "1", "--no-gate", "--config", str(pso), env=env)
    assert tune.returncode == 0, tune.stderr
    assert "loading the compiled control laws" in tune.stderr
    assert "compiling" not in tune.stderr
