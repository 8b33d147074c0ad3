"""``[plant] k_env_schedule`` on the run's profile clock: the firmware's schedule clock, the plant
node's pipe that carries it, and what ``rtforce hil`` tells the plant from the controller's results."""

from __future__ import annotations

import os

import numpy as np

from firmware_model.firmware import DriveFirmware
from firmware_model.node import ProfileClock
from rtforce import hil
from rtforce.core.config import Config
from rtforce.core.physics import configured_plant
from rtforce.protocol import Segment, SegmentResult

WINDOW = 2000  # samples of one evaluation window at 1 kHz
SCHEDULE = ((2.0, 3000.0), (3.5, 500.0))  # s: at a window boundary, and inside the second window


def _firmware() -> DriveFirmware:
    return DriveFirmware(
        configured_plant(Config()),
        k_env=1000.0,
        k_env_schedule=SCHEDULE,
        voltage_limit=12.0,
        slew_per_tick=1e9,
        watchdog_periods=10**9,
    )


def _ticks(fw: DriveFirmware, n: int) -> list[float]:
    """The stiffness after each of ``n`` ticks (N/rad)."""
    out = []
    for _ in range(n):
        fw.tick()
        out.append(fw.k_env_now())
    return out


def test_without_a_profile_clock_the_schedule_runs_on_the_firmware_own_samples() -> None:
    fw = _firmware()
    k = _ticks(fw, 5000)
    assert k[1998] == 1000.0 and k[1999] == 3000.0  # tick 2000 is sample 2000 = 2.0 s
    assert k[3498] == 3000.0 and k[3499] == 500.0
    assert fw.k_env_changes == [[2000, 2000, 3000.0], [3500, 3500, 500.0]]


def test_the_profile_clock_is_held_until_told_and_stops_at_the_end_of_each_window() -> None:
    fw = _firmware()
    fw.hold_profile_clock()
    assert set(_ticks(fw, 3000)) == {1000.0}  # start-up: the profile has not begun
    fw.follow_profile(0, WINDOW)
    k = _ticks(fw, WINDOW - 1)
    assert set(k) == {1000.0} and fw.schedule_sample() == WINDOW - 1
    assert _ticks(fw, 1) == [3000.0]  # the window's end reaches the change at 2.0 s
    assert set(_ticks(fw, 5000)) == {3000.0} and fw.schedule_sample() == WINDOW  # the rest
    fw.follow_profile(WINDOW + 100, 2 * WINDOW)  # the next window, heard 100 samples in
    k = np.array(_ticks(fw, WINDOW))
    assert fw.schedule_sample() == 2 * WINDOW
    assert np.count_nonzero(k == 3000.0) == 3500 - (WINDOW + 100) - 1
    assert fw.k_env_changes[-1][1:] == [3500, 500.0]


def test_the_profile_clock_never_goes_back() -> None:
    fw = _firmware()
    fw.hold_profile_clock()
    fw.follow_profile(100, WINDOW)
    _ticks(fw, 50)
    fw.follow_profile(120, WINDOW)  # a late report: behind where the clock already is
    assert fw.schedule_sample() == 150
    fw.follow_profile(400, WINDOW)
    assert fw.schedule_sample() == 400


def test_the_plant_node_reads_the_clock_from_its_pipe_without_blocking() -> None:
    fw = _firmware()
    read_end, write_end = os.pipe()
    try:
        clock = ProfileClock(read_end, fw)
        clock.poll()  # nothing yet: returns at once
        assert clock.to_dict() == {"reports": 0, "bad_lines": 0, "at": 0}
        os.write(write_end, b"10 2000\nnot a clock\n25 20")
        clock.poll()
        assert clock.to_dict() == {"reports": 1, "bad_lines": 1, "at": 10}
        os.write(write_end, b"00\n")  # the rest of a line split between two reads
        clock.poll()
        assert clock.to_dict() == {"reports": 2, "bad_lines": 1, "at": 25}
        os.close(write_end)
        write_end = -1
        clock.poll()  # the writer is gone: the clock keeps its course
        _ticks(fw, 5)
        assert fw.schedule_sample() == 30
    finally:
        os.close(read_end)
        if write_end >= 0:
            os.close(write_end)


def _result(kind: str, tag: int, samples: int, handed: int, final: bool) -> SegmentResult:
    zeros = np.zeros(handed)
    return SegmentResult(
        Segment(kind, (0.01, 0.1, 9.263), samples, tag), 0, zeros, zeros, zeros, zeros, zeros, zeros, final
    )


def test_hil_tells_the_plant_the_profile_time_from_the_run_and_evaluate_segments_only(monkeypatch) -> None:
    told: list[tuple[int, int]] = []
    monkeypatch.setattr(hil, "tell_profile_clock", lambda _plant, at, end: told.append((at, end)) or True)
    clock = hil._ProfileClock(plant=None)
    results = [
        _result("hold", -1, 1000, 1000, True),  # the rest before the first window
        _result("evaluate", 1, WINDOW, 500, False),
        _result("evaluate", 1, WINDOW, 1500, True),
        _result("hold", -1, 1000, 500, False),  # the rest while the adapter decides
        _result("settle", 2, 300, 300, True),
        _result("evaluate", 3, WINDOW, 600, False),
    ]
    for result in results:
        clock.heard(result)
    # the end of a segment only with its final result: a boundary change waits for the loop
    assert told == [(500, WINDOW - 1), (WINDOW, WINDOW), (WINDOW + 600, 2 * WINDOW - 1)]
