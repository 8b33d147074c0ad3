"""The package layers (pyproject.toml, [tool.importlinter]) hold, and the checker does catch a break.

bus <- rtforce.core <- (firmware_model | the controller) <- composition <- rtforce.cli: a layer
may import those below it, never one above; firmware_model and the controller never import each
other. ``lint-imports`` reads the imports statically (function-level imports included).
"""

from __future__ import annotations

import os
import pkgutil
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bus", "firmware_model", "rtforce")
LAYERS_CONTRACT = "bus <- core <- firmware_model, controller <- composition <- cli"
CONTROLLER_CONTRACT = "the controller never imports the plant emulator"
PLANT_CONTRACT = "firmware_model imports no controller, composition or command-line code"


def _lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` on the packages under ``root`` with the contracts of ``root``/pyproject.toml."""
    executable = Path(sys.executable).with_name("lint-imports")
    assert executable.exists(), "lint-imports is missing: pip install -e '.[dev]' installs import-linter"
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run(
        [str(executable), "--no-cache", "--no-logo"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _contracts() -> dict[str, dict]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    return {contract["name"]: contract for contract in config["tool"]["importlinter"]["contracts"]}


def test_the_layer_contracts_hold():
    result = _lint_imports(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout, result.stdout


def test_every_module_of_rtforce_sits_in_a_layer():
    """A new top-level module must be placed in a layer, or the contracts would not cover it."""
    layered = {name.strip() for layer in _contracts()[LAYERS_CONTRACT]["layers"] for name in layer.split(":")}
    modules = {f"rtforce.{m.name}" for m in pkgutil.iter_modules([str(ROOT / "rtforce")])}
    assert modules - layered == set()
    assert {"bus", "firmware_model"} <= layered


def test_the_forbidden_contracts_name_the_modules_of_the_layers():
    """The module lists of the three contracts agree: a module renamed or added in one is in all."""
    contracts = _contracts()
    layers = [[name.strip() for name in layer.split(":")] for layer in contracts[LAYERS_CONTRACT]["layers"]]
    middle = next(layer for layer in layers if "firmware_model" in layer)
    controller = [name for name in middle if name != "firmware_model"]
    above_core = [name for layer in layers[: layers.index(["rtforce.core"])] for name in layer]
    assert contracts[CONTROLLER_CONTRACT]["source_modules"] == controller
    assert contracts[CONTROLLER_CONTRACT]["forbidden_modules"] == ["firmware_model"]
    assert contracts[PLANT_CONTRACT]["source_modules"] == ["firmware_model"]
    assert sorted(contracts[PLANT_CONTRACT]["forbidden_modules"]) == sorted(
        set(above_core) - {"firmware_model"}
    )


def _copy_packages(destination: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__")
    for package in PACKAGES:
        shutil.copytree(ROOT / package, destination / package, ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", destination / "pyproject.toml")


@pytest.mark.parametrize(
    ("module", "violation", "contract"),
    [
        ("rtforce/laws.py", "import firmware_model.firmware", CONTROLLER_CONTRACT),
        ("firmware_model/node.py", "import rtforce.laws", PLANT_CONTRACT),
        ("rtforce/core/config.py", "import rtforce.cli.common", LAYERS_CONTRACT),
        ("bus/codec.py", "import rtforce.core.errors", LAYERS_CONTRACT),
    ],
)
def test_a_forbidden_import_breaks_its_contract(tmp_path, module, violation, contract):
    """Negative control: the same contracts on a copy of the code with one import added fail."""
    _copy_packages(tmp_path)
    source = tmp_path / module
    source.write_text(source.read_text(encoding="utf-8") + f"\n{violation}\n", encoding="utf-8")
    result = _lint_imports(tmp_path)
    assert result.returncode != 0, result.stdout
    assert f"{contract} BROKEN" in result.stdout, result.stdout
    assert violation.split()[-1] in result.stdout, result.stdout  # the report names the import
