"""Re-adaptation: the gain memory, the Adapter's decisions, simulate --adapt and --csv, the 60 s goal run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rtforce.adaptation import AdaptationSettings, Adapter
from rtforce.core.errors import UsageError
from rtforce.gain_memory import FORMAT, GainMemory, MemoryEntry, load_memory, save_memory

GAINS_A = (0.01, 0.1, 9.263)
GAINS_B = (0.01, 7.6, 21.6)


def verdict(gains, k_lo, k_hi, accepted=True):
    """An interval verdict's JSON as the gate writes it (the fields the memory keeps)."""
    mass, spring, damper = gains
    return {
        "accepted": accepted,
        "status": "certified" if accepted else "no_certificate",
        "reason": "test",
        "k_lo": k_lo,
        "k_hi": k_hi,
        "mass": mass,
        "spring": spring,
        "damper": damper,
        "spectral_radius": 0.99,
        "rho": 0.9999,
        "gamma": 2.0,
        "modulus_margin": 0.5,
        "gain_margin": 2.0,
        "phase_margin_deg": 30.0,
        "solve_ms": 1.0,
        "p_digest": "sha256:00" if accepted else "",
    }


def entry(gains, k_lo, k_hi, k_tuned, fitness=900.0):
    return MemoryEntry.from_verdict(verdict(gains, k_lo, k_hi), k_tuned, fitness)


# --- gain memory -----------------------------------------------------------------------------


def test_memory_round_trip_and_recall_by_interval(tmp_path):
    memory = GainMemory()
    memory.remember(entry(GAINS_A, 800.0, 1250.0, 1000.0))
    memory.remember(entry(GAINS_B, 2400.0, 3750.0, 3000.0))
    path = tmp_path / "memory.json"
    save_memory(memory, path)
    loaded = load_memory(path)
    assert json.loads(path.read_text())["format"] == FORMAT
    assert loaded.recall(2500.0).gains == GAINS_B
    assert loaded.recall(1100.0).gains == GAINS_A
    assert loaded.recall(2000.0) is None
    assert [p.name for p in tmp_path.iterdir()] == ["memory.json"]  # no temporary left behind


def test_memory_recall_prefers_the_entry_tuned_nearest():
    memory = GainMemory([entry(GAINS_A, 500.0, 2000.0, 600.0), entry(GAINS_B, 900.0, 1500.0, 1450.0)])
    assert memory.recall(1300.0).gains == GAINS_B
    assert memory.recall(900.0).gains == GAINS_A


def test_memory_replaces_an_entry_tuned_inside_a_new_interval():
    memory = GainMemory()
    memory.remember(entry(GAINS_A, 800.0, 1250.0, 1000.0))
    memory.remember(entry(GAINS_B, 900.0, 1100.0, 1010.0))
    assert [e.gains for e in memory.entries] == [GAINS_B]


def test_a_missing_memory_file_is_empty(tmp_path):
    assert load_memory(tmp_path / "none.json").entries == []


@pytest.mark.parametrize(
    "damage",
    [
        lambda e: e["certificate"].update(accepted=False),
        lambda e: e["certificate"].update(k_hi=9999.0),  # the certificate covers another interval
        lambda e: e["certificate"].update(p_digest=""),
        lambda e: e.update(k_lo=2000.0),  # empty interval
        lambda e: e["gains"].update(mass=-1.0),
        lambda e: e.pop("certificate"),
    ],
)
def test_memory_refuses_an_entry_without_a_valid_certificate(tmp_path, damage):
    path = tmp_path / "memory.json"
    save_memory(GainMemory([entry(GAINS_A, 800.0, 1250.0, 1000.0)]), path)
    data = json.loads(path.read_text())
    damage(data["entries"][0])
    path.write_text(json.dumps(data))
    with pytest.raises(UsageError, match="entry 0"):
        load_memory(path)


def test_memory_refuses_another_format(tmp_path):
    path = tmp_path / "memory.json"
    path.write_text(json.dumps({"format": "rtforce-certified-gains", "version": 1}))
    with pytest.raises(UsageError, match="not a gain memory"):
        load_memory(path)


# --- the Adapter -----------------------------------------------------------------------------


