"""Multi-process HIL: hub/vcan, plant emulator, controller and supervisor as separate processes."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from rtforce.core.config import Config, load_config
from rtforce.simulate import simulate
from rtforce.system import build_system
from rtforce.tune import tune_offline
from tests.hil_support import WIRE_TOML, cantools_decode, read_report, read_traces, rtforce
from tests.stall_support import STALL_TRIPS, StallSeen, retry_while_stalled, seen_in_hil_report
from tests.vcan_support import VCAN_CHANNEL, requires_vcan

# The same tests run over every multi-process bus this machine offers: the python-can-remote
# hub always, SocketCAN when the vcan interface exists (natively, or in the CI VM).
BUSES = [
    pytest.param("hub", id="hub"),
    pytest.param(f"socketcan:{VCAN_CHANNEL}", id="vcan", marks=list(requires_vcan)),
]

PAPER = "0.01,0.1,9.263"
PAPER_GAINS = (0.01, 0.1, 9.263)


@contextlib.contextmanager
def candump_capture(path: Path) -> Iterator[Path]:
    """``candump -L`` of the vcan channel into ``path`` while the block runs (can-utils' view)."""
    with path.open("w") as handle:
        dump = subprocess.Popen(["candump", "-L", VCAN_CHANNEL], stdout=handle)
        try:
            time.sleep(0.5)
            yield path
            time.sleep(0.5)
        finally:
            dump.send_signal(signal.SIGINT)
            dump.wait(10)


@pytest.mark.parametrize("bus", BUSES)
@pytest.mark.slow
def test_lockstep_matches_the_simulator_sample_by_sample(bus, tmp_path):
    config_file = tmp_path / "wire.toml"
    config_file.write_text(WIRE_TOML)
    out = tmp_path / "run"
    seconds = 2.0 if bus == "hub" else 0.4  # the CI VM emulates its CPU: keep its run short
    on_socketcan = bus.startswith("socketcan:")
    # the emulated VM also skips the plot (matplotlib's import and its font cache there: tens of s)
    no_plot = ["--no-plot"] if on_socketcan else []
    with candump_capture(tmp_path / "candump.log") if on_socketcan else contextlib.nullcontext() as capture:
        result = rtforce("hil", "--bus", bus, "--mode", "lockstep", "--gains", PAPER,
                         "--duration", str(seconds), "--report", str(out), "--config", str(config_file),
                         *no_plot, timeout=900, plot=not no_plot)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert (out / "force.png").exists() != bool(no_plot)
    if on_socketcan:  # the same run, as can-utils saw it on the wire, decodes with the DBC alone
        decoded = cantools_decode(capture)
        assert "Unknown frame id" not in decoded
        cycles = round(seconds * 1000)
        assert decoded.count("VoltageCommand(") >= cycles and decoded.count("ForceMeasurement(") >= cycles
    report = read_report(out)
    traces = read_traces(out)
    run = traces["segment"] == "run"
    assert run.sum() == round(seconds * 1000) == report["tracked_samples"]
    expected = simulate(build_system(load_config(config_file)), PAPER_GAINS, seconds)["traces"]
    np.testing.assert_array_equal(traces["force"][run], expected.force[0])
    np.testing.assert_array_equal(traces["command"][run], expected.command[0])
    assert report["cycles"] == report["samples"] == len(traces["force"])
    assert report["faults"] == []
    rejected = report["frames"]["rejected"]
    # nothing lost or damaged; a command re-sent because its answer was slow (the emulated VM)
    # is answered again, and the late first answer is then a duplicate: stale, at most one a re-send
    assert report["frames"]["lost"] == 0
    assert all(count == 0 for reason, count in rejected.items() if reason != "stale"), rejected
    assert rejected["stale"] <= report["frames"]["resent"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "toml, fault",
    [
        ("[hybrid]\nenabled = false\n", "band_excursion"),
        ("[hybrid]\nenabled = false\n[safety]\nband_excursion = 0.0\n", "sensor_fault"),
    ],
    ids=["band_excursion", "force_limit"],
)
def test_the_simulator_stops_where_the_lockstep_loop_stops(tmp_path, toml, fault):
    """An unstable particle (gate and hybrid layer off): the live loop's safety monitor trips,
    and ``simulate`` trips at the same cycle with the same fault and the same trace up to it."""
    gains = (0.01, 0.01, 1.0)
    config_file = tmp_path / "unsafe.toml"
    config_file.write_text(toml)
    out = tmp_path / "run"
    result = rtforce("hil", "--bus", "hub", "--mode", "lockstep", "--gains", "0.01,0.01,1", "--duration", "2",
                     "--report", str(out), "--config", str(config_file))  # fmt: skip
    assert result.returncode == 1, result.stderr
    report = read_report(out)
    traces = read_traces(out)
    sim = simulate(build_system(load_config(config_file)), gains, 2.0)
    stop = sim["stop"]
    assert report["faults"][0]["fault"] == stop.fault.name == fault
    assert report["cycles"] == len(traces["force"]) == len(sim["traces"].force[0]) == stop.sample + 1
    np.testing.assert_array_equal(traces["force"], sim["traces"].force[0])
    np.testing.assert_array_equal(traces["command"], sim["traces"].command[0])
    assert report["fitness"] == pytest.approx(float(sim["metrics"]["fitness"]), rel=1e-12)


@pytest.mark.slow
def test_lockstep_agrees_within_the_frame_quantization_when_the_simulator_ignores_the_wire(tmp_path):
    """Sensor and command resolutions 0: only the frames quantize (1e-4 N, 1e-6 rad, 1 mV)."""
    config_file = tmp_path / "no-wire.toml"
    config_file.write_text(
        "[sensor]\nforce_resolution = 0.0\nposition_resolution = 0.0\n[drive]\ncommand_resolution = 0.0\n"
    )
    out = tmp_path / "run"
    result = rtforce("hil", "--mode", "lockstep", "--gains", PAPER, "--duration", "2",
                     "--report", str(out), "--config", str(config_file))  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = read_report(out)
    config = load_config(config_file)
    sim = simulate(build_system(config), PAPER_GAINS, 2.0)
    assert report["fitness"] == pytest.approx(sim["metrics"]["fitness"], rel=2e-3)
    assert report["max_excursion_beyond_band_after_entry"] == 0.0
    traces = read_traces(out)
    run = traces["segment"] == "run"
    assert np.max(np.abs(traces["force"][run] - sim["traces"].force[0])) < 0.05  # N, far below the band


@pytest.mark.slow
def test_lockstep_with_the_default_config_is_the_simulation(tmp_path):
    """The default configuration models the wire's resolution: no difference at all."""
    out = tmp_path / "run"
    result = rtforce("hil", "--mode", "lockstep", "--gains", PAPER, "--duration", "1", "--report", str(out))
    assert result.returncode == 0, result.stderr
    traces = read_traces(out)
    run = traces["segment"] == "run"
    sim = simulate(build_system(Config()), PAPER_GAINS, 1.0)["traces"]
    np.testing.assert_array_equal(traces["force"][run], sim.force[0])
    np.testing.assert_array_equal(traces["k_estimate"][run], sim.k_estimate[0])
    assert read_report(out)["k_env_estimate"] == traces["k_estimate"][-1]


def _host_stalls_ms(report: dict, min_ms: float) -> list[float]:
    """The gaps of either node's own wakes of at least ``min_ms`` before the controller stopped."""
    stop = report["controller_stopped_ns"]
    both = report["controller_stalls"] + report.get("plant", {}).get("stalls", [])
    return [gap for end, gap in both if gap >= min_ms and end - gap * 1e6 <= stop]


@pytest.mark.slow
def test_realtime_run_uses_separate_processes_and_tracks_like_the_simulator(tmp_path):
    """1 kHz real time over the default bus (the private local bus here; vcan: see
    test_vcan_system, at a low rate for the VM). The tracking is compared on a run neither node's
    host stalled in (5 ms or more): a stall holds 0 V for its length and the force lags, which no
    tolerance of the loop's own should absorb. (The opt-in hub's round trip is longer than a
    period: nearly every command is latched a tick late there, docs/safety.md.)"""
    expected = simulate(build_system(Config()), PAPER_GAINS, 4.0)["metrics"]

    def attempt(i: int) -> dict | StallSeen:
        out = tmp_path / f"rt{i}"
        result = rtforce("hil", "--duration", "4", "--gains", PAPER, "--report", str(out))
        report = read_report(out)
        pids = {pid for pid in report["processes"].values() if pid}
        assert len(pids) >= 3 and os.getpid() not in pids
        if result.returncode != 0:  # a host stall may stop the run: then it must have stopped safely
            assert report["faults"], result.stderr
            assert report["faults"][0]["fault"] in STALL_TRIPS, result.stderr
            return seen_in_hil_report(report)
        assert report["tracked_samples"] == 4000
        assert report["loop"]["cycles"] > 0 and report["loop"]["period_error_us"]["p50"] is not None
        if _host_stalls_ms(report, min_ms=5.0):
            return seen_in_hil_report(report)
        return report

    report = retry_while_stalled(attempt, check="the tracking of a run free of host stalls")
    # timing tolerance: late frames (0 V held) and commands that miss a drive tick
    assert report["fitness"] == pytest.approx(expected["fitness"], rel=0.25)


@pytest.mark.slow
def test_lockstep_online_tuning_matches_the_offline_tuner(tmp_path):
    """Chained evaluation (the default): the online learning period and the offline tuner agree
    exactly, gate included. 6 x 4 particles: enough windows that end away from rest, where a
    rebase on the wrong sample at a window boundary shows."""
    config_file = tmp_path / "tune.toml"
    config_file.write_text(WIRE_TOML + '[pso]\nparticles = 6\niterations = 4\nevaluation = "chained"\n')
    out = tmp_path / "tune"
    result = rtforce("hil", "--mode", "lockstep", "--tune", "--seed", "1",
                     "--report", str(out), "--config", str(config_file))  # fmt: skip
    assert result.returncode == 0, result.stderr
    online = read_report(out)["tune"]
    config = load_config(config_file)
    from rtforce.stability import make_gate_screen

    offline = tune_offline(build_system(config), seed=1, screen=make_gate_screen(config))
    assert online["particles_evaluated"] == offline.evaluations == 24
    assert online["rejected"] == offline.rejected
    assert online["history"] == offline.history
    assert online["best_fitness"] == offline.best_fitness


@pytest.mark.slow
def test_bus_log_decodes_with_cantools_and_equals_the_traces(tmp_path):
    out = tmp_path / "run"
    assert rtforce("hil", "--mode", "lockstep", "--duration", "0.5", "--report", str(out)).returncode == 0
    decoded = cantools_decode(out / "bus.log")
    lines = [line for line in decoded.splitlines() if "#" in line or "::" in line]
    assert lines and all("Unknown frame id" not in line for line in decoded.splitlines())
    # a lockstep command re-sent after a late answer is the very same frame, and the plant's
    # repeated answer carries the same sample: each counts once
    voltages, forces = _wire_samples(out / "bus.log")
    traces = read_traces(out)
    n = len(traces["command"])
    assert len(voltages) >= n
    np.testing.assert_allclose(voltages[:n], np.round(traces["command"] / 1e-3) * 1e-3, atol=5e-7)
    # the plant repeats its first sample until the first command arrives: find where the run starts
    decoded_forces = np.array(forces)
    starts = [
        i
        for i in range(len(forces) - n + 1)
        if np.allclose(decoded_forces[i : i + n], traces["force"], atol=5e-9)
    ]
    assert starts, "the force trace does not appear in the bus log"


def _wire_samples(log) -> tuple[list[float], list[float]]:
    """Commanded voltages and measured forces in bus.log, re-sent frames and repeated answers once."""
    from bus.codec import FrameCodec

    codec = FrameCodec()
    command, measurement = codec.message("VoltageCommand"), codec.message("ForceMeasurement")
    voltages, forces = [], []
    last_command = last_sample = None
    for msg in can.LogReader(str(log)):
        if msg.arbitration_id == command.frame_id:
            if bytes(msg.data) != last_command:
                voltages.append(command.decode(bytes(msg.data))["voltage_cmd"])
            last_command = bytes(msg.data)
        elif msg.arbitration_id == measurement.frame_id:
            signals = measurement.decode(bytes(msg.data))
            sample = (signals["force"], signals["position"], signals["applied_command_counter"])
            if sample != last_sample:
                forces.append(signals["force"])
            last_sample = sample
    return voltages, forces


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["hil", "--bus", "nosuch:x"], "nosuch"),
        (["hil", "--bus", "remote:ws://127.0.0.1:1/", "--duration", "1"], "hub"),
        (["hil", "--dbc", "/nonexistent.dbc"], "DBC"),
        (["hil", "--dbc", "MALFORMED"], "DBC"),
        (["hil", "--gains", "1,2"], "--gains"),
        (["hil", "--bus", "udp_multicast:x"], "udp_multicast"),
        (["hil", "--bus", "virtual:x"], "in-process"),
    ],
)
@pytest.mark.slow
def test_bad_input_gives_one_clear_message_and_exit_2(args, fragment, tmp_path):
    if "MALFORMED" in args:
        bad = tmp_path / "bad.dbc"
        bad.write_text('VERSION "x"\nBO_ nonsense here\n')
        args = [str(bad) if a == "MALFORMED" else a for a in args]
    result = rtforce(*args, "--report", str(tmp_path / "x"), timeout=60)
    assert result.returncode == 2, result.stderr
    assert fragment in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow
def test_controller_alone_goes_safe_when_no_plant_answers(tmp_path):
    from bus.hub import Hub

    with Hub() as hub:
        result = rtforce("control", "--bus", hub.spec, "--duration", "1", timeout=60)
    assert result.returncode == 1
    assert "force_timeout" in result.stderr and "Traceback" not in result.stderr


def _stopped_report(fault: str, plant_stalls: list, controller_stalls: list) -> dict:
    return {
        "mode": "realtime",
        "faults": [{"source": "controller", "fault": fault, "reason": "r"}],
        "controller_stopped_ns": 1_000_000_000,
        "controller_stalls": controller_stalls,
        "plant": {"stalls": plant_stalls},
    }


def test_a_stop_caused_by_a_host_stall_is_named_and_a_bus_fault_is_not():
    from rtforce.hil import host_stall

    config = Config()  # 1 kHz, force timeout and drive watchdog 10 periods (10 ms)
    plant_froze = _stopped_report("force_timeout", [[1_002_000_000, 40.0]], [])
    assert "plant emulator's own ticks stopped for 40.0 ms" in host_stall(plant_froze, config)
    # the same trip with the plant ticking (frames lost on the bus): no host stall to name
    assert host_stall(_stopped_report("force_timeout", [[700_000_000, 40.0]], []), config) is None
    controller_froze = _stopped_report("plant_watchdog", [], [[950_000_000, 30.0]])
    assert "controller's own loop stopped for 30.0 ms" in host_stall(controller_froze, config)
    assert host_stall(_stopped_report("sensor_fault", [[1_002_000_000, 40.0]], []), config) is None
    assert host_stall({**plant_froze, "mode": "lockstep"}, config) is None
