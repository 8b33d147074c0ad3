"""bus.faults: the SPEC grammar, and each fault as a node sees it through FaultyBus (virtual bus)."""

from __future__ import annotations

import itertools
import math
import re
import time

import can
import pytest

from bus.codec import FrameCodec, FrameReceiver
from bus.errors import BusError, BusSpecError
from bus.faults import FLOOD_ID, Burst, FaultSpecError, FaultyBus, Flood, ForceOverride, parse_fault_spec

_channels = itertools.count()


@pytest.fixture
def pair():
    """(sender, FaultyBus factory): frames sent on ``sender`` reach the wrapped bus."""
    channel = f"faults-{next(_channels)}"
    sender = can.Bus(interface="virtual", channel=channel)
    made: list[can.BusABC] = []

    def wrap(spec: str, **kwargs) -> FaultyBus:
        bus = FaultyBus(can.Bus(interface="virtual", channel=channel), spec, **kwargs)
        made.append(bus)
        return bus

    yield sender, wrap
    for bus in made:
        bus.shutdown()
    sender.shutdown()


def commands(n: int, codec: FrameCodec | None = None) -> list[can.Message]:
    codec = codec or FrameCodec()
    return [
        codec.encode("VoltageCommand", {"voltage_cmd": (i % 200) * 0.01, "controller_mode": "adaptive"})
        for i in range(n)
    ]


def forces(n: int, codec: FrameCodec | None = None) -> list[can.Message]:
    codec = codec or FrameCodec()
    return [
        codec.encode(
            "ForceMeasurement",
            {"force": 0.5 * (i % 1000), "position": 1e-4 * (i % 1000), "applied_command_counter": i % 16},
        )
        for i in range(n)
    ]


def start_clock(bus: FaultyBus) -> None:
    """The fault clock starts with the first frame the node sends."""
    bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))


def drain(bus: can.BusABC, idle: float = 0.05) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=idle)) is not None:
        out.append(msg)
    return out


def send_all(sender: can.BusABC, frames: list[can.Message]) -> None:
    for msg in frames:
        sender.send(msg)


# ------------------------------------------------------------------ grammar
def test_grammar_directions_and_values():
    spec = parse_fault_spec(
        "drop=0.05, rx.burst=5@2.0, tx.burst=3~0.01, corrupt=0.01, dup=0.02, tx.delay=0.002, jitter=0.001,"
        "rx.cut=9, reorder=0.1, length=0.03, foreign=0.04, tx.flood=3@1+0.5, rx.stuck=4, "
        "rx.force=500@3+0.1, only=ForceMeasurement|0x100, seed=7"
    )
    assert spec.seed == 7
    assert spec.tx.drop == spec.rx.drop == 0.05
    assert spec.rx.bursts == (Burst(5, at=2.0),) and spec.tx.bursts == (Burst(3, probability=0.01),)
    assert spec.tx.delay == 0.002 and spec.rx.delay == 0.0 and spec.tx.jitter == spec.rx.jitter == 0.001
    assert spec.rx.cut == 9.0 and spec.tx.cut is None
    assert spec.tx.floods == (Flood(3, 1.0, 0.5),) and spec.rx.floods == ()
    assert spec.rx.stuck == 4.0 and spec.rx.force == (ForceOverride(500.0, 3.0, 0.1),)
    assert spec.tx.only == spec.rx.only == ("ForceMeasurement", 0x100)
    assert spec.active and not parse_fault_spec("drop=0").active


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("", "KEY=VALUE"),
        ("drop", "not KEY=VALUE"),
        ("drop=", "not KEY=VALUE"),
        ("drop=1.5", "<= 1"),
        ("drop=-0.1", "0 <= value"),
        ("drop=nan", "finite"),
        ("drop=abc", "not a number"),
        ("nosuch=1", "unknown fault 'nosuch'"),
        ("up.drop=0.1", "direction must be tx or rx"),
        ("burst=5", "N@T or N~P"),
        ("burst=0@1", "1..1000000"),
        ("burst=x@1", "whole number"),
        ("burst=5@1+2", "no +D"),
        ("burst=5@-1", "0 <= value"),
        ("flood=3@1", "N@T+D"),
        ("delay=11", "<= 10"),
        ("force=900@1", "838"),
        ("force=@1", "X@T"),
        ("only=NoSuchFrame", "no such message"),
        ("only=0x20000000", "out of range"),
        ("only=a-b", "neither an ID"),
        ("seed=-1", ">= 0"),
        ("seed=1.5", "whole number"),
        ("tx.seed=1", "whole spec"),
    ],
)
def test_bad_specs_name_the_item(text, fragment):
    with pytest.raises(FaultSpecError, match=re.escape(fragment)) as err:
        parse_fault_spec(text)
    assert isinstance(err.value, BusSpecError) and isinstance(err.value, ValueError)
    assert isinstance(err.value, BusError)


