"""The controller's and the plant's receive paths and safety checks, in-process (virtual bus).

- sensor checks (non-finite, out of range, stuck while pushed), the communication quality,
  the command filter and the lockstep re-send, cycle by cycle with hand-made frames;
- random frames pushed through each node's receive path: never an exception other than a
  named fault, never a command outside the drive's limits;
- a property test over random gains and faults: the whole path (law, safety filter, codec,
  bus) never puts a non-finite or out-of-limit voltage on the wire, and every run ends at 0 V.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import random
import threading
import time
from array import array
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.codec import FrameCodec, profile2_crc
from bus.faults import FaultyBus
from firmware_model.node import PlantNode
from rtforce import drivers
from rtforce.controller_node import ControllerNode
from rtforce.core.config import Config
from rtforce.laws import MODE_SAFE
from rtforce.protocol import Segment
from rtforce.safety_monitor import FAULTS, Stopped
from tests.safety_support import record
from tests.stall_support import STALL_TRIPS, retry_while_stalled, seen_in_controller_run

_channels = itertools.count()
LIMIT = Config().drive.voltage_limit


@dataclass
class Frame:
    """What FrameReceiver.accept returns, as far as the controller reads it."""

    signals: dict[str, Any]
    name: str = "ForceMeasurement"


def force_frame(force: float, position: float = 0.0, applied: int = 0) -> Frame:
    return Frame({"force": force, "position": position, "applied_command_counter": applied})


_NODES: list[ControllerNode] = []


@pytest.fixture
def wire():
    """A virtual channel: (spec, listener that records every frame sent on it)."""
    channel = f"node-safety-{next(_channels)}"
    listener = can.Bus(interface="virtual", channel=channel)
    yield f"virtual:{channel}", listener
    listener.shutdown()
    while _NODES:
        _NODES.pop().io.bus.shutdown()


def node_on(spec: str, config: Config | None = None, mode: str = "realtime", **kwargs) -> ControllerNode:
    from bus.transport import open_bus

    config = config or Config()
    node = ControllerNode(config, open_bus(spec), None, mode=mode, gains=config.gains.initial, **kwargs)
    _NODES.append(node)
    node.loop.begin(Segment("run", node.loop.gains, 100_000, 0))
    return node


def voltages_on(listener: can.BusABC) -> list[tuple[float, str]]:
    codec = FrameCodec()
    message = codec.message("VoltageCommand")
    out = []
    while (msg := listener.recv(timeout=0.0)) is not None:
        if msg.arbitration_id == message.frame_id:
            signals = message.decode(bytes(msg.data))
            out.append((float(signals["voltage_cmd"]), str(signals["controller_mode"])))
    return out


def feed(node: ControllerNode, readings) -> int:
    """Cycle ``node`` on (force, fresh) readings, each reporting the last command as applied;
    return the cycle at which it stopped (or -1)."""
    for k, (force, fresh) in enumerate(readings):
        frame = force_frame(force, 1e-3 * force, max(node.io.last_counter, 0)) if fresh else None
        try:
            node.cycle(frame)
        except Stopped as stop:
            node.stopped = stop
            return k
    return -1


# ----------------------------------------------------------- sensor checks
@pytest.mark.parametrize(
    "force, position", [(math.nan, 0.0), (math.inf, 0.0), (1.0, -math.inf), (1.0, math.nan)]
)
def test_a_non_finite_reading_is_a_sensor_fault(wire, force, position):
    spec, listener = wire
    node = node_on(spec)
    node.cycle(force_frame(1.0))
    with pytest.raises(Stopped) as stop:
        node.cycle(force_frame(force, position, node.io.last_counter))
    assert stop.value.fault == "sensor_fault" and "non-finite" in stop.value.reason
    node.enter_safe_state(stop.value.fault)
    sent = voltages_on(listener)
    assert sent[-1] == (0.0, "safe") and all(math.isfinite(v) for v, _ in sent)
    if math.isnan(force):
        record(
            "non-finite force or position reading",
            reaction="the cycle that reads it sends the safe state (a frame cannot carry one: the DBC's "
            "signals are integers; a future float signal or a decoder fault could)",
            bus="virtual", mode="in-process", inject="frame with force = nan", detection="sensor_fault",
            safe_state_cycles=0,
        )  # fmt: skip


def test_a_reading_beyond_the_force_limit_stops_in_the_cycle_that_reads_it(wire):
    spec, _ = wire
    node = node_on(spec)
    limit = node.config.safety.force_limit
    assert feed(node, [(1.0, True)] * 10 + [(limit * 1.01, True)]) == 10
    assert node.stopped.fault == "sensor_fault" and "force_limit" in node.stopped.reason
    node = node_on(spec)
    assert feed(node, [(limit, True), (limit - 0.5, True), (-limit, True), (0.5 - limit, True)]) == -1


def test_a_stuck_reading_is_found_after_stuck_cycles_readings_that_should_have_moved(wire):
    spec, _ = wire
    node = node_on(spec)
    node.loop.begin(Segment("run", node.loop.gains, 100_000, 0))
    # at 0 N with a 0 N reference the law commands ~0 V: an unchanging reading is no fault
    assert feed(node, [(0.0, True)] * 50) == -1
    # then the reference is 10 N (the profile's step at 0.1 s): the law pushes, the reading stays;
    # the envelope is the prior alone, so every push counts at that spring's force per volt
    node = node_on(spec, Config().with_values("model", k_env_range=(999.0, 1001.0)))
    for _ in range(100):
        node.cycle(force_frame(0.0, 0.0, max(node.io.last_counter, 0)))
    stopped = feed(node, [(0.0, True)] * 20)
    cycles = node.config.safety.stuck_cycles
    assert node.stopped.fault == "sensor_fault" and "stuck" in node.stopped.reason
    # the first push shows two cycles after it was sent, then stuck_cycles readings must fail it
    assert stopped <= cycles + 2
    # with the default envelope a push counts at its softest spring (200 N/rad, stuck_motion sized
    # for it): the same stuck sensor is found as soon, never before stuck_cycles readings
    node = node_on(spec)
    for _ in range(100):
        node.cycle(force_frame(0.0, 0.0, max(node.io.last_counter, 0)))
    softest = feed(node, [(0.0, True)] * 200)
    assert node.stopped.fault == "sensor_fault" and cycles - 1 <= softest <= cycles + 2
    record(
        "force reading stuck while the commands push (exact)",
        reaction="safe state at the stuck_cycles-th reading that a latched command should have moved",
        bus="virtual", mode="in-process", inject="reading frozen at 0 N under a 10 N reference",
        detection="sensor_fault", safe_state_cycles=stopped, limit_cycles=cycles,
    )  # fmt: skip


def test_readings_unchanged_because_the_drive_missed_the_commands_are_not_stuck(wire):
    spec, _ = wire
    node = node_on(spec)
    for _ in range(100):
        node.cycle(force_frame(0.0, 0.0, max(node.io.last_counter, 0)))
    missed = (node.io.last_counter - 1) % 16
    # every frame shows the same old command: the drive latched none of ours (its watchdog trips
    # at watchdog_periods, well before the 4-bit counter comes round to that command again)
    for _ in range(node.config.firmware.watchdog_periods - 1):
        node.cycle(force_frame(0.0, 0.0, missed))
    # counted; the drive applied 0 V (missing_command = "zero"), so no push: never a sensor fault
    assert node.monitor.late_commands > 0 and node.monitor.late_applied == 0


def test_the_law_acts_on_a_reading_that_shows_its_last_command_latched_late(wire):
    spec, _ = wire
    node = node_on(spec)
    for _ in range(100):
        node.cycle(force_frame(0.0, 0.0, max(node.io.last_counter, 0)))
    for k in range(50):  # every frame shows the command before our last: each latched a tick late
        node.cycle(force_frame(0.01 * k, 0.0, (node.io.last_counter - 1) % 16))
    late_cycles = node.loop.last_cycles(50)
    # the last frame showed the command sent two cycles before the last one: applied from it on
    assert node.monitor.applied_voltage == late_cycles[-3]["command"]
    # no cycle held 0 V for it: the law ran on every one, predicting from the applied command
    assert all(cycle["mode"] != MODE_SAFE for cycle in late_cycles)
    assert all(cycle["command"] > 0.0 for cycle in late_cycles)  # pushing toward the 10 N reference


def test_a_force_that_leaves_the_band_after_entering_it_stops_the_run(wire):
    spec, _ = wire
    config = Config()
    band, limit = config.hybrid.band, config.safety.band_excursion
    node = node_on(spec, config)
    # reference 0 N for the first 100 cycles: far outside at first is no fault (not entered yet)
    moving = [(-(band + 5.0) + 0.01 * k, True) for k in range(10)] + [(0.001 * k, True) for k in range(10)]
    assert feed(node, [*moving, (band + limit * 0.9, True)]) == -1
    stopped = feed(node, [(-(band + limit * 1.1), True)])
    assert stopped == 0 and node.stopped.fault == "band_excursion"
    record(
        "force error beyond band + band_excursion after entry",
        reaction="the cycle that reads it sends the safe state (a following-error limit)",
        bus="virtual", mode="in-process", inject=f"reading {band + limit * 1.1:g} N from the reference",
        detection="band_excursion", safe_state_cycles=0, limit_n=limit,
    )  # fmt: skip
    # a new reference value starts over: the 10 N step at 0.1 s is far from the force at first
    node = node_on(spec, config)
    assert feed(node, [(0.001 * k, True) for k in range(105)]) == -1
    off = node_on(spec, config.with_values("safety", band_excursion=0.0))
    assert feed(off, [(0.001 * k, True) for k in range(10)] + [(band + 10.0, True)]) == -1


# ------------------------------------------------------ communication quality
def test_communication_quality_trips_when_the_share_falls_below_the_minimum(wire):
    spec, _ = wire
    config = Config().with_values("runtime", force_timeout_periods=1000)
    node = node_on(spec, config)
    window, minimum = config.safety.comm_quality_window, config.safety.comm_quality_min
    allowed = math.floor(window * (1 - minimum) + 1e-9)
    # one cycle in three without a frame stays above 0.6 over 100 cycles
    assert feed(node, [(0.0, k % 3 != 0) for k in range(1000)]) == -1
    node = node_on(spec, config)
    stopped = feed(node, [(0.0, False)] * 1000)
    assert node.stopped.fault == "comm_quality" and stopped == allowed  # the (allowed + 1)th miss
    record(
        "communication quality (exact)",
        reaction="safe state at the first cycle that leaves fewer than comm_quality_min fresh in the window",
        bus="virtual", mode="in-process", inject="every frame missing, force timeout off",
        detection="comm_quality", safe_state_cycles=stopped + 1, limit=f"> {allowed} of {window}",
    )  # fmt: skip


def test_cycles_the_loop_overran_itself_do_not_count(wire):
    spec, _ = wire
    node = node_on(spec, Config().with_values("runtime", force_timeout_periods=3))
    for _ in range(500):
        node.cycle(None, excused=True)  # our own stall: neither a timeout nor a quality loss
    assert node.monitor.quality_misses == 0 and node.monitor.misses == 0


# ----------------------------------------------------------- command filter
@pytest.mark.parametrize(
    "voltage, sent", [(math.nan, (0.0, "safe")), (math.inf, (0.0, "safe")), (1e9, (LIMIT, "adaptive"))]
)
def test_the_command_filter_sends_only_finite_voltages_within_the_limit(wire, voltage, sent):
    spec, listener = wire
    node = node_on(spec)
    node.io.send_command(voltage, 0)
    node.io.send_command(-abs(voltage), 0)
    got = voltages_on(listener)
    assert got[0] == sent and got[1] == ((-sent[0] if sent[0] else 0.0), sent[1])


# ---------------------------------------------------------------- fuzzing
def _random_frame(rng: random.Random, codec: FrameCodec) -> can.Message:
    """A frame from the wire: random IDs, lengths, payloads, and payloads of our IDs that pass
    the E2E check (valid CRC, random signals, counters of any value)."""
    kind = rng.random()
    ids = [m.frame_id for m in codec.database.messages]
    if kind < 0.3:
        return can.Message(
            arbitration_id=rng.randrange(0x800), data=rng.randbytes(rng.randrange(9)), is_extended_id=False
        )
    if kind < 0.4:
        return can.Message(
            arbitration_id=rng.choice(ids), data=rng.randbytes(8), is_extended_id=rng.random() < 0.5
        )
    frame_id = rng.choice(ids)
    data = bytearray(rng.randbytes(8))
    protection = codec.protection(codec.database.get_message_by_frame_id(frame_id).name)
    if protection is not None:
        data[0] = profile2_crc(data, protection.data_ids[data[1] & 0x0F])
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)


@pytest.mark.parametrize("seed", range(3))
def test_random_frames_through_the_controllers_receive_path(wire, seed):
    spec, listener = wire
    rng = random.Random(seed)
    codec = FrameCodec()
    node = node_on(spec, codec=codec)
    outcomes: dict[str, int] = {}
    for i in range(5000):
        for _ in range(rng.randrange(4)):
            node.io.stash(_random_frame(rng, codec))
        frame = node.io.take_newest_measurement()
        try:
            node.cycle(frame, excused=rng.random() < 0.1)
            outcome = "cycle"
        except Stopped as stop:
            outcome = stop.fault  # the run would end: the fuzz goes on, the trips reset
            node.io.plant_watchdog = False
            node.monitor.reset()
        outcomes[outcome] = outcomes.get(outcome, 0) + 1
        if i % 500 == 0:
            voltages = voltages_on(listener)
            assert all(math.isfinite(v) and abs(v) <= LIMIT for v, _ in voltages)
    assert set(outcomes) <= {"cycle", *FAULTS}
    assert outcomes["cycle"] > 1000 and outcomes["sensor_fault"] > 100 and outcomes["plant_watchdog"] > 100


@pytest.mark.parametrize("seed", range(3))
def test_random_frames_through_the_plants_receive_path(wire, seed):
    spec, listener = wire
    from bus.transport import open_bus

    rng = random.Random(seed)
    codec = FrameCodec()
    node = PlantNode(Config(), open_bus(spec), mode="realtime")
    try:
        for _ in range(5000):
            msg = _random_frame(rng, codec)
            node._accept(msg)
            node._is_repeat(msg)
            if rng.random() < 0.3:
                node._publish(node.firmware.tick(excused=rng.random() < 0.1))
            applied = node.firmware.applied
            assert math.isfinite(applied) and abs(applied) <= Config().drive.voltage_limit
            assert np.isfinite(node.firmware.x).all()
        while listener.recv(timeout=0.0) is not None:
            pass
    finally:
        node.bus.shutdown()


# ------------------------------------------------- lockstep, the whole path
@contextlib.contextmanager
def plant_thread(config: Config, spec: str, faults: str | None = None):
    from bus.transport import open_bus

    bus = open_bus(spec)
    if faults:
        bus = FaultyBus(bus, faults)
    node = PlantNode(config, bus, mode="lockstep")
    thread = threading.Thread(target=node.run, kwargs={"handle_signals": False}, daemon=True)
    thread.start()
    try:
        yield node
    finally:
        node.request_stop()
        thread.join(10)
        bus.shutdown()


def run_lockstep(config, spec, gains, *, faults=None, plant_faults=None, duration=0.3):
    from bus.transport import open_bus

    with plant_thread(config, spec, plant_faults) as plant:
        bus = open_bus(spec)
        if faults:
            bus = FaultyBus(bus, faults)
        try:
            node = ControllerNode(config, bus, None, mode="lockstep", gains=gains, duration=duration)
            report = node.run()
        finally:
            bus.shutdown()
    return report, node, plant


def test_lockstep_in_this_process_is_the_simulation_sample_by_sample(wire):
    """What test_hil checks across processes, in this one (plant on a thread, virtual bus): the
    default configuration models the wire's resolution, so every force and command is equal."""
    from rtforce.simulate import simulate
    from rtforce.system import build_system

    spec, _ = wire
    config, gains = Config(), (0.01, 0.1, 9.263)
    report, node, _ = run_lockstep(config, spec, gains, duration=0.3)
    expected = simulate(build_system(config), gains, 0.3)["traces"]
    assert report.fault == "none" and report.cycles == 300
    np.testing.assert_array_equal(node.loop._force[:300], expected.force[0])
    np.testing.assert_array_equal(node.loop._command[:300], expected.command[0])


