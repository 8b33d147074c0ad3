"""The pure safety monitor: each fault trips at its cycle, and what must not trip does not."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rtforce.core.config import Config
from rtforce.safety_monitor import FAULTS, SafetyMonitor, max_excursion_after_entry

STEP = 0.001  # V: the VoltageCommand frame's resolution
PUSH = 0.2  # N per sample under 1 V, for these tests (0.5 N in all takes three pushes)


def monitor_of(config: Config | None = None) -> SafetyMonitor:
    return SafetyMonitor(config or Config(), force_per_volt=PUSH, command_step=STEP)


def run(monitor: SafetyMonitor, cycles, *, command: float = 0.0) -> tuple[int, object]:
    """Feed (fresh, force, reference, latched) cycles; the cycle that tripped and its fault, or (-1, None)."""
    for k, (fresh, force, reference, latched) in enumerate(cycles):
        fault = monitor.check(fresh, force, 0.0, reference, latched)
        if fault is not None:
            return k, fault
        monitor.commanded(command)
    return -1, None


def fresh(forces, reference: float = 0.0, latched: bool = True):
    return [(True, f, reference, latched) for f in forces]


# ------------------------------------------------------------------ readings
def test_a_reading_beyond_the_force_limit_trips_in_its_cycle_and_is_recorded():
    limit = Config().safety.force_limit
    k, fault = run(monitor_of(), fresh([0.5 * limit, limit, -limit, 1.0001 * limit, 0.0]))
    assert k == 3 and fault.name == "sensor_fault" and "force_limit" in fault.reason
    assert fault.holds_reading
    assert run(monitor_of(), fresh([limit, -limit] * 50)) == (-1, None)  # at the limit: no fault


@pytest.mark.parametrize("force, position", [(math.nan, 0.0), (math.inf, 0.0), (1.0, math.nan)])
def test_a_non_finite_reading_trips_and_is_not_recorded(force, position):
    monitor = monitor_of()
    assert monitor.check(True, 1.0, 0.0, 0.0, False) is None
    fault = monitor.check(True, force, position, 0.0, True)
    assert fault.name == "sensor_fault" and "non-finite" in fault.reason and not fault.holds_reading


def test_a_reading_stuck_while_latched_commands_push_trips_at_the_third_push():
    # the command of cycle k acts over the interval ending at cycle k + 2's reading: the first
    # reading it should have moved is cycle 2's; three pushes of 0.2 N (>= 0.5 N) by cycle 4
    k, fault = run(monitor_of(), fresh([3.0] * 20), command=1.0)
    assert k == 4 and fault.name == "sensor_fault" and "stuck" in fault.reason and fault.holds_reading


def test_a_reading_is_not_stuck_when_nothing_should_have_moved_it():
    assert run(monitor_of(), fresh([3.0] * 50), command=0.0) == (-1, None)  # 0 V holds the force
    assert run(monitor_of(), fresh([3.0] * 50, latched=False), command=1.0) == (-1, None)  # not applied
    changing = [3.0 + 1e-4 * (k % 2) for k in range(50)]
    assert run(monitor_of(), fresh(changing), command=1.0) == (-1, None)
    # too little motion in all: 4 mV should move it 0.2 * 0.004 N a cycle, 0.04 N in 50 cycles
    assert run(monitor_of(), fresh([3.0] * 50), command=0.004) == (-1, None)


# ---------------------------------------------------------------------- band
def test_a_force_that_leaves_the_band_after_entering_it_trips_in_that_cycle():
    config = Config()
    band, limit = config.hybrid.band, config.safety.band_excursion
    ref = 10.0
    approach = [ref - 8.0 + 0.5 * k for k in range(13)]  # enters the band at 8 N from below
    readings = [*approach, ref + band + 0.99 * limit, ref - band - limit, ref + band + 1.01 * limit]
    k, fault = run(monitor_of(config), fresh(readings, reference=ref))
    assert k == len(readings) - 1 and fault.name == "band_excursion" and fault.holds_reading
    # far outside before entering is no fault; a new reference value starts over
    outside = (
        fresh([0.0] * 20, reference=ref) + fresh([ref] * 5, reference=ref) + fresh([0.0] * 5, reference=20.0)
    )
    assert run(monitor_of(config), outside) == (-1, None)
    off = monitor_of(config.with_values("safety", band_excursion=0.0))
    assert run(off, fresh([ref, ref + 50.0], reference=ref)) == (-1, None)


# ------------------------------------------------------------ communication
def test_the_force_timeout_trips_at_its_cycle_and_excused_cycles_do_not_count():
    config = Config()
    periods = config.runtime.force_timeout_periods
    missing = [(False, 0.0, 0.0, False)] * (2 * periods)
    k, fault = run(monitor_of(config), missing)
    assert k == periods - 1 and fault.name == "force_timeout" and not fault.holds_reading
    # a fresh frame starts the count again (communication quality off: nine in ten are missing)
    gaps = ([(False, 0.0, 0.0, False)] * (periods - 1) + fresh([0.0])) * 10
    assert run(monitor_of(config.with_values("safety", comm_quality_min=0.0)), gaps) == (-1, None)
    monitor = monitor_of(config)
    for _ in range(10 * periods):
        assert monitor.check(False, 0.0, 0.0, 0.0, False, excused=True) is None
    assert monitor.misses == 0 and monitor.quality_misses == 0


def test_communication_quality_trips_at_the_first_cycle_below_the_minimum():
    config = Config().with_values("runtime", force_timeout_periods=1000)
    window, minimum = config.safety.comm_quality_window, config.safety.comm_quality_min
    allowed = math.floor(window * (1 - minimum) + 1e-9)
    k, fault = run(monitor_of(config), [(False, 0.0, 0.0, False)] * 1000)
    assert k == allowed and fault.name == "comm_quality"
    one_in_three = [(k % 3 != 0, 0.0, 0.0, True) for k in range(1000)]
    assert run(monitor_of(config), one_in_three) == (-1, None)


def test_the_drives_watchdog_stops_the_run():
    monitor = monitor_of()
    assert monitor.check(True, 0.0, 0.0, 0.0, False) is None
    fault = monitor.check(True, 0.0, 0.0, 0.0, True, plant_watchdog=True)
    assert fault.name == "plant_watchdog"
    assert {"force_timeout", "comm_quality", "sensor_fault", "band_excursion", "plant_watchdog"} <= set(
        FAULTS
    )


# ---------------------------------------------------------- late commands
def test_a_late_command_is_modelled_from_the_applied_counter_and_the_missing_command_policy():
    monitor = monitor_of()  # missing_command = "zero"
    assert monitor.check(True, 0.0, 0.0, 0.0, False, applied_counter=0) is None  # nothing sent yet
    assert not monitor.late and monitor.applied_voltage == 0.0
    monitor.commanded(1.0, 1)
    assert monitor.check(True, 0.0, 0.0, 0.0, True, applied_counter=1) is None  # on time
    assert not monitor.late and monitor.applied_voltage == 1.0
    monitor.commanded(2.0, 2)
    # the frame still shows command 1: nothing new was latched, so the drive applied 0 V
    assert monitor.check(True, 0.0, 0.0, 0.0, False, applied_counter=1) is None
    assert monitor.late and monitor.applied_voltage == 0.0
    assert (monitor.late_commands, monitor.late_applied) == (1, 0)
    monitor.commanded(3.0, 3)
    # command 2 came after its tick and was latched at this one: the drive applies 2 V
    assert monitor.check(True, 0.0, 0.0, 0.0, False, applied_counter=2) is None
    assert monitor.late and monitor.applied_voltage == 2.0
    assert (monitor.late_commands, monitor.late_applied) == (2, 1)
    monitor.commanded(0.0, 4)  # 0 V missed: the drive applied 0 V all the same, nothing late
    assert monitor.check(True, 0.0, 0.0, 0.0, False, applied_counter=2) is None
    assert not monitor.late and monitor.late_commands == 2
    # without counters (the offline simulator's feed) a command not latched counts as missed
    bare = monitor_of()
    bare.commanded(1.0)
    assert bare.check(True, 0.0, 0.0, 0.0, False) is None and bare.late and bare.applied_voltage == 0.0
    hold = monitor_of(Config().with_values("firmware", missing_command="hold"))
    hold.commanded(1.0, 1)
    assert hold.check(True, 0.0, 0.0, 0.0, True, applied_counter=1) is None
    hold.commanded(1.0, 2)  # the drive repeats 1 V: the same as the command it missed
    assert hold.check(True, 0.0, 0.0, 0.0, False, applied_counter=1) is None
    assert not hold.late and hold.late_commands == 0
    hold.commanded(-1.0, 3)  # missed again: the drive still holds 1 V, not -1 V
    assert hold.check(True, 0.0, 0.0, 0.0, False, applied_counter=1) is None
    assert hold.late and hold.applied_voltage == 1.0


def test_a_command_latched_late_that_should_have_moved_a_frozen_reading_counts_toward_stuck():
    monitor = monitor_of()
    fault, counter = None, 0
    while fault is None and counter < 10:  # every command latched a tick late, the reading frozen
        fault = monitor.check(True, 0.0, 0.0, 0.0, False, applied_counter=(counter - 1) % 16)
        counter += 1
        monitor.commanded(5.0, counter % 16)
    assert fault is not None and fault.name == "sensor_fault" and "stuck" in fault.reason, fault
    # the first push shows two frames after it was sent (latched late, then a reading later)
    assert monitor.stuck_run == Config().safety.stuck_cycles and counter <= 2 + monitor.stuck_run + 1
    # the same frozen reading while the drive latched nothing new (0 V applied): no fault
    monitor = monitor_of()
    for counter in range(1, 11):
        assert monitor.check(True, 0.0, 0.0, 0.0, False, applied_counter=0) is None
        monitor.commanded(5.0, counter)


# --------------------------------------------- one band measure for both
def _excursion_reference(abs_error: np.ndarray, reference: np.ndarray, band: float) -> np.ndarray:
    """An independent numpy statement of the measure: per reference segment, the largest
    |e| - band after the first in-band sample (NaN after entry counts as infinite)."""
    worst = np.zeros(abs_error.shape[0])
    starts = np.concatenate(([0], np.flatnonzero(np.diff(reference) != 0.0) + 1))
    ends = np.concatenate((starts[1:], [len(reference)]))
    for start, end in zip(starts, ends, strict=True):
        seg = abs_error[:, start:end]
        entered = np.maximum.accumulate(seg <= band, axis=1)
        beyond = np.where(entered, np.nan_to_num(seg - band, nan=np.inf), 0.0)
        worst = np.maximum(worst, np.max(np.maximum(beyond, 0.0), axis=1))
    return worst


@settings(max_examples=200, deadline=None)
@given(
    error=hnp.arrays(
        np.float64, st.tuples(st.integers(1, 3), st.integers(1, 40)),
        elements=st.one_of(st.floats(0.0, 6.0), st.just(math.nan)),
    ),
    levels=st.lists(st.sampled_from([0.0, 5.0, 10.0]), min_size=40, max_size=40),
)  # fmt: skip
def test_the_metric_and_the_monitor_measure_the_band_excursion_alike(error, levels):
    reference = np.array(levels[: error.shape[1]])
    band = Config().hybrid.band
    np.testing.assert_array_equal(
        max_excursion_after_entry(error, reference, band), _excursion_reference(error, reference, band)
    )
    # the monitor trips where the excursion first exceeds the limit: the metric says whether it does
    limit = 0.25
    force = reference[None, :] - error
    seen = np.abs(reference[None, :] - force)  # the error as the monitor computes it from a reading
    worst = max_excursion_after_entry(seen, reference, band)
    for row in np.flatnonzero(np.all(np.isfinite(error), axis=1)):
        monitor = monitor_of(Config().with_values("safety", band_excursion=limit))
        faults = [
            monitor.check(True, float(f), 0.0, float(r), True)
            for f, r in zip(force[row], reference, strict=True)
        ]
        tripped = [f.name for f in faults if f is not None][:1] == ["band_excursion"]
        assert tripped == (worst[row] > limit)


def test_the_monitor_imports_no_bus_and_no_plant():
    """No bus I/O: the monitor's own imports name neither python-can, the bus nor the plant, and
    loading it loads no codec, transport or plant (the configuration reads its wire ranges from
    the DBC through bus.frames and cantools, which is not I/O)."""
    import ast

    import rtforce.safety_monitor as module

    tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
    imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert not {name for name in imported if name.split(".")[0] in ("can", "bus", "firmware_model")}
    code = (
        "import sys, rtforce.safety_monitor\n"
        "bad = [m for m in sys.modules if m.split('.')[0] == 'firmware_model'\n"
        "       or m in ('bus.codec', 'bus.transport', 'bus.faults', 'bus.hub')]\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