# --------------------------------------------------------------- loss
def test_a_spec_without_effect_passes_every_frame_in_order(pair):
    sender, wrap = pair
    bus = wrap("drop=0")
    frames = commands(300)
    send_all(sender, frames)
    got = drain(bus)
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in frames]
    assert bus.stats["rx"]["passed"] == 300


def test_random_drop_rate_and_seed(pair):
    sender, wrap = pair
    runs = []
    for seed in (1, 1, 2):
        bus = wrap(f"rx.drop=0.2,seed={seed}")
        send_all(sender, commands(2000))
        runs.append([m.data[1] & 0x0F for m in drain(bus)])
        bus.shutdown()
    lost = 2000 - len(runs[0])
    assert abs(lost - 400) < 4 * math.sqrt(2000 * 0.2 * 0.8)  # binomial, 4 sigma
    assert runs[0] == runs[1] and runs[0] != runs[2]  # the seed repeats a run exactly


def test_burst_at_a_time_loses_exactly_n_consecutive_frames(pair):
    sender, wrap = pair
    now = [0]
    bus = wrap("rx.burst=7@1.0", clock=lambda: now[0])
    start_clock(bus)
    rx = FrameReceiver(["VoltageCommand"])
    kept = []
    for i, msg in enumerate(commands(100)):
        now[0] = i * 20_000_000  # 20 ms apart: frame 50 is the first at or after 1.0 s
        sender.send(msg)
        got = bus.recv(timeout=0.1)
        if got is not None:
            kept.append(i)
            rx.accept(got)
    assert [i for i in range(100) if i not in kept] == list(range(50, 57))
    assert bus.stats["rx"]["dropped"] == 7 and bus.stats["first"]["rx"]["dropped"] == pytest.approx(1.0)


@pytest.mark.slow
def test_random_bursts_and_cut(pair):
    sender, wrap = pair
    bus = wrap("rx.burst=4~0.02,seed=3")
    send_all(sender, commands(3000))
    got = {m.data[1] & 0x0F for m in drain(bus)}
    assert got and bus.stats["rx"]["dropped"] % 4 == 0 and bus.stats["rx"]["dropped"] > 0
    now = [0]
    cut = wrap("rx.cut=0.5", clock=lambda: now[0])
    start_clock(cut)
    kept = 0
    for i, msg in enumerate(commands(100)):
        now[0] = i * 10_000_000
        sender.send(msg)
        kept += cut.recv(timeout=0.1) is not None
    assert kept == 50


# ---------------------------------------------------------- timing faults
def test_delay_keeps_the_order_and_recv_waits_for_the_frame(pair):
    sender, wrap = pair
    bus = wrap("rx.delay=0.03")
    frames = commands(5)
    start = time.monotonic()
    send_all(sender, frames)
    first = bus.recv(timeout=1.0)
    waited = time.monotonic() - start
    rest = drain(bus, idle=0.1)
    assert waited >= 0.03 - 1e-3
    assert [bytes(m.data) for m in [first, *rest]] == [bytes(m.data) for m in frames]
    assert bus.recv(timeout=0.0) is None


def test_a_short_timeout_returns_before_a_delayed_frame_is_due(pair):
    sender, wrap = pair
    bus = wrap("rx.delay=0.2")
    sender.send(commands(1)[0])
    start = time.monotonic()
    assert bus.recv(timeout=0.02) is None
    assert time.monotonic() - start < 0.15
    assert bus.recv(timeout=1.0) is not None


def test_jitter_and_reorder_are_seen_by_the_receiver_as_stale(pair):
    sender, wrap = pair
    bus = wrap("rx.reorder=0.1,seed=5")
    send_all(sender, commands(1000))
    got = drain(bus)
    rx = FrameReceiver(["VoltageCommand"])
    for msg in got:
        rx.accept(msg)
    assert len(got) == 1000  # nothing lost, some out of order
    assert bus.stats["rx"]["reordered"] > 50
    assert rx.stats["rejected"]["stale"] >= bus.stats["rx"]["reordered"] // 2


def test_duplicates_are_rejected_as_stale(pair):
    sender, wrap = pair
    bus = wrap("rx.dup=0.1,seed=2")
    send_all(sender, commands(1000))
    rx = FrameReceiver(["VoltageCommand"])
    for msg in drain(bus):
        rx.accept(msg)
    assert bus.stats["rx"]["duplicated"] > 50
    assert rx.stats["rejected"]["stale"] == bus.stats["rx"]["duplicated"]
    assert rx.stats["accepted"] == 1000


