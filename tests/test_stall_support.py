"""tests/stall_support.py: a stalled run is retried, then skipped naming what it saw, never passed;
and tests/conftest.py counts those skips at the end of the session."""

from __future__ import annotations

import pytest

from tests.conftest import host_stall_skips, pytest_terminal_summary
from tests.stall_support import (
    StallSeen,
    is_host_stall_skip,
    longest_gap,
    retry_while_stalled,
    seen_in_controller_run,
    seen_in_hil_report,
    seen_in_loop_statistics,
    skip_for_stall,
)

STOP_NS = 10_000_000_000


def _hil_report(controller_stalls: list, plant_stalls: list, **extra) -> dict:
    return {
        "faults": [{"source": "controller", "fault": "force_timeout", "reason": "no valid force frame"}],
        "controller_stopped_ns": STOP_NS,
        "controller_stalls": controller_stalls,
        "plant": {"stalls": plant_stalls},
        **extra,
    }


def test_the_first_run_that_is_not_stalled_is_returned_and_no_more_are_made():
    calls = []

    def attempt(i: int) -> str | StallSeen:
        calls.append(i)
        return StallSeen("stopped on force_timeout (r)") if i < 2 else f"result of run {i}"

    assert retry_while_stalled(attempt, check="tracking", attempts=4) == "result of run 2"
    assert calls == [0, 1, 2]


def test_every_run_stalled_is_a_skip_that_names_each_stall_never_a_pass():
    seen = [StallSeen("stopped on force_timeout (r)", "plant emulator", 41.5), StallSeen("completed")]
    with pytest.raises(pytest.skip.Exception) as skipped:
        retry_while_stalled(lambda i: seen[i], check="the tracking bound", attempts=2)
    reason = str(skipped.value)
    assert reason.startswith("host stall: the tracking bound could not be made in 2 run(s): ")
    assert "run 1: stopped on force_timeout (r), the plant emulator stalled for 41.5 ms" in reason
    assert "run 2: completed, no gap of a node's own loop recorded" in reason
    assert is_host_stall_skip(reason) and is_host_stall_skip(f"Skipped: {reason}")


def test_a_failure_inside_an_attempt_is_not_retried():
    calls = []

    def attempt(i: int) -> StallSeen:
        calls.append(i)
        raise AssertionError("stopped on a trip no stall can cause")

    with pytest.raises(AssertionError, match="no stall can cause"):
        retry_while_stalled(attempt, check="x")
    assert calls == [0]


def test_zero_attempts_is_refused():
    with pytest.raises(ValueError, match="at least 1"):
        retry_while_stalled(lambda i: "never called", check="x", attempts=0)


def test_only_gaps_in_the_second_before_the_stop_count_and_the_longest_wins():
    old = [STOP_NS - 3_000_000_000, 500.0]  # long, but over two seconds before the stop
    controller = [[STOP_NS - 200_000_000, 12.0], old]
    plant = [[STOP_NS + 30_000_000, 45.0]]  # began 15 ms before the stop, ended after it
    assert longest_gap({"controller": controller, "plant emulator": plant}, STOP_NS) == (
        "plant emulator",
        45.0,
    )
    assert longest_gap({"controller": controller}, None) == ("controller", 500.0)  # stop unknown: any
    assert longest_gap({"controller": [old], "plant emulator": []}, STOP_NS) == (None, None)


def test_a_hil_report_names_the_trip_the_runs_own_diagnosis_and_the_stalled_node():
    report = _hil_report(
        [[STOP_NS - 5_000_000, 8.0]], [[STOP_NS - 1_000_000, 30.0]], host_stall="plant froze"
    )
    seen = seen_in_hil_report(report)
    assert seen == StallSeen(
        "stopped on force_timeout (no valid force frame); the run says: plant froze", "plant emulator", 30.0
    )
    assert seen_in_hil_report(_hil_report([], [])).node is None
    # a completed run: a gap anywhere in it counts (the run had no stop to look before)
    completed = {**_hil_report([[STOP_NS - 3_000_000_000, 60.0]], []), "faults": []}
    assert seen_in_hil_report(completed) == StallSeen("completed", "controller", 60.0)


def test_an_in_process_run_and_the_gateways_loop_statistics_name_the_controllers_gap():
    seen = seen_in_controller_run("comm_quality", "q", [[STOP_NS, 7.0]], STOP_NS)
    assert (seen.node, seen.gap_ms) == ("controller", 7.0)
    loop = {"rate_hz": 200.0, "period_error_us": {"max": 20_000.0}}
    assert seen_in_loop_statistics("force_timeout", "r", loop).gap_ms == pytest.approx(25.0)  # 5 + 20 ms
    assert seen_in_loop_statistics("force_timeout", "r", {"period_error_us": None}).gap_ms is None


class _Terminal:
    def __init__(self, skipped: list) -> None:
        self.stats = {"skipped": skipped}
        self.lines: list[str] = []

    def write_sep(self, sep: str, title: str, **_) -> None:
        self.lines.append(title)

    def write_line(self, line: str, **_) -> None:
        self.lines.append(line)


def _skip_report(nodeid: str, reason: str) -> pytest.TestReport:
    return pytest.TestReport(
        nodeid, ("t.py", 1, nodeid), {}, "skipped", ("t.py", 1, f"Skipped: {reason}"), "call"
    )


def test_the_session_summary_counts_only_the_host_stall_skips():
    with pytest.raises(pytest.skip.Exception) as stalled:
        skip_for_stall("the band", [StallSeen("stopped on force_timeout (r)", "controller", 9.0)])
    skipped = [_skip_report("t.py::a", str(stalled.value)), _skip_report("t.py::b", "no vcan0 here")]
    assert [r.nodeid for r in host_stall_skips(skipped)] == ["t.py::a"]
    terminal = _Terminal(skipped)
    pytest_terminal_summary(terminal, pytest.ExitCode.OK, None)
    assert terminal.lines[0] == "host stalls: 1 test(s) skipped, their check not made"
    assert terminal.lines[1].startswith("t.py::a: host stall: the band could not be made in 1 run(s)")
    assert len(terminal.lines) == 2
    empty = _Terminal([])
    pytest_terminal_summary(empty, pytest.ExitCode.NO_TESTS_COLLECTED, None)
    assert empty.lines == [
        "host stalls: 0 test(s) skipped, their check not made",
        "no tests collected (pytest exit code 5): nothing was checked",
    ]
