"""The compile cache: keyed on the source of every jitted module, shared by processes, never fatal."""

from __future__ import annotations

import ast
import inspect
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numba
import pytest
from numba.core.caching import IndexDataCacheFile

import rtforce.core.jit as jit
from rtforce.core.aot import AheadOfTimeFunction

PROJECT_PACKAGES = ("rtforce", "firmware_model", "bus")
ROOT = Path(jit.__file__).resolve().parents[len(jit.__name__.split(".")) - 1]
TIMEOUT_S = 300

# Prints the probe caller's value and how many of its signatures came from the cache.
PROBE = """
import importlib, json, sys
caller = importlib.import_module(sys.argv[1]).caller
print(json.dumps({"value": caller(1.0), "hits": sum(caller.stats.cache_hits.values())}))
"""
HELPER = """
{imports}

@{decorator}
def helper(x):
    return x + {offset}
"""
CALLER = """
{imports}
from rtforce.{helper_module} import helper

@{decorator}
def caller(x):
    return 2.0 * helper(x)
"""
OURS = {"imports": f"from {jit.__name__} import njit", "decorator": "njit"}
NUMBAS = {"imports": "import numba", "decorator": "numba.njit(cache=True)"}


def _environment(cache: Path, pythonpath: Path = ROOT, **extra: str) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if key not in (jit.CACHE_ENV, "XDG_CACHE_HOME")}
    return {**env, "PYTHONPATH": str(pythonpath), "NUMBA_CACHE_DIR": str(cache), **extra}


