"""The jitted functions compiled ahead of time (rtforce.core.aot): matched calls, numba for the rest.

The unit tests check the argument matching (numba.pycc's functions check nothing themselves) with
stand-in compiled functions. The slow ones build the real module into a fresh cache with
``rtforce compile`` and run the commands from it, in processes of their own.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtforce.core import aot

REPO = Path(__file__).resolve().parents[1]
F8_C1 = ["array", "float64", 1, "C", False]
F8 = ["scalar", "float64"]


class _Switch:
    """Stands in for rtforce.core.jit's switch to numba: gives the function a dispatcher."""

    def __init__(self) -> None:
        self.reasons: list[str] = []
        self.function: aot.AheadOfTimeFunction | None = None

    def __call__(self, why: str) -> None:
        self.reasons.append(why)
        assert self.function is not None
        self.function.dispatcher = lambda *args, **kwargs: ("numba", args, kwargs)


def _function(*variants: tuple[list, object]) -> tuple[aot.AheadOfTimeFunction, _Switch]:
    def py_func(state, value):  # pragma: no cover - only its name and signature are used
        return None

    switch = _Switch()
    function = aot.AheadOfTimeFunction(py_func, list(variants), switch)
    switch.function = function
    return function, switch


def test_a_call_that_matches_a_built_signature_runs_it_without_numba() -> None:
    function, switch = _function(([F8_C1, F8], lambda state, value: ("built", value)))
    assert function(np.zeros(3), 1.5) == ("built", 1.5)
    assert function(np.zeros(3), np.float64(2.0)) == ("built", 2.0)
    assert switch.reasons == []


@pytest.mark.parametrize(
    ("args", "why"),
    [
        ((np.zeros(3, dtype=np.float32), 1.0), "float32[1d C]"),  # would be reinterpreted, or crash
        ((np.zeros(3, dtype=np.int64), 1.0), "int64[1d C]"),
        ((np.zeros(6)[::2], 1.0), "float64[1d A]"),  # not contiguous: the built code assumes it
        ((np.zeros((3, 1)), 1.0), "float64[2d C]"),
        ((np.zeros(3), 1), "int"),  # numba types a python int as int64, not float64
        ((np.zeros(3), True), "bool"),
        (([0.0, 0.0], 1.0), "list"),
        ((np.zeros(3),), "(float64[1d C])"),
    ],
)
def test_a_call_that_matches_no_built_signature_goes_to_numba_and_says_why(args, why) -> None:
    function, switch = _function(([F8_C1, F8], lambda state, value: ("built", value)))
    assert function(*args)[0] == "numba"
    assert len(switch.reasons) == 1 and why in switch.reasons[0] and "py_func" in switch.reasons[0]


def test_a_read_only_array_and_keywords_go_to_numba() -> None:
    function, switch = _function(([F8_C1, F8], lambda state, value: ("built", value)))
    frozen = np.zeros(3)
    frozen.flags.writeable = False
    assert function(frozen, 1.0)[0] == "numba"
    assert function(np.zeros(3), value=1.0)[2] == {"value": 1.0}
    assert len(switch.reasons) == 1  # the switch is made once


def test_the_first_matching_signature_is_run() -> None:
    function, _ = _function(
        ([["array", "int8", 2, "C", False], F8], lambda state, value: "int8"),
        ([["array", "float64", 2, "A", False], F8], lambda state, value: "any layout"),
    )
    assert function(np.zeros((2, 2), dtype=np.int8), 0.0) == "int8"
    assert function(np.zeros((4, 4))[::2, ::2], 0.0) == "any layout"
    assert function(np.zeros((2, 2), order="F"), 0.0) == "any layout"


def test_a_missing_or_foreign_module_is_not_loaded(tmp_path: Path) -> None:
    assert aot.load(tmp_path) is None
    module_file, manifest_file = aot.module_files(tmp_path)
    manifest_file.write_text(json.dumps({"format": 1, "functions": {}}))
    assert aot.load(tmp_path) is None  # the manifest without its module
    module_file.write_bytes(b"not an extension module")
    assert aot.load(tmp_path) is None
    manifest_file.write_text("{")
    assert aot.load(tmp_path) is None