# ------------------------------------------------------- bad frames
@pytest.mark.parametrize(
    "name", ["VoltageCommand", "ForceMeasurement", "PlantStatus", "ControllerStatus", "ControllerEstimate"]
)
def test_every_corrupted_byte_is_caught_by_the_crc(pair, name):
    sender, wrap = pair
    codec = FrameCodec()
    samples = {
        "VoltageCommand": {"voltage_cmd": 1.5, "controller_mode": "adaptive"},
        "ForceMeasurement": {"force": 3.25, "position": 0.003, "applied_command_counter": 4},
        "PlantStatus": {
            "state": "running",
            "watchdog_tripped": 0,
            "applied_voltage": 1.0,
            "fault_code": "none",
        },
        "ControllerStatus": {
            "state": "running",
            "fault_code": "none",
            "cycle_count": 7,
            "voltage_ceiling": 12.0,
        },
        "ControllerEstimate": {"trusted": 1, "k_env": 1000.25, "k_env_std": 2.5},
    }
    bus = wrap("rx.corrupt=0.3,seed=11")
    send_all(sender, [codec.encode(name, samples[name]) for _ in range(2000)])
    rx = FrameReceiver([name])
    for msg in drain(bus):
        rx.accept(msg)
    corrupted = bus.stats["rx"]["corrupted"]
    assert corrupted > 400
    assert rx.stats["rejected"]["crc"] == corrupted  # not one slipped through
    assert rx.stats["accepted"] == 2000 - corrupted


def test_wrong_lengths_and_foreign_ids_are_rejected_and_counted(pair):
    sender, wrap = pair
    bus = wrap("rx.length=0.1,rx.foreign=0.1,seed=4")
    send_all(sender, forces(2000))
    rx = FrameReceiver(["ForceMeasurement"])
    for msg in drain(bus):
        rx.accept(msg)
    stats = bus.stats["rx"]
    assert stats["resized"] > 100 and stats["foreign"] > 100
    assert rx.stats["rejected"]["length"] == stats["resized"]
    assert rx.stats["rejected"]["unknown_id"] == stats["foreign"]
    assert rx.stats["accepted"] == 2000 - stats["resized"]


def test_flood_of_highest_priority_frames_in_its_window(pair):
    sender, wrap = pair
    now = [0]
    bus = wrap("rx.flood=3@0.2+0.3", clock=lambda: now[0])
    start_clock(bus)
    ids = []
    for i, msg in enumerate(commands(100)):
        now[0] = i * 10_000_000
        sender.send(msg)
        while (got := bus.recv(timeout=0.0 if ids else 0.1)) is not None:
            ids.append(got.arbitration_id)
    assert ids.count(FLOOD_ID) == 3 * 30  # frames 20..49
    assert ids.count(0x100) == 100


# ------------------------------------------------------- sensor faults
def test_stuck_and_forced_force_readings_are_e2e_valid(pair):
    sender, wrap = pair
    now = [0]
    bus = wrap("rx.stuck=0.1,rx.force=500@0.3+0.05", clock=lambda: now[0])
    start_clock(bus)
    rx = FrameReceiver(["ForceMeasurement"])
    readings = []
    for i, msg in enumerate(forces(40)):
        now[0] = i * 10_000_000
        sender.send(msg)
        frame = rx.accept(bus.recv(timeout=0.1))
        assert frame is not None  # counter and CRC valid
        readings.append((float(frame.signals["force"]), float(frame.signals["position"]), frame.counter))
    assert [r[0] for r in readings[:10]] == [0.5 * i for i in range(10)]
    assert all(r[0] == 5.0 for r in readings[10:30]) and all(r[0] == 500.0 for r in readings[30:35])
    assert all(r[0] == 5.0 for r in readings[35:])
    assert [r[1] for r in readings] == pytest.approx([1e-4 * i for i in range(40)])  # the encoder works
    assert [r[2] for r in readings] == [i % 16 for i in range(40)]
    assert rx.stats["lost"] == 0


def test_only_touches_the_named_frames(pair):
    sender, wrap = pair
    bus = wrap("rx.drop=1,only=ForceMeasurement")
    send_all(sender, commands(50) + forces(50))
    got = drain(bus)
    assert len(got) == 50 and all(m.arbitration_id == 0x100 for m in got)


# ------------------------------------------------------------ sending side
def test_tx_faults_act_before_the_wire_and_shutdown_flushes_delayed_frames():
    channel = f"faults-{next(_channels)}"
    listener = can.Bus(interface="virtual", channel=channel)
    bus = FaultyBus(can.Bus(interface="virtual", channel=channel), "tx.drop=0.5,tx.delay=0.5,seed=1")
    try:
        send_all(bus, commands(200))
        assert listener.recv(timeout=0.05) is None  # all still held back
        bus.shutdown()  # flushes what is held
        got = drain(listener)
        assert len(got) == bus.stats["tx"]["passed"] and 60 < len(got) < 140
    finally:
        bus.shutdown()
        listener.shutdown()


def test_recv_of_a_node_that_sends_flushes_due_tx_frames():
    channel = f"faults-{next(_channels)}"
    listener = can.Bus(interface="virtual", channel=channel)
    bus = FaultyBus(can.Bus(interface="virtual", channel=channel), "tx.delay=0.02")
    try:
        bus.send(commands(1)[0])
        assert bus.recv(timeout=0.1) is None  # it waited, and sent the frame when due
        assert listener.recv(timeout=0.0) is not None
    finally:
        bus.shutdown()
        listener.shutdown()
