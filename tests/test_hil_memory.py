"""``rtforce hil --adapt --memory FILE``: the live loop's adapter starts from the gain memory and
leaves what it learnt in it, as ``rtforce simulate --adapt --memory FILE`` does."""

from __future__ import annotations

import json

import pytest

from rtforce.adaptive_run import run_adaptive
from rtforce.core.config import load_config
from rtforce.gain_memory import load_memory, save_memory
from tests.hil_support import WIRE_TOML, read_report, rtforce

# the plant's spring is 3000 N/rad, the controller's prior 1000: the first window re-tunes (no
# online refinement after it: these runs are about what the memory holds and recalls)
STIFFER = WIRE_TOML + "[plant]\nk_env = 3000.0\n[model]\nk_env = 1000.0\n[adapt]\nrefine_windows = 0\n"


def _kinds(events: list[dict]) -> list[str]:
    return [event["kind"] for event in events]


def _without_timing(memory_file) -> list[dict]:
    """The memory's entries, without the certificates' solve times (wall clock)."""
    entries = json.loads(memory_file.read_text())["entries"]
    for entry in entries:
        entry["certificate"].pop("solve_ms")
    return entries


def _hil_adapt(config_file, memory, out) -> dict:
    result = rtforce("hil", "--mode", "lockstep", "--adapt", "--duration", "4", "--memory", str(memory),
                     "--report", str(out), "--config", str(config_file), timeout=900)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return read_report(out)


@pytest.mark.slow
def test_hil_adapt_writes_the_memory_simulate_adapt_writes_and_recalls_from_it(tmp_path):
    config_file = tmp_path / "stiffer.toml"
    config_file.write_text(STIFFER)
    memory = tmp_path / "memory.json"
    first = _hil_adapt(config_file, memory, tmp_path / "first")
    assert _kinds(first["events"]) == [
        "certified", "gains_applied", "change_detected", "retuned", "gains_applied",
    ]  # fmt: skip
    learnt = load_memory(memory)
    assert learnt.recall(1000.0) is not None and learnt.recall(3000.0) is not None
    # lockstep is the simulator sample by sample: the same decisions, the same memory
    config = load_config(config_file)
    offline = run_adaptive(config, 4.0, seed=config.pso.seed)
    save_memory(offline.memory, tmp_path / "offline.json")
    assert _without_timing(memory) == _without_timing(tmp_path / "offline.json")

    second = _hil_adapt(config_file, memory, tmp_path / "second")
    assert _kinds(second["events"]) == [
        "recalled", "gains_applied", "change_detected", "recalled", "gains_applied",
    ]  # fmt: skip
    applied = [event for event in second["events"] if event["kind"] == "gains_applied"]
    assert applied[-1]["gains"] == list(learnt.recall(3000.0).gains)
    assert _without_timing(memory) == _without_timing(tmp_path / "offline.json")  # nothing new learnt