@pytest.mark.slow
def test_lockstep_recovers_every_lost_frame_by_re_sending_the_same_command(wire):
    """Loss both ways: every command is applied exactly once, as without loss."""
    spec, _ = wire
    config = Config().with_values("runtime", lockstep_retry=0.005)
    clean, clean_node, _ = run_lockstep(config, spec, config.gains.initial)
    lossy, lossy_node, plant = run_lockstep(
        config, spec, config.gains.initial, faults="drop=0.1,seed=3", plant_faults="drop=0.1,seed=4"
    )
    assert clean.fault == lossy.fault == "none"
    assert lossy.frames["resent"] > 20 and plant.republished > 0
    assert clean.cycles == lossy.cycles == 300
    np.testing.assert_array_equal(lossy_node.loop._force[:300], clean_node.loop._force[:300])
    np.testing.assert_array_equal(lossy_node.loop._command[:300], clean_node.loop._command[:300])


_GAIN = st.floats(min_value=-6.0, max_value=6.0).map(lambda e: 10.0**e)
_FAULT = st.sampled_from(
    ["drop={p}", "corrupt={p}", "dup={p}", "length={p}", "foreign={p}", "reorder={p}", "burst=3~{p}"]
)
_SENSOR = st.sampled_from(["", "rx.stuck=0.05", "rx.force={f}@0.1", "rx.force={f}@0.05+0.02"])


