"""The DBC facts kept beside the compile cache: the same facts as bus.frames, no cantools when warm."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import bus.frames as frames
import rtforce.core.dbc_facts as dbc_facts
import rtforce.core.jit as jit
from bus.errors import DbcError, UnknownMessageError

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 300

# Prints every facts lookup config and laws make, and whether cantools was imported for them.
LOOKUPS = """
import json, sys
from rtforce.core import config
from rtforce.laws import MODE_NAMES
print(json.dumps({"gain_bounds": config.GAIN_BOUNDS, "modes": MODE_NAMES,
                  "cantools": "cantools" in sys.modules}))
"""


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A fresh compile cache folder for this process (the module caches reset before and after)."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv(jit.CACHE_ENV, raising=False)
    jit.cache_folder.cache_clear()
    dbc_facts._facts.cache_clear()
    yield tmp_path
    jit.cache_folder.cache_clear()
    dbc_facts._facts.cache_clear()


def _every_signal() -> list[tuple[str, str]]:
    return [(m.name, s.name) for m in frames.load_dbc(frames.DEFAULT_DBC).messages for s in m.signals]


def _facts_file(cache: Path) -> Path:
    (found,) = cache.glob("rtforce/*/dbc-facts-*.json")
    return found


def test_every_signal_has_the_facts_bus_frames_gives(cache):
    checked = 0
    for message, signal in _every_signal():
        try:
            expected = frames.signal_facts(message, signal)
        except DbcError:
            with pytest.raises(DbcError):
                dbc_facts.signal_facts(message, signal)
        else:
            found = dbc_facts.signal_facts(message, signal)
            assert (found.scale, found.minimum, found.maximum, found.unit) == (
                expected.scale,
                expected.minimum,
                expected.maximum,
                expected.unit,
            )
            checked += 1
        try:
            names = frames.value_names(message, signal)
        except DbcError:
            with pytest.raises(DbcError):
                dbc_facts.value_names(message, signal)
        else:
            assert dbc_facts.value_names(message, signal) == names
    assert checked > 10
    assert _facts_file(cache).is_file()


def test_an_unknown_signal_raises_the_error_of_bus_frames(cache):
    with pytest.raises(UnknownMessageError):
        dbc_facts.signal_facts("ForceMeasurement", "torque")
    with pytest.raises(UnknownMessageError):
        dbc_facts.value_names("NoSuchFrame", "mode")


def test_the_file_is_read_back_and_an_unreadable_one_is_rewritten(cache):
    dbc_facts.signal_facts("ForceMeasurement", "force")
    path = _facts_file(cache)
    stored = json.loads(path.read_text())
    stored["signals"]["ForceMeasurement.force"][0] = 0.5  # what a second process would now read
    path.write_text(json.dumps(stored))
    dbc_facts._facts.cache_clear()
    assert dbc_facts.signal_facts("ForceMeasurement", "force").scale == 0.5
    path.write_text("{truncated")
    dbc_facts._facts.cache_clear()
    assert dbc_facts.signal_facts("ForceMeasurement", "force") == dbc_facts.SignalFacts(
        *_bus_facts("ForceMeasurement", "force")
    )
    assert json.loads(path.read_text())["format"] == dbc_facts._FORMAT


def _bus_facts(message: str, signal: str) -> tuple[float, float, float, str]:
    facts = frames.signal_facts(message, signal)
    return (facts.scale, facts.minimum, facts.maximum, facts.unit)


def test_a_changed_source_names_another_file(tmp_path):
    sources = dbc_facts._source_files()
    assert sources is not None and sources[0] == frames.DEFAULT_DBC
    edited = tmp_path / "rtforce.dbc"
    edited.write_bytes(sources[0].read_bytes() + b"\n")
    assert dbc_facts._digest((edited, *sources[1:])) != dbc_facts._digest(sources)


def test_with_the_cache_off_bus_frames_answers_and_nothing_is_written(cache, monkeypatch):
    monkeypatch.setenv(jit.CACHE_ENV, "0")
    jit.cache_folder.cache_clear()
    assert dbc_facts.value_names("VoltageCommand", "controller_mode") == frames.value_names(
        "VoltageCommand", "controller_mode"
    )
    assert not list(cache.rglob("*.json"))


@pytest.mark.slow
def test_a_second_process_reads_the_facts_without_cantools(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(tmp_path)}
    env.pop(jit.CACHE_ENV, None)
    runs = []
    for _ in range(2):
        done = subprocess.run(
            [sys.executable, "-c", LOOKUPS],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
            check=True,
        )
        runs.append(json.loads(done.stdout))
    cold, warm = runs
    assert (cold.pop("cantools"), warm.pop("cantools")) == (True, False)
    assert cold == warm
