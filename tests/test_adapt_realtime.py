"""``rtforce hil --adapt`` in real time over the local bus: the spring stiffens at a window
boundary (the experimenter swaps the object in the rest), unknown to the controller, which detects
it in the first window in it, re-tunes, and runs certified new gains from the next, band held."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.hil_support import read_report, read_traces, rtforce
from tests.stall_support import STALL_TRIPS, StallSeen, retry_while_stalled, seen_in_hil_report

WINDOW_S = 2.0
CHANGE_S = 4.0  # the start of the third window
DURATION_S = 8.0
CONFIG = f"""
[plant]
k_env = 1000.0
k_env_schedule = [[{CHANGE_S}, 3000.0]]
[sensor]
force_noise_std = 0.02
[adapt]
# the estimate must find the change. The second window scores 1.21-1.27 x the first by its own
# reference (3 runs), near the 30 % fitness drift, which a loaded CI host once crossed (re-tuned
# at 4 s for the same spring): no drift test here
drift = 10.0
"""
A_REAL_STALL_MS = 10.0  # a band excursion counts as a stall only after a gap this long (10 periods)


def _run(folder, config_file) -> tuple[Path, dict] | StallSeen:
    result = rtforce("hil", "--adapt", "--mode", "realtime", "--duration", str(DURATION_S),
                     "--report", str(folder), "--config", str(config_file), timeout=900)  # fmt: skip
    report = read_report(folder)
    if not report["faults"]:
        assert result.returncode == 0, result.stderr
        refused = [e for e in report["events"] if e["kind"] == "retune_refused"]
        seen = seen_in_hil_report(report)
        if refused and seen.gap_ms is not None and seen.gap_ms >= A_REAL_STALL_MS:
            # a stall in the window skews the stiffness estimate's spread, and with it the interval
            # the re-tune must certify: seen once on a loaded CI host, refused, then re-tuned a
            # window later. Without such a gap a refusal fails the checks below.
            why = f"re-tune refused at {refused[0]['t']} s (k estimate {refused[0]['k_estimate']:.0f})"
            return StallSeen(f"completed; {why}", seen.node, seen.gap_ms)
        beyond = [w["max_excursion_beyond_band_after_entry"] for w in report["windows"]]
        if max(beyond, default=0.0) > 0.0 and seen.gap_ms is not None:
            # a node stalled 3 periods or more (StallLog's threshold: 0.8 mN beyond the band once
            # came with plant ticks 3-7 ms late and 69 late commands): the band check needs a run
            # whose loops kept time. Without such a gap an excursion fails the checks below.
            return StallSeen(f"completed; {max(beyond):.4f} N beyond the band", seen.node, seen.gap_ms)
        return folder, report
    seen = seen_in_hil_report(report)
    fault = report["faults"][0]["fault"]
    assert fault in STALL_TRIPS, (report["faults"], result.stderr)
    if fault == "band_excursion":  # what a spring changed under load causes, stall or not
        assert seen.gap_ms is not None and seen.gap_ms >= A_REAL_STALL_MS, seen.describe()
    return seen


@pytest.mark.slow
def test_realtime_adaptation_detects_a_change_at_a_window_boundary_and_applies_new_gains(tmp_path):
    config_file = tmp_path / "adapt.toml"
    config_file.write_text(CONFIG)
    folder, report = retry_while_stalled(
        lambda i: _run(tmp_path / f"run{i}", config_file), check="real-time re-adaptation", attempts=3
    )
    windows = report["windows"]
    assert [w["k_true"] for w in windows] == [1000.0, 1000.0, 3000.0, 3000.0]
    # the plant changed the spring once, at the window boundary of the run's profile clock
    assert [change[1:] for change in report["plant"]["k_env_changes"]] == [[round(CHANGE_S * 1000), 3000.0]]
    assert report["plant"]["profile_clock"]["bad_lines"] == 0
    kinds = [(e["t"], e["kind"]) for e in report["events"]]
    assert (CHANGE_S + 0.5, "change_detected") in kinds and (CHANGE_S + 0.5, "retuned") in kinds
    applied = [e for e in report["events"] if e["kind"] == "gains_applied"]
    assert [e["t"] for e in applied] == [0.0, CHANGE_S + WINDOW_S]
    assert windows[3]["gains"] == applied[1]["gains"] != windows[2]["gains"]
    lo, hi = applied[1]["interval"]
    assert lo <= windows[3]["k_estimate"] <= hi
    assert [w["max_excursion_beyond_band_after_entry"] for w in windows] == [0.0] * 4
    # the change came in the rest: loaded, the third window's estimate is the new spring at once
    traces = read_traces(folder)
    evaluated = traces["k_estimate"][traces["segment"] == "evaluate"]
    samples = round(WINDOW_S * 1000)
    second, third = evaluated[samples : 2 * samples], evaluated[2 * samples : 3 * samples]
    loaded = slice(400, 900)  # 0.4 to 0.9 s into a window: on the 10 N plateau
    assert np.all(np.abs(second[loaded] / 1000.0 - 1.0) < 0.05)
    assert np.all(np.abs(third[loaded] / 3000.0 - 1.0) < 0.05)