# each example is a lockstep run (~0.25 s of CPU): 12 keep the fast tier fast; a new draw every run
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    gains=st.tuples(_GAIN, _GAIN, _GAIN),
    hybrid=st.booleans(),
    faults=st.lists(st.tuples(_FAULT, st.floats(0.0, 0.3)), max_size=3),
    sensor=_SENSOR,
    level=st.floats(-838.0, 838.0),
    seed=st.integers(0, 2**16),
)
@pytest.mark.slow
def test_no_run_ever_puts_a_non_finite_or_out_of_limit_voltage_on_the_wire(
    wire, gains, hybrid, faults, sensor, level, seed
):
    spec, listener = wire
    config = Config().with_values("hybrid", enabled=hybrid).with_values("runtime", lockstep_retry=0.005)
    parts = [f"rx.{text.format(p=round(p, 3))}" for text, p in faults]  # what the controller receives
    if sensor:
        parts.append(sensor.format(f=round(level, 3)))
    report, node, _ = run_lockstep(
        config, spec, gains, faults=",".join([*parts, f"seed={seed}"]), duration=0.2
    )
    assert report.fault in FAULTS
    assert report.cycles == node.loop.sample
    sent = voltages_on(listener)
    assert sent, "the controller sent nothing"
    assert all(math.isfinite(v) and abs(v) <= config.drive.voltage_limit for v, _ in sent)
    assert sent[-1] == (0.0, "safe")  # every run ends in the safe state


