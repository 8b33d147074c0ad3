"""The real-time loop under test: an injected stall, ``rtforce bench`` output, loose timing, bad input.

Timing on this shared, virtualised 2-core machine is noisy (other work, hypervisor stalls of
100-250 ms): nothing here asserts a tail percentile; bounds are loose, and a run that a machine
stall stopped safely is retried, then skipped naming the stall (tests/stall_support.py).
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import ClassVar

import pytest

from bus.transport import open_bus, vcan_available
from rtforce import drivers
from rtforce.bench import BUS_KINDS, BusTarget, parse_bus_argument, plant_on_thread
from rtforce.cli.main import main
from rtforce.controller_node import ControllerNode
from rtforce.core.config import load_config
from rtforce.core.runtime.scheduler import FixedRateScheduler
from tests.stall_support import retry_while_stalled, seen_in_controller_run

MS = 1_000_000
STALL_FAULTS = ("force_timeout", "plant_watchdog", "comm_quality", "sensor_fault")
BENCH_TOML = Path(__file__).resolve().parent.parent / "configs" / "shared-host.toml"
"""Trip thresholds raised so that machine stalls do not end the run (the timing is under test)."""


class RecordingScheduler(FixedRateScheduler):
    """The loop's own scheduler, recording each wake and the clock when the wait began."""

    instances: ClassVar[list[RecordingScheduler]] = []

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.waits: list[tuple[int, object]] = []
        self.grid: list[int] = []
        RecordingScheduler.instances.append(self)

    def wait_next(self):
        called_ns = time.monotonic_ns()
        timing = super().wait_next()
        self.waits.append((called_ns, timing))
        self.grid.append(self.deadline_ns(timing.index))  # the grid then (a re-phase moves it)
        return timing


@pytest.mark.slow
def test_a_5ms_stall_in_the_control_step_is_counted_and_skipped(monkeypatch):
    """ControllerNode at 1 kHz against the plant emulator (virtual bus, plant on a thread)."""
    monkeypatch.setattr(drivers, "FixedRateScheduler", RecordingScheduler)
    config = load_config(BENCH_TOML).with_values("loop", rate_hz=1000.0)
    stall_at = 400

    def attempt(i: int):
        RecordingScheduler.instances.clear()
        spec = f"virtual:test-stall-{os.getpid()}-{i}"
        bus = open_bus(spec)
        node = ControllerNode(config, bus, None, mode="realtime", gains=config.gains.initial, duration=1.0)
        law = node.loop.cycle

        def cycle_with_stall(*args, **kwargs):
            if node.loop.sample == stall_at:
                time.sleep(5e-3)  # inside the control step: exec_us sees it
            return law(*args, **kwargs)

        node.loop.cycle = cycle_with_stall
        try:
            with plant_on_thread(config, spec):
                report = node.run()
        finally:
            bus.shutdown()
        if report.fault in STALL_FAULTS:
            return seen_in_controller_run(report.fault, report.exit_reason, report.stalls, report.stopped_ns)
        return report

    report = retry_while_stalled(attempt, check="the skip-ahead after an injected 5 ms stall")
    assert report.fault == "none", report.exit_reason
    assert report.cycles == 1000

    (scheduler,) = RecordingScheduler.instances
    waits = scheduler.waits
    period = scheduler.period_ns
    # the cycle with sample k runs after wake k: the stalled one after waits[400]
    _, after_stall = waits[stall_at + 1]
    assert after_stall.missed >= 5  # deadlines that passed during the 5 ms are counted ...
    assert after_stall.period_error_ns >= 4 * MS
    for (called_ns, timing), on_grid in zip(waits, scheduler.grid, strict=True):
        assert timing.deadline_ns >= called_ns  # ... and never run late to catch up: skip-ahead
        assert timing.deadline_ns == on_grid  # on the grid
    for (_, previous), (_, current) in itertools.pairwise(waits):
        assert current.index == previous.index + 1 + current.missed
    assert scheduler.overruns == sum(t.missed for _, t in waits)
    assert report.loop["overruns"] == scheduler.overruns
    assert report.loop["exec_us"]["max"] >= 5000.0  # the stall is in the control step ...
    assert report.loop["cycle_us"]["max"] >= report.loop["exec_us"]["max"]  # ... and the cycle
    assert report.loop["exec_us"]["count"] == report.loop["cycle_us"]["count"] == 1000
    assert period == 1 * MS


# ------------------------------------------------------------------------------ rtforce bench
RUN_KEYS = {"rate_hz", "bus", "cycles", "overruns", "period_error_us", "exec_us", "rtt_us", "rt_policy"}