class FakeTuner:
    """Candidates for an estimate, recording each call."""

    def __init__(self, candidates):
        self.candidates, self.calls = candidates, []

    def __call__(self, k):
        self.calls.append(k)
        return self.candidates


class FakeGate:
    """Accepts intervals no wider than ``max_width`` (relative), for gains not in ``refused``."""

    def __init__(self, max_width=1.0, refused=()):
        self.max_width, self.refused, self.calls = max_width, set(refused), []

    def __call__(self, gains, k_lo, k_hi):
        self.calls.append((gains, k_lo, k_hi))
        ok = gains not in self.refused and (k_hi - k_lo) / (k_hi + k_lo) <= self.max_width
        return verdict(gains, k_lo, k_hi, accepted=ok)


def started(tuner, gate, memory=None):
    adapter = Adapter(memory or GainMemory(), tuner, gate, None, AdaptationSettings())
    events = adapter.begin(GAINS_A, 1000.0)
    return adapter, events


def test_begin_certifies_the_initial_gains_around_the_prior():
    adapter, events = started(FakeTuner([]), FakeGate())
    assert [e["kind"] for e in events] == ["certified", "gains_applied"]
    assert adapter.gains == GAINS_A and adapter.running.covers(1000.0)
    assert (adapter.running.k_lo, adapter.running.k_hi) == (750.0, 1250.0)


def test_a_new_stiffness_is_detected_retuned_certified_and_applied_at_the_boundary():
    tuner, gate = FakeTuner([(GAINS_B, 800.0)]), FakeGate()
    adapter, _ = started(tuner, gate)
    events = adapter.observe(10.5, 3000.0)
    assert [e["kind"] for e in events] == ["change_detected", "retuned"]
    assert adapter.gains == GAINS_A  # not before the window ends
    events = adapter.window_finished(12.0, 3000.0, 5.0, 1100.0)
    assert [e["kind"] for e in events] == ["gains_applied"] and events[0]["t"] == 12.0
    assert adapter.gains == GAINS_B and adapter.running.covers(3000.0)
    assert tuner.calls == [3000.0]
    assert adapter.memory.recall(3000.0).gains == GAINS_B


def test_a_known_stiffness_is_recalled_without_retuning():
    tuner = FakeTuner([(GAINS_B, 800.0)])
    adapter, _ = started(tuner, FakeGate())
    adapter.observe(10.5, 3000.0)
    adapter.window_finished(12.0, 3000.0, 5.0, 900.0)
    events = adapter.observe(40.5, 1010.0)
    assert [e["kind"] for e in events] == ["change_detected", "recalled"]
    adapter.window_finished(42.0, 1010.0, 5.0, 1200.0)
    assert adapter.gains == GAINS_A and tuner.calls == [3000.0]


def test_a_refused_interval_is_narrowed_until_certified():
    gate = FakeGate(max_width=0.1)
    adapter, _ = started(FakeTuner([(GAINS_B, 800.0)]), gate)
    adapter.observe(10.5, 3000.0)
    adapter.window_finished(12.0, 3000.0, math.nan, 900.0)
    lo, hi = adapter.running.k_lo, adapter.running.k_hi
    assert lo < 3000.0 < hi and (hi - lo) / (hi + lo) <= 0.1


def test_the_uncertainty_widens_the_certified_interval():
    gate = FakeGate()
    adapter, _ = started(FakeTuner([(GAINS_B, 800.0)]), gate)
    adapter.window_finished(12.0, 3000.0, 500.0, 900.0)  # 3 sigma = 50 % of the estimate
    assert adapter.running.k_lo == pytest.approx(1500.0) and adapter.running.k_hi == pytest.approx(4500.0)


def test_no_certified_candidate_keeps_the_running_gains():
    gate = FakeGate(refused={GAINS_B})
    adapter, _ = started(FakeTuner([(GAINS_B, 800.0)]), gate)
    events = adapter.window_finished(12.0, 3000.0, 5.0, 900.0)
    assert [e["kind"] for e in events] == ["change_detected", "retune_refused"]
    assert adapter.gains == GAINS_A and adapter.memory.recall(3000.0) is None