class _Grid:
    """Stands in for the FixedRateScheduler: records how the loop moves its grid."""

    def __init__(self) -> None:
        self.shifts: list[int] = []

    def shift(self, delta_ns: int) -> None:
        self.shifts.append(delta_ns)


def test_the_wake_takes_the_frame_that_came_during_the_spin(wire):
    """A frame read before the spin and a newer one waiting on the bus at the wake: the cycle
    gets the newer. (Taking the stashed one put the loop a sample behind, and it stayed so.)"""
    spec, listener = wire
    node = node_on(spec)
    codec = FrameCodec()
    reading = {"force": 1.0, "position": 1e-3, "applied_command_counter": 0}
    listener.send(codec.encode("ForceMeasurement", reading))
    node.io.receive_for(0.05)  # the loop's sleep before its spin: read and stashed
    listener.send(codec.encode("ForceMeasurement", {**reading, "force": 2.0}))  # during the spin
    frame = drivers.frame_at_wake(node.io, time.monotonic_ns() + node.period_ns)
    assert float(frame.signals["force"]) == 2.0
    assert drivers.frame_at_wake(node.io, time.monotonic_ns() + node.period_ns // 10) is None


@pytest.mark.parametrize(
    "late_us, moved_us",
    # 400 us late: 400 us earlier; 850 us late (the newest frame is nearly a period old): the
    # short way round, 150 us later, to the frame that is about to come; within a fifth: stay
    [(400, -400), (850, 150), (300, -300), (-90, 0), (150, 0), (-250, 0)],
)
def test_the_loop_moves_its_grid_by_the_median_phase_error(wire, late_us, moved_us):
    """Frames that arrive, in the median, more than a fifth of a period off ``phase_offset``
    before the wake move the grid by that much, modulo the period; a tenth of stalled outliers
    does not count. (-250 us: a lead below zero cannot happen, the wake is after the frame.)"""
    spec, _ = wire
    node = node_on(spec)
    offset = round(node.config.runtime.phase_offset * node.period_ns)
    rng = np.random.default_rng(late_us & 0xFFFF)
    leads = offset + late_us * 1000 + rng.integers(-30_000, 30_000, drivers.PHASE_WINDOW)
    leads[: drivers.PHASE_WINDOW // 10] += 5_000_000  # a tenth of the window stalled: the median ignores it
    leads = np.maximum(leads, 0)
    grid = _Grid()
    drivers.rephase(node, grid, array("q", leads.tolist()), offset)
    assert node.rephased == int(moved_us != 0)
    assert len(grid.shifts) == int(moved_us != 0)
    if moved_us:
        assert abs(grid.shifts[0] - moved_us * 1000) < 40_000, grid.shifts


@pytest.mark.slow
def test_the_real_time_loop_checks_its_phase_every_window(wire, monkeypatch):
    """With the plant on a thread: the loop consults its phase once per window of counted
    cycles, and the report counts the moves it made. (Whether a move is right is the test above:
    here the plant shares the GIL, so where its frames arrive is not a fixed thing.)"""
    from bus.transport import open_bus
    from rtforce.bench import plant_on_thread

    spec, _ = wire
    config = Config()

    def attempt(_: int):
        node = ControllerNode(
            config, open_bus(spec), None, mode="realtime", gains=config.gains.initial, duration=1.5
        )
        _NODES.append(node)
        rephase, windows = drivers.rephase, []

        def counted(node, scheduler, leads, offset) -> None:
            windows.append(len(leads))
            rephase(node, scheduler, leads, offset)

        monkeypatch.setattr(drivers, "rephase", counted)
        with plant_on_thread(config, spec):
            report = node.run()
        if report.fault != "none":
            assert report.fault in STALL_TRIPS, report.exit_reason
            return seen_in_controller_run(report.fault, report.exit_reason, report.stalls, report.stopped_ns)
        return node, report, windows

    node, report, windows = retry_while_stalled(attempt, check="the phase checks of a whole run")
    assert windows and all(n == drivers.PHASE_WINDOW for n in windows)
    assert len(windows) <= report.cycles // drivers.PHASE_WINDOW
    assert report.frames["rephased"] == node.rephased <= len(windows)


def test_a_receive_queue_that_overflowed_before_the_start_is_no_loss_of_the_run(wire):
    """SocketCAN drops the newest frames once a socket's buffer is full: a controller that took
    long to start finds the oldest announcements, then a counter gap, then the live frames."""
    from bus.transport import open_bus

    spec, _ = wire
    config = Config()
    bus = open_bus(spec)
    try:
        with plant_thread(config, spec) as plant:
            while plant.sent < 8:  # four announcements, each a measurement and a status
                time.sleep(0.01)
            queued = []
            while (msg := bus.recv(timeout=0.0)) is not None:
                queued.append(msg)
            for msg in queued[:2]:  # the oldest announcement stays; the later ones were dropped
                bus.queue.put(msg)
            gains = config.gains.initial
            report = ControllerNode(config, bus, None, mode="lockstep", gains=gains, duration=0.1).run()
    finally:
        bus.shutdown()
    assert report.fault == "none" and report.cycles == 100
    assert report.frames["lost"] == 0
    assert report.frames["backlog"]["accepted"] >= 2


# ------------------------------------------------- a limit beyond the frame
def _beyond_the_frame() -> Config:
    """voltage_limit 100 V, bang-bang 50 V: what the loader refuses (the frame carries 30 V),
    built past it, as a caller constructing a Config by hand could."""
    config = Config()
    return dataclasses.replace(
        config,
        drive=dataclasses.replace(config.drive, voltage_limit=100.0),
        hybrid=dataclasses.replace(config.hybrid, bang_bang_voltage=50.0),
    )


def test_a_command_beyond_the_frame_is_clipped_to_the_frames_range(wire):
    spec, listener = wire
    node = node_on(spec, _beyond_the_frame())
    node.io.send_command(50.0, 1)
    node.io.send_command(-1e9, 2)
    assert voltages_on(listener) == [(30.0, "bang_bang_up"), (-30.0, "bang_bang_down")]


def test_a_command_the_codec_still_refuses_goes_out_as_0_v_safe(wire, monkeypatch):
    from bus.errors import FrameEncodeError

    spec, listener = wire
    node = node_on(spec)
    encode = node.io.codec.encode

    def refuse_nonzero(name, signals, **kwargs):
        if name == "VoltageCommand" and signals["voltage_cmd"] != 0.0:
            raise FrameEncodeError("VoltageCommand: refused")
        return encode(name, signals, **kwargs)

    monkeypatch.setattr(node.io.codec, "encode", refuse_nonzero)
    node.io.send_command(5.0, 0)
    assert voltages_on(listener) == [(0.0, "safe")] and node.io.unencodable == 1


def test_a_run_with_a_limit_beyond_the_frame_records_its_cycles_and_ends_at_0_v(wire):
    spec, listener = wire
    config = _beyond_the_frame().with_values("runtime", lockstep_retry=0.005)
    report, node, _ = run_lockstep(config, spec, config.gains.initial, duration=0.3)
    assert report.cycles == node.loop.sample > 0
    sent = voltages_on(listener)
    assert all(abs(v) <= 30.0 for v, _ in sent) and sent[-1] == (0.0, "safe")
