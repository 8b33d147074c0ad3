"""Real-time checks that a host stall can pre-empt: retry, then skip naming what was seen.

A shared, virtualised machine freezes every process now and then (docs/timing.md). A real-time
run can then stop safely (a named trip) before the check under test was made. Such a run is
never a pass: the test retries, and when every attempt stalled it skips with a reason that
starts with ``host stall:`` and names, per attempt, the trip and the longest gap of a node's
own loop before it. tests/conftest.py counts these skips at the end of the session.

Use::

    def attempt(i: int) -> dict | StallSeen:
        report = run_it(tmp_path / f"run{i}")
        if report["faults"]:
            assert report["faults"][0]["fault"] in STALL_TRIPS   # any other stop fails
            return seen_in_hil_report(report)
        return report                                          # the check can be made on it

    report = retry_while_stalled(attempt, check="tracking against the simulator")
    assert ...  # the check, only on a run that reached it
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import NoReturn, TypeVar

import pytest

HOST_STALL = "host stall"
"""The first words of every skip made here (``host stall: ...``); tests/conftest.py counts them."""

STALL_WINDOW_NS = 1_000_000_000
"""How far before a stop a node's gap is looked for: the trips a stall causes come within ms."""

STALL_TRIPS = ("force_timeout", "plant_watchdog", "comm_quality", "band_excursion", "sensor_fault")
"""The trips a frozen host can cause on its own: a peer silent for the timeout, too small a share of
fresh frames, a force pushed past the band while the command waited, a reading that had no time
to move while the commands pushed. Any other stop is a failure, never a stall."""

T = TypeVar("T")


@dataclass(frozen=True)
class StallSeen:
    """What one attempt showed instead of the check: how it ended (``outcome``, e.g. "stopped on
    force_timeout (...)"), and whose loop stalled.

    ``gap_ms`` is the longest gap between two wakes of ``node``'s own loop (ms), in the second
    before a stop; None when no node recorded one (then the hub or the scheduler was late)."""

    outcome: str
    node: str | None = None
    gap_ms: float | None = None

    def describe(self) -> str:
        if self.node is None or self.gap_ms is None:
            return f"{self.outcome}, no gap of a node's own loop recorded"
        return f"{self.outcome}, the {self.node} stalled for {self.gap_ms:.1f} ms"


def longest_gap(
    stalls_by_node: Mapping[str, Sequence[Sequence[float]]], stopped_ns: int | None
) -> tuple[str | None, float | None]:
    """The node with the longest recorded gap (``StallLog.to_list()``: ``[[end_ns, gap_ms], ...]``)
    that overlaps the second before ``stopped_ns`` (any time when that is unknown): (node, ms)."""
    best: tuple[str | None, float | None] = (None, None)
    for node, stalls in stalls_by_node.items():
        for end_ns, gap_ms in stalls:
            started_ns = end_ns - gap_ms * 1e6
            recent = stopped_ns is None or (
                end_ns >= stopped_ns - STALL_WINDOW_NS and started_ns <= stopped_ns
            )
            if recent and (best[1] is None or gap_ms > best[1]):
                best = (node, float(gap_ms))
    return best


def seen_in_hil_report(report: Mapping) -> StallSeen:
    """What an ``rtforce hil`` report.json shows: the first trip with its reason (and the run's
    own diagnosis, ``host_stall``, when it made one), or "completed"; and the longest gap (before
    the stop, or anywhere in a completed run)."""
    stopped_ns = None
    if report.get("faults"):
        first = report["faults"][0]
        outcome = f"stopped on {first['fault']} ({first.get('reason', '')})"
        stopped_ns = report.get("controller_stopped_ns")
    else:
        outcome = "completed"
    if report.get("host_stall"):
        outcome += f"; the run says: {report['host_stall']}"
    node, gap_ms = longest_gap(
        {
            "controller": report.get("controller_stalls", []),
            "plant emulator": report.get("plant", {}).get("stalls", []),
        },
        stopped_ns,
    )
    return StallSeen(outcome, node, gap_ms)


def seen_in_controller_run(
    fault: str, reason: str, stalls: Sequence[Sequence[float]] = (), stopped_ns: int | None = None
) -> StallSeen:
    """What an in-process controller run showed: its trip and the longest gap of its own loop."""
    node, gap_ms = longest_gap({"controller": stalls}, stopped_ns)
    return StallSeen(f"stopped on {fault} ({reason})", node, gap_ms)


def seen_in_loop_statistics(fault: str, reason: str, loop: Mapping) -> StallSeen:
    """When only loop statistics are known (the gateway's status): the latest wake's period error
    stands for the gap (``period_error_us.max`` plus the nominal period, in ms)."""
    error_us = (loop.get("period_error_us") or {}).get("max")
    rate_hz = loop.get("rate_hz")
    outcome = f"stopped on {fault} ({reason})"
    if error_us is None or not rate_hz:
        return StallSeen(outcome)
    return StallSeen(outcome, "controller", error_us / 1e3 + 1e3 / rate_hz)


def skip_for_stall(check: str, seen: Sequence[StallSeen]) -> NoReturn:
    """Skip the test: ``check`` could not be made because each of the runs in ``seen`` stalled."""
    attempts = "; ".join(f"run {i + 1}: {s.describe()}" for i, s in enumerate(seen))
    pytest.skip(f"{HOST_STALL}: {check} could not be made in {len(seen)} run(s): {attempts}")


def retry_while_stalled(attempt: Callable[[int], T | StallSeen], *, check: str, attempts: int = 3) -> T:
    """``attempt(i)`` for i = 0, 1, ... until one returns a result that is not a StallSeen; that
    result. After ``attempts`` stalled runs, skip naming each (never return without a result)."""
    if attempts < 1:
        raise ValueError(f"attempts must be at least 1, not {attempts}")
    seen: list[StallSeen] = []
    for i in range(attempts):
        outcome = attempt(i)
        if not isinstance(outcome, StallSeen):
            return outcome
        seen.append(outcome)
    skip_for_stall(check, seen)


def is_host_stall_skip(reason: str) -> bool:
    """Whether a skip's reason (as pytest reports it, "Skipped: ..." or bare) is one of ours."""
    return reason.removeprefix("Skipped: ").startswith(f"{HOST_STALL}:")