def test_a_fitness_drift_in_the_same_interval_retunes():
    tuner = FakeTuner([(GAINS_B, 800.0)])
    adapter, _ = started(tuner, FakeGate())
    assert adapter.window_finished(2.0, 1000.0, 5.0, 1000.0) == []
    assert adapter.window_finished(4.0, 1000.0, 5.0, 1250.0) == []  # 25 %: within the drift allowed
    events = adapter.window_finished(6.0, 1100.0, 5.0, 1400.0)
    assert [e["kind"] for e in events] == ["change_detected", "retuned", "gains_applied"]
    assert events[0]["reason"] == "fitness_drift" and tuner.calls == [1100.0]


def test_gains_never_reach_the_loop_without_an_interval_containing_the_estimate():
    gate = FakeGate()
    adapter, _ = started(FakeTuner([(GAINS_B, 800.0)]), gate)
    for t, k in ((2.0, 1000.0), (4.0, 3000.0), (6.0, 400.0), (8.0, 4990.0)):
        adapter.window_finished(t, k, 5.0, 900.0)
        assert adapter.running.covers(k)


# --- the online refinement after a re-tune ----------------------------------------------------


def refining(windows=3, gate=None, seed=0):
    """An adapter that re-tunes 3000 N/rad to GAINS_B (applied at 12 s), refining for ``windows``."""
    settings = AdaptationSettings(refine_windows=windows)
    gate = gate or FakeGate()
    adapter = Adapter(GainMemory(), FakeTuner([(GAINS_B, 800.0)]), gate, None, settings, seed=seed)
    adapter.begin(GAINS_A, 1000.0)
    adapter.observe(10.5, 3000.0)
    assert [e["kind"] for e in adapter.window_finished(12.0, 3000.0, 5.0, 1500.0)] == ["gains_applied"]
    return adapter, gate


def test_refinement_starts_after_the_retuned_gains_first_window_with_a_certified_particle():
    adapter, gate = refining()
    events = adapter.window_finished(14.0, 3000.0, 5.0, 900.0)  # GAINS_B's window: the incumbent's
    assert [e["kind"] for e in events] == ["refine_started", "refine_trial"]
    trial = tuple(events[1]["gains"])
    assert adapter.gains == trial != GAINS_B
    assert events[0]["fitness"] == 900.0 and events[0]["windows"] == 3
    for gain, (low, high) in zip(trial, events[0]["box"], strict=True):
        assert low <= gain <= high
    assert gate.calls[-1] == (trial, adapter.running.k_lo, adapter.running.k_hi)  # the running interval
    assert adapter.running.gains == GAINS_B


def test_a_particle_is_adopted_and_remembered_only_when_its_window_beats_the_incumbents():
    adapter, _ = refining(windows=2)
    first = tuple(adapter.window_finished(14.0, 3000.0, 5.0, 900.0)[-1]["gains"])
    events = adapter.window_finished(16.0, 3000.0, 5.0, 950.0)  # worse than 900
    assert [e["kind"] for e in events] == ["refine_kept", "refine_trial"]
    assert events[0]["gains"] == list(first) and events[0]["incumbent_fitness"] == 900.0
    second = tuple(events[1]["gains"])
    assert adapter.running.gains == GAINS_B and adapter.gains == second
    events = adapter.window_finished(18.0, 3000.0, 5.0, 850.0)  # better: adopted, windows spent
    assert [e["kind"] for e in events] == ["refined", "refine_finished"]
    assert adapter.running.gains == second == adapter.gains
    assert adapter.memory.recall(3000.0).gains == second and adapter.memory.recall(3000.0).fitness == 850.0
    assert events[1]["reason"] == "done" and events[1]["fitness"] == 850.0
    assert adapter.window_finished(20.0, 3000.0, 5.0, 860.0) == []  # the incumbent runs on


def test_a_change_during_the_refinement_stops_it():
    adapter, _ = refining()
    adapter.window_finished(14.0, 3000.0, 5.0, 900.0)
    events = adapter.observe(14.5, 500.0)
    kinds = [e["kind"] for e in events]
    assert kinds == ["change_detected", "refine_finished", "retuned"]
    assert events[1]["reason"] == "change_detected"
    assert adapter.refinement is None
    assert [e["kind"] for e in adapter.window_finished(16.0, 500.0, 5.0, 2000.0)] == ["gains_applied"]