@pytest.fixture(scope="module")
def bench_output(tmp_path_factory) -> tuple[subprocess.CompletedProcess, dict, Path]:
    folder = tmp_path_factory.mktemp("bench")
    command = [
        sys.executable, "-m", "rtforce.cli.main", "bench", "--bus", "virtual,local,hub", "--rate", "1000",
        "--duration", "1", "--config", str(BENCH_TOML),
        "--json", str(folder / "bench.json"), "--plot", str(folder / "bench.png"),
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=240)
    assert "Traceback" not in result.stderr, result.stderr
    return result, json.loads((folder / "bench.json").read_text()), folder


@pytest.mark.slow
def test_bench_json_has_the_documented_keys(bench_output):
    result, document, folder = bench_output
    assert result.returncode in (0, 1), result.stderr
    assert [run["bus"] for run in document["runs"]] == ["virtual", "local", "hub"]
    assert document["loadavg_before"] is not None and document["host"]["cpus"]
    for run in document["runs"]:
        assert set(run) >= RUN_KEYS
        assert set(run["period_error_us"]) == {"p50", "p99", "p999", "max"}
        for name in ("exec_us", "rtt_us", "cycle_us"):
            assert set(run[name]) == {"p50", "p99", "max"}
        assert run["rate_hz"] == 1000.0
        assert run["rt_policy"] in ("SCHED_FIFO", "SCHED_OTHER")
        bare = run["bare_timer"]
        assert {"rate_hz", "cycles", "overruns", "period_error_us", "rt_policy"} <= set(bare)
        assert set(bare["period_error_us"]) == {"p50", "p99", "p999", "max"}
    assert document["runs"][0]["plant"].startswith("thread")  # labelled: shares the GIL
    assert document["runs"][1]["plant"].startswith("process")
    table = result.stdout
    assert "bare timer" in table and "virtual (plant thread)" in table and "load average" in table
    assert (folder / "bench.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_bench_timing_is_sane_on_a_loaded_machine(bench_output):
    """Loose bounds only (2 shared cores, hypervisor stalls): no tail percentile is asserted."""
    _, document, _ = bench_output
    for run in document["runs"]:
        assert run["fault"] == "none", run["exit_reason"]
        assert run["cycles"] == run["expected_cycles"] == 1000
        assert abs(run["period_error_us"]["p50"]) < 200.0
        assert run["exec_us"]["p50"] < 500.0  # goal <= 15 us; loose for the shared machine
        assert run["cycle_us"]["p50"] < 900.0
        assert 0.0 < run["rtt_us"]["p50"] < 20_000.0
        # skip-ahead: cycles + overruns track wall time (a stall is counted, not replayed)
        assert run["cycles"] + run["overruns"] <= 1.3 * run["wall_s"] * run["rate_hz"] + 50
        bare = run["bare_timer"]
        assert abs(bare["period_error_us"]["p50"]) < 100.0
        assert bare["cycles"] + bare["overruns"] >= 0.9 * bare["expected_cycles"]


# ------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--rate", "0"], "--rate"),
        (["--rate", "abc"], "--rate"),
        (["--rate", "1e9"], "--rate"),
        (["--rate", "1000", "nan"], "--rate"),
        (["--duration", "-1"], "--duration"),
        (["--duration", "inf"], "--duration"),
        (["--bus", "nosuch"], "--bus"),
        (["--bus", ""], "--bus"),
        (["--bus", "udp_multicast:x"], "udp_multicast"),
        (["--bus", "remote:ws://10.1.2.3:5/"], "loopback"),
        (["--bus", "nosuch:x"], "nosuch"),
        (["--plot", "out.jpg"], "--plot"),
        (["--config", "/nonexistent.toml"], "nonexistent"),
        (["--bus", "remote:ws://127.0.0.1:1/", "--duration", "0.1"], "hub"),  # no hub there
    ],
)
def test_bad_arguments_exit_2_with_one_line(args, fragment, capsys):
    assert main(["bench", *args]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err
    errors = [line for line in err.strip().splitlines() if not line.startswith("[bench] ")]
    assert len(errors) == 1 and errors[0].startswith("rtforce bench: error: "), err


@pytest.mark.skipif(vcan_available(), reason="vcan0 exists here")
def test_vcan_without_vcan0_is_a_usage_error(capsys):
    assert main(["bench", "--bus", "vcan"]) == 2
    assert "vcan0" in capsys.readouterr().err


def test_all_means_every_kind_available_here():
    kinds = [target.kind for target in parse_bus_argument("all")]
    assert kinds == ["virtual", "local", "hub", *(["vcan"] if vcan_available() else [])]
    assert set(kinds) <= set(BUS_KINDS)
    assert parse_bus_argument("hub,remote:ws://127.0.0.1:5") == [
        BusTarget("hub"),
        BusTarget("hub", "remote:ws://127.0.0.1:5/"),
    ]
    assert parse_bus_argument("virtual,virtual") == [BusTarget("virtual")]