def _run_python(code: str, env: dict[str, str], *args: str) -> str:
    """Run ``code`` in a fresh python in the folder of env's PYTHONPATH (``-c`` puts it first)."""
    # -B: a helper edited within the same second and to the same size must not run from a stale .pyc
    done = subprocess.run(
        [sys.executable, "-B", "-c", code, *args],
        env=env,
        cwd=env["PYTHONPATH"],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.fixture
def project_copy(tmp_path: Path) -> Path:
    """A copy of the project with two probe pairs: ours (registered in JITTED_MODULES) and numba's."""
    copy = tmp_path / "project"
    for package in PROJECT_PACKAGES:
        shutil.copytree(ROOT / package, copy / package, ignore=shutil.ignore_patterns("__pycache__"))
    jit_file = copy / Path(jit.__file__).resolve().relative_to(ROOT)
    listed = "JITTED_MODULES: tuple[str, ...] = ("
    source = jit_file.read_text()
    assert source.count(listed) == 1
    jit_file.write_text(source.replace(listed, f'{listed}"rtforce.probe_helper", "rtforce.probe_caller", '))
    for prefix, style in (("probe", OURS), ("numba_probe", NUMBAS)):
        (copy / "rtforce" / f"{prefix}_helper.py").write_text(HELPER.format(offset="1.0", **style))
        (copy / "rtforce" / f"{prefix}_caller.py").write_text(
            CALLER.format(helper_module=f"{prefix}_helper", **style)
        )
    return copy


def _probe(project: Path, cache: Path, prefix: str) -> dict:
    return json.loads(_run_python(PROBE, _environment(cache, project), f"rtforce.{prefix}_caller"))


def _edit_helper(project: Path, prefix: str) -> None:
    helper = project / "rtforce" / f"{prefix}_helper.py"
    helper.write_text(helper.read_text().replace("x + 1.0", "x + 20.0"))


@pytest.mark.slow
def test_an_edited_helper_recompiles_its_cached_caller_in_the_next_process(project_copy, tmp_path):
    cache = tmp_path / "cache"
    assert _probe(project_copy, cache, "probe") == {"value": 4.0, "hits": 0}
    assert _probe(project_copy, cache, "probe") == {"value": 4.0, "hits": 1}
    _edit_helper(project_copy, "probe")
    assert _probe(project_copy, cache, "probe") == {"value": 42.0, "hits": 0}
    assert _probe(project_copy, cache, "probe") == {"value": 42.0, "hits": 1}


@pytest.mark.slow
def test_numba_own_cache_keeps_the_helper_of_before_the_edit(project_copy, tmp_path):
    """The negative control: with numba's cache (keyed on the caller's file) the caller is stale."""
    cache = tmp_path / "cache"
    assert _probe(project_copy, cache, "numba_probe") == {"value": 4.0, "hits": 0}
    _edit_helper(project_copy, "numba_probe")
    assert _probe(project_copy, cache, "numba_probe") == {"value": 4.0, "hits": 1}


COMPILE_DRIVE = f"""
import json
from rtforce.core import drive, physics
from {jit.__name__} import cache_folder
drive.compile_now()
functions = (drive.drive_voltage, drive.quantize, physics.plant_step)
print(json.dumps({{
    "folder": str(cache_folder()),
    "hits": sum(sum(f.stats.cache_hits.values()) for f in functions),
    "misses": sum(sum(f.stats.cache_misses.values()) for f in functions),
}}))
"""


def _compile_drive(env: dict[str, str]) -> dict:
    return json.loads(_run_python(COMPILE_DRIVE, env))


@pytest.mark.slow
def test_the_second_process_loads_the_drive_from_the_cache(tmp_path):
    env = _environment(tmp_path)
    first, second = _compile_drive(env), _compile_drive(env)
    assert (first["hits"], first["misses"]) == (0, 3)
    assert (second["hits"], second["misses"]) == (3, 0)
    assert Path(first["folder"]).parent == tmp_path / "rtforce"
    assert list(Path(first["folder"]).rglob("*.nbi"))


@pytest.mark.slow
def test_the_cache_is_off_when_turned_off(tmp_path):
    outcome = _compile_drive(_environment(tmp_path, **{jit.CACHE_ENV: "0"}))
    assert (outcome["folder"], outcome["misses"]) == ("None", 3)
    assert not list(tmp_path.rglob("*.nb*"))


@pytest.mark.slow
def test_the_default_folder_is_under_the_user_cache(tmp_path):
    env = _environment(tmp_path, XDG_CACHE_HOME=str(tmp_path / "user"))
    del env["NUMBA_CACHE_DIR"]
    folder = Path(_compile_drive(env)["folder"])
    assert folder.parent == tmp_path / "user" / "rtforce" / "numba"


@pytest.mark.slow
def test_processes_that_compile_at_once_leave_a_cache_the_next_one_loads(tmp_path):
    env = _environment(tmp_path)
    command = [sys.executable, "-c", COMPILE_DRIVE]
    racing = [
        subprocess.Popen(command, env=env, cwd=ROOT, stdout=subprocess.PIPE, text=True) for _ in range(2)
    ]
    for process in racing:
        out, _ = process.communicate(timeout=TIMEOUT_S)
        assert process.returncode == 0
        assert json.loads(out)["hits"] + json.loads(out)["misses"] == 3
    assert _compile_drive(env)["hits"] == 3


@pytest.mark.slow
def test_a_folder_that_cannot_be_made_means_no_cache(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    outcome = _compile_drive(_environment(blocker / "cache"))
    assert (outcome["folder"], outcome["misses"]) == ("None", 3)


@pytest.mark.slow
def test_a_folder_lost_before_the_save_is_a_warning_not_an_error(tmp_path):
    """The folder is made at import; replaced by a file before the compile, the save fails."""
    code = (
        "import shutil, warnings\n"
        "from rtforce.core import drive\n"
        "path = drive.quantize.stats.cache_path\n"
        "shutil.rmtree(path)\n"
        "open(path, 'w').close()\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    print(drive.quantize(0.26, 0.5))\n"
        "print(*sorted({str(w.message).split(':')[1] for w in caught}), sep=',')\n"
    )
    value, warned = _run_python(code, _environment(tmp_path)).splitlines()
    assert (float(value), warned) == (
        0.5,
        " cannot load rtforce.core.drive.quantize, cannot save rtforce.core.drive.quantize",
    )


def _load_after_a_race(cache_file_class: type[IndexDataCacheFile], folder: Path) -> str:
    """Two processes save two signatures of one function, each from the index it read before
    either wrote (empty); the first one's index lands last. What the first signature loads."""
    first, second = (cache_file_class(str(folder), "law-1.py311", "stamp") for _ in range(2))
    first._load_index = second._load_index = dict
    delayed = {}
    first._save_index = delayed.update
    first.save("first signature", "first code")
    second.save("second signature", "second code")
    del first._load_index, first._save_index
    first._save_index(delayed)
    return first.load("first signature")


def test_two_signatures_saved_at_once_keep_their_own_data_files(tmp_path):
    assert _load_after_a_race(jit._numba_classes().KeyedDataFile, tmp_path) == "first code"


def test_numba_numbered_data_files_can_give_one_signature_the_other_code(tmp_path):
    """The negative control: numba names both data files '1', the second overwrites the first."""
    assert _load_after_a_race(IndexDataCacheFile, tmp_path) == "second code"


def test_pruning_keeps_the_folders_used_last(tmp_path):
    folders = [tmp_path / f"digest{i}" for i in range(12)]
    for age, folder in enumerate(reversed(folders)):
        folder.mkdir()
        os.utime(folder, (1e9 - age, 1e9 - age))
    new = tmp_path / "new"
    new.mkdir()
    jit._prune(tmp_path, keep=new)
    kept = sorted(path.name for path in tmp_path.iterdir())
    assert kept == sorted(["new", *(f.name for f in folders[-(jit.KEPT_FOLDERS - 1) :])])


def test_the_cache_state_says_whether_every_jitted_module_is_compiled(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv(jit.CACHE_ENV, raising=False)
    assert jit.cache_state() == "empty"
    folder = tmp_path / "rtforce" / jit._source_digest() / "package_0123"
    folder.mkdir(parents=True)
    stems = [name.rpartition(".")[2] for name in jit.JITTED_MODULES]
    for stem in stems[:-1]:
        (folder / f"{stem}.function-1.py311.0123.nbc").write_bytes(b"")
    assert jit.cache_state() == "empty"
    (folder / f"{stems[-1]}.function-1.py311.0123.nbc").write_bytes(b"")
    assert jit.cache_state() == "compiled"
    monkeypatch.setenv(jit.CACHE_ENV, "0")
    assert jit.cache_state() == "off"


@pytest.mark.slow
def test_importing_the_jit_module_does_not_import_numba():
    code = f"import sys, {jit.__name__}; print('numba' in sys.modules)"
    assert _run_python(code, _environment(Path("/nonexistent"))).strip() == "False"


def _module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts)


def test_every_module_with_jitted_functions_is_listed():
    decorated = re.compile(r"^\s*@njit\b|=\s*njit\(", re.MULTILINE)
    found = {
        _module_name(path)
        for package in PROJECT_PACKAGES
        for path in (ROOT / package).rglob("*.py")
        if decorated.search(path.read_text(encoding="utf-8"))
    }
    assert found == set(jit.JITTED_MODULES)


def test_a_function_outside_the_listed_modules_is_refused():
    def law(x):
        return x

    with pytest.raises(ValueError, match="JITTED_MODULES"):
        jit.njit(law)


def _code_names(code) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if inspect.iscode(const):
            names |= _code_names(const)
    return names


def _imported_from(module) -> dict[str, str]:
    """Name -> module it is imported from, for the module's top-level imports."""
    imported = {}
    for node in ast.parse(inspect.getsource(module)).body:
        if isinstance(node, ast.ImportFrom) and node.module:
            imported |= {alias.asname or alias.name: node.module for alias in node.names}
        elif isinstance(node, ast.Import):
            imported |= {alias.asname or alias.name.split(".")[0]: alias.name for alias in node.names}
    return imported


@pytest.mark.parametrize("module_name", jit.JITTED_MODULES)
def test_jitted_functions_read_project_globals_only_from_listed_modules(module_name):
    """A constant imported from an unlisted module would be frozen into the cached code unkeyed."""
    module = __import__(module_name, fromlist=["_"])
    imported = _imported_from(module)
    kinds = (numba.core.registry.CPUDispatcher, AheadOfTimeFunction)  # the latter: built by rtforce compile
    jitted = [f for f in vars(module).values() if isinstance(f, kinds)]
    assert jitted
    for function in jitted:
        for name in _code_names(function.py_func.__code__) & imported.keys():
            origin = imported[name]
            if origin.split(".")[0] in PROJECT_PACKAGES:
                assert origin in jit.JITTED_MODULES, f"{function.__name__} reads {name} from {origin}"


# Loads the simulator from the cache, then compiles a new function that needs numba's registries.
LOAD_THEN_COMPILE = """
import json, sys
import numba, numpy as np
from rtforce.core.config import load_config
from rtforce.simulate import _simulate_batch, simulate
from rtforce.system import build_system

simulate(build_system(load_config(None)), (0.01, 0.1, 9.263))
registries = [name for name in ("numba.np.arraymath", "numba.np.linalg", "numba.typed.typeddict")
              if name in sys.modules]

@numba.njit
def fresh(a):
    return np.linalg.norm(a @ a)

print(json.dumps({"hits": sum(_simulate_batch.stats.cache_hits.values()), "registries": registries,
                  "fresh": fresh(np.eye(3))}))
"""


@pytest.mark.slow
def test_a_warm_load_installs_no_registries_and_a_later_compile_still_works(tmp_path):
    """Loaded code needs numba's runtime only; a compile after it refreshes the context itself."""
    env = _environment(tmp_path)
    cold = json.loads(_run_python(LOAD_THEN_COMPILE, env))
    warm = json.loads(_run_python(LOAD_THEN_COMPILE, env))
    assert (cold["hits"], warm["hits"]) == (0, 1)
    assert cold["registries"]  # the negative control: a compile installs them
    assert warm["registries"] == []
    assert warm["fresh"] == pytest.approx(3**0.5, rel=1e-15)