def test_refused_particles_never_reach_the_loop():
    only_known = lambda gains, k_lo, k_hi: verdict(gains, k_lo, k_hi, accepted=gains in (GAINS_A, GAINS_B))  # noqa: E731
    adapter, _ = refining(windows=2, gate=only_known)
    events = adapter.window_finished(14.0, 3000.0, 5.0, 900.0)
    assert [e["kind"] for e in events] == ["refine_started", "refine_refused"]
    assert adapter.gains == GAINS_B
    events = adapter.window_finished(16.0, 3000.0, 5.0, 900.0)
    assert [e["kind"] for e in events] == ["refine_refused"]
    assert [e["kind"] for e in adapter.window_finished(18.0, 3000.0, 5.0, 900.0)] == ["refine_finished"]
    assert adapter.gains == GAINS_B


def test_the_refinement_is_deterministic_given_the_seed():
    def trials(seed):
        adapter, _ = refining(windows=3, seed=seed)
        gains = [adapter.window_finished(14.0, 3000.0, 5.0, 900.0)[-1]["gains"]]
        for t in (16.0, 18.0):
            gains.append(adapter.window_finished(t, 3000.0, 5.0, 950.0)[-1]["gains"])
        return gains

    assert trials(3) == trials(3) != trials(4)


@pytest.mark.parametrize("after_recall", [False, True])
def test_recalled_gains_are_refined_only_when_asked(after_recall):
    settings = AdaptationSettings(refine_windows=2, refine_after_recall=after_recall)
    memory = GainMemory([entry(GAINS_B, 2400.0, 3750.0, 3000.0)])
    adapter = Adapter(memory, FakeTuner([]), FakeGate(), None, settings)
    adapter.begin(GAINS_A, 1000.0)
    assert adapter.window_finished(2.0, 1000.0, 5.0, 1100.0) == []  # the initial gains: not refined
    assert [e["kind"] for e in adapter.observe(10.5, 3000.0)] == ["change_detected", "recalled"]
    assert [e["kind"] for e in adapter.window_finished(12.0, 3000.0, 5.0, 1500.0)] == ["gains_applied"]
    kinds = [e["kind"] for e in adapter.window_finished(14.0, 3000.0, 5.0, 900.0)]
    assert kinds == (["refine_started", "refine_trial"] if after_recall else [])


def test_no_refinement_when_it_is_off():
    adapter, _ = refining(windows=0)
    assert adapter.window_finished(14.0, 3000.0, 5.0, 900.0) == []
    assert adapter.gains == GAINS_B


# --- commands and the goal run ------------------------------------------------------------------


@pytest.mark.slow
def test_simulate_csv_matches_simulate_gains(tmp_path, capsys):
    from rtforce.cli.main import main

    csv_file = tmp_path / "gains.csv"
    csv_file.write_text("\ufeffmass,spring,damper\n0.01,0.1,9.263\n1,2,50\n", encoding="utf-8")
    assert (
        main(["simulate", "--csv", str(csv_file), "--duration", "0.5", "--json", str(tmp_path / "a.json")])
        == 0
    )
    rows = json.loads((tmp_path / "a.json").read_text())
    assert (
        main(["simulate", "--gains", "1,2,50", "--duration", "0.5", "--json", str(tmp_path / "b.json")]) == 0
    )
    single = json.loads((tmp_path / "b.json").read_text())
    assert len(rows) == 2 and rows[1] == single and rows[0] != rows[1]