# --- the real module, built by `rtforce compile` into a fresh cache --------------------------------

_RUN_FROM_THE_MODULE = """
import sys
import numpy as np
from rtforce.core import jit
from rtforce.control_loop import ControlLoop
from rtforce.core.config import load_config
from rtforce.core.drive import compile_now
from rtforce.simulate import simulate_swarm
from rtforce.system import build_system

system = build_system(load_config(None))
traces = simulate_swarm(system, np.array([[0.01, 0.1, 9.263]]))
ControlLoop(system, (0.01, 0.1, 9.263)).warm_up()  # the live loop's laws
compile_now()  # the plant emulator's drive and plant step
np.save(sys.argv[1], np.vstack([traces.force, traces.command, traces.mode.astype(float), traces.k_estimate]))
print(jit.ahead_of_time_state(), jit.numba_switch_reason, "numba" in sys.modules)
"""


@pytest.fixture(scope="module")
def built_cache(compiled_cache) -> dict[str, str]:
    """The environment of a cache that ``rtforce compile`` built (tests/conftest.py)."""
    assert "built ahead of time" in compiled_cache.first.stdout, compiled_cache.first.stdout
    return compiled_cache.env


def _python(code: str, env: dict[str, str], *args: str) -> str:
    done = subprocess.run(
        [sys.executable, "-c", code, *args], env=env, cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


@pytest.mark.slow
def test_the_simulator_runs_from_the_module_without_numba_and_equals_numba_bit_for_bit(
    built_cache: dict[str, str], tmp_path: Path
) -> None:
    from_module, from_numba = tmp_path / "aot.npy", tmp_path / "numba.npy"
    assert _python(_RUN_FROM_THE_MODULE, built_cache, str(from_module)) == "loaded None False"
    no_module = {**built_cache, "RTFORCE_AOT": "0"}
    assert _python(_RUN_FROM_THE_MODULE, no_module, str(from_numba)) == "numba None True"
    assert np.array_equal(np.load(from_module), np.load(from_numba), equal_nan=True)


@pytest.mark.slow
def test_tune_runs_from_the_module_without_numba(built_cache: dict[str, str]) -> None:
    """(tests/test_compile.py checks what a second ``rtforce compile`` reports.)"""
    tune = """
import sys
from rtforce.cli.main import main
from rtforce.core import jit

sys.argv = ["rtforce", "tune", "--offline", "--seed", "1"]
main()
print(jit.ahead_of_time_state(), "numba" in sys.modules, file=sys.stderr)
"""
    done = subprocess.run(
        [sys.executable, "-c", tune], env=built_cache, cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip().endswith("loaded False"), done.stderr
    assert "best M=" in done.stdout


@pytest.mark.slow
def test_a_call_the_module_lacks_switches_the_process_to_numba_which_still_compiles_callers(
    built_cache: dict[str, str], tmp_path: Path
) -> None:
    code = """
import sys
import numpy as np
from rtforce.core import jit
from rtforce.core.drive import quantize
from rtforce.core.config import load_config
from rtforce.simulate import simulate_swarm
from rtforce.system import build_system

assert quantize(np.float32(1.26), np.float32(0.5)) == 1.5   # float32: not built
# its callers now compile with numba, which needs the dispatchers in the modules' globals
traces = simulate_swarm(build_system(load_config(None)), np.array([[0.01, 0.1, 9.263]]))
np.save(sys.argv[1], np.vstack([traces.force, traces.command, traces.mode.astype(float), traces.k_estimate]))
print(jit.ahead_of_time_state(), "numba" in sys.modules, jit.numba_switch_reason)
"""
    switched, from_module = tmp_path / "switched.npy", tmp_path / "aot.npy"
    state, imported, why = _python(code, built_cache, str(switched)).split(" ", 2)
    assert (state, imported) == ("numba", "True")
    assert why == "rtforce.core.drive.quantize(float32, float32)"
    _python(_RUN_FROM_THE_MODULE, built_cache, str(from_module))
    assert np.array_equal(np.load(switched), np.load(from_module), equal_nan=True)