@pytest.mark.slow
def test_the_60_s_goal_run(tmp_path):
    """1000 -> 3000 at 10 s -> 500 at 24 s -> 1000 at 40 s, noise on, unknown to the controller."""
    from benchmarks.bench_adaptation import goal_figures, offline_optimum
    from rtforce.adaptive_run import run_adaptive
    from rtforce.core.config import load_config

    config = load_config("configs/adaptation-demo.toml")
    assert config.model.k_env == 1000.0 and config.sensor.force_noise_std == 0.02
    run = run_adaptive(config, 60.0, seed=config.pso.seed)
    assert max(w["max_excursion_beyond_band_after_entry"] for w in run.windows) == 0.0
    optimum = {k: offline_optimum(config, k) for k in (500.0, 1000.0, 3000.0)}
    figures = goal_figures(run, config, optimum)
    assert [f["k_true"] for f in figures] == [3000.0, 500.0, 1000.0]
    for fig in figures:
        assert fig["detected_after_s"] is not None and fig["detected_after_s"] <= 0.5
        assert fig["applied_by_next_window"] and fig["interval_contains_truth"]
        assert fig["vs_offline_best_repeated_pct"] <= 10.0  # the offline optimum a loop reproduces
    assert [f["how"] for f in figures] == [["retuned"], ["retuned"], ["recalled"]]
    for fig in figures[:2]:  # each re-tune is refined on the loop
        assert fig["refinement"]["refine_trial"] >= 1
        assert fig["best_after"] <= fig["first_after"]
    refined = [e for e in run.events if e["kind"] == "refined"]
    assert all(e["fitness"] < e["incumbent_fitness"] for e in refined)
    payload = run.to_json()
    json.dumps(payload, allow_nan=False)
    assert abs(payload["k_env_estimate"] - 1000.0) < 10.0


@pytest.mark.slow
def test_simulate_adapt_writes_windows_events_and_the_memory_it_recalls_next_time(tmp_path, capsys):
    from rtforce.cli.main import main

    memory, out = tmp_path / "memory.json", tmp_path / "run.json"
    argv = ["simulate", "--adapt", "--duration", "4", "--memory", str(memory), "--json", str(out)]
    assert main(argv) == 0
    first = json.loads(out.read_text())
    assert set(first) == {"k_env_estimate", "windows", "events"}
    assert [w["t_start"] for w in first["windows"]] == [0.0, 2.0]
    assert set(first["windows"][0]) == {
        "t_start", "k_true", "k_estimate", "k_estimate_std", "gains", "fitness",
        "max_excursion_beyond_band_after_entry",
    }  # fmt: skip
    assert [e["kind"] for e in first["events"]] == ["certified", "gains_applied"]
    assert load_memory(memory).recall(1000.0).gains == GAINS_A
    assert main(argv) == 0
    assert [e["kind"] for e in json.loads(out.read_text())["events"]] == ["recalled", "gains_applied"]


@pytest.mark.slow
def test_hil_adapt_in_lockstep_is_simulate_adapt_sample_by_sample(tmp_path):
    """The spring stiffens at a window boundary: the live loop's adapter decides what the
    simulator's does (the re-tune, then a refining particle on the loop), and the loop measures
    what the simulator computes, sample by sample."""
    from rtforce.adaptive_run import json_ready, run_adaptive
    from rtforce.core.config import load_config
    from tests.hil_support import WIRE_TOML, read_report, read_traces, rtforce

    config_file = tmp_path / "adapt.toml"
    noisy = WIRE_TOML.replace("[sensor]\n", "[sensor]\nforce_noise_std = 0.02\n")
    config_file.write_text(noisy + "[plant]\nk_env_schedule = [[2.0, 3000.0]]\n")
    out = tmp_path / "run"
    result = rtforce("hil", "--mode", "lockstep", "--adapt", "--duration", "8", "--bus", "hub",
                     "--report", str(out), "--config", str(config_file), timeout=900)  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = read_report(out)
    offline = run_adaptive(load_config(config_file), 8.0, seed=load_config(config_file).pso.seed)
    assert [e["kind"] for e in report["events"]] == [e["kind"] for e in offline.events]
    assert {"retuned", "refine_trial"} <= {e["kind"] for e in report["events"]}
    assert report["events"] == json_ready(offline.events)
    assert report["windows"] == offline.windows
    traces = read_traces(out)
    tracked = traces["segment"] == "evaluate"
    np.testing.assert_array_equal(traces["force"][tracked], offline.traces.force[0])
    np.testing.assert_array_equal(traces["k_estimate"][tracked], offline.traces.k_estimate[0])
