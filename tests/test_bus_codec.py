"""bus.codec: DBC frame set, E2E encoding, the receiver's rejection rules and counters."""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest
from cantools.autosar.end_to_end import (
    apply_profile2_crc,
    check_profile2_crc,
    compute_profile2_crc,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.codec import (
    COUNTER_MODULO,
    DEFAULT_DBC,
    DEFAULT_MAX_DELTA_COUNTER,
    DecodedFrame,
    FrameCodec,
    FrameReceiver,
    profile2_crc,
)
from bus.errors import BusError, DbcError, FrameEncodeError, UnknownMessageError
from bus.logging import open_bus_log

SAMPLES: dict[str, dict[str, object]] = {
    "VoltageCommand": {"voltage_cmd": 12.345, "controller_mode": "bang_bang_up"},
    "ForceMeasurement": {"force": -123.4567, "position": 1.234567, "applied_command_counter": 9},
    "ControllerStatus": {
        "state": "running",
        "fault_code": "none",
        "cycle_count": 123456789,
        "voltage_ceiling": 12.0,
    },
    "PlantStatus": {
        "state": "watchdog_fault",
        "watchdog_tripped": 1,
        "applied_voltage": -5.5,
        "fault_code": "command_timeout",
    },
    "ControllerTelemetry": {
        "mass": 1.234,
        "spring": 5.678,
        "damper": 350.5,
        "controller_mode": "adaptive",
        "pso_iteration": 12,
        "pso_particle": 34,
    },
    "ControllerEstimate": {"trusted": 1, "k_env": 2999.87, "k_env_std": 4.56},
}
PROTECTED = ["VoltageCommand", "ForceMeasurement", "ControllerStatus", "PlantStatus", "ControllerEstimate"]
ALL_MESSAGES = list(SAMPLES)

EMPTY_REJECTED = {"crc": 0, "stale": 0, "length": 0, "unknown_id": 0, "decode": 0}


@pytest.fixture(scope="module")
def shared_codec() -> FrameCodec:
    """For read-only use (DBC inspection, reference encodes); senders get a fresh codec."""
    return FrameCodec()


@pytest.fixture
def codec() -> FrameCodec:
    return FrameCodec()


def receiver_for(codec: FrameCodec, *names: str, **kwargs: int) -> FrameReceiver:
    return FrameReceiver(names or ALL_MESSAGES, codec=codec, **kwargs)


def assert_signals_match(decoded: dict[str, object], sent: dict[str, object]) -> None:
    for name, value in sent.items():
        if isinstance(value, float):
            assert decoded[name] == pytest.approx(value, abs=1e-9), name
        else:
            assert decoded[name] == value, name


# --- the DBC ------------------------------------------------------------------------------


def test_dbc_defines_the_required_frame_set(shared_codec: FrameCodec) -> None:
    expected = {
        "VoltageCommand": (0x100, "Controller"),
        "ForceMeasurement": (0x110, "Plant"),
        "ControllerTelemetry": (0x300, "Controller"),
        "ControllerEstimate": (0x310, "Controller"),
        "ControllerStatus": (0x700, "Controller"),
        "PlantStatus": (0x710, "Plant"),
    }
    for name, (frame_id, sender) in expected.items():
        message = shared_codec.message(name)
        assert message.frame_id == frame_id
        assert message.length == 8
        assert not message.is_extended_frame
        assert message.senders == [sender]
        assert set(SAMPLES[name]) <= {signal.name for signal in message.signals}
    assert {node.name for node in shared_codec.database.nodes} == {"Controller", "Plant"}


def test_dbc_enumerations(shared_codec: FrameCodec) -> None:
    def choices(message: str, signal: str) -> list[str]:
        found = shared_codec.message(message).get_signal_by_name(signal).choices
        return [str(found[key]) for key in sorted(found)]

    modes = ["adaptive", "bang_bang_up", "bang_bang_down", "safe"]
    assert choices("VoltageCommand", "controller_mode") == modes
    assert choices("ControllerTelemetry", "controller_mode") == modes
    assert choices("ControllerStatus", "state") == ["init", "running", "safe", "fault", "stopped"]
    assert choices("PlantStatus", "state") == [
        "init", "running", "watchdog_fault", "stopped", "disarmed", "force_fault",
    ]  # fmt: skip
    faults = choices("ControllerStatus", "fault_code")
    assert faults[:6] == [
        "none", "force_timeout", "bad_frames", "sensor_fault", "comm_quality", "user_stop",
    ]  # fmt: skip
    assert choices("PlantStatus", "fault_code") == faults


def test_e2e_protection_read_from_the_dbc(shared_codec: FrameCodec) -> None:
    bases = {"VoltageCommand": 0x10, "ForceMeasurement": 0x30, "ControllerStatus": 0x50,
             "PlantStatus": 0x70, "ControllerEstimate": 0x90}  # fmt: skip
    for name, base in bases.items():
        protection = shared_codec.protection(name)
        assert protection is not None
        assert protection.crc_signal == "crc"
        assert protection.data_ids == tuple(range(base, base + 16))
        assert shared_codec.message(name).autosar.e2e.data_ids == list(protection.data_ids)
    assert shared_codec.protection("VoltageCommand").counter_signal == "command_counter"
    assert shared_codec.protection("ForceMeasurement").counter_signal == "measurement_counter"
    assert shared_codec.protection("ControllerTelemetry") is None


def test_quantization_is_far_below_the_force_band_and_fits_the_voltage_limit(
    shared_codec: FrameCodec,
) -> None:
    force = shared_codec.message("ForceMeasurement").get_signal_by_name("force")
    position = shared_codec.message("ForceMeasurement").get_signal_by_name("position")
    voltage = shared_codec.message("VoltageCommand").get_signal_by_name("voltage_cmd")
    assert force.scale <= 1e-4 and force.minimum <= -800 and force.maximum >= 800
    assert force.scale / 2 < 2.0 / 1000  # quantization < 0.1 % of the +-2 N band
    assert position.scale <= 1e-6 and position.minimum <= -8 and position.maximum >= 8
    assert voltage.scale <= 1e-3 and voltage.minimum <= -30 and voltage.maximum >= 30
    assert 2 ** (voltage.length - 1) * voltage.scale >= 30  # +-30 V fits the raw range


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    force=st.floats(-800, 800),
    position=st.floats(-8, 8),
    voltage=st.floats(-30, 30),
)
def test_round_trip_error_is_within_half_a_step(
    shared_codec: FrameCodec, force: float, position: float, voltage: float
) -> None:
    codec = shared_codec  # encode advances its counters; a fresh receiver accepts any
    receiver = receiver_for(codec, "ForceMeasurement", "VoltageCommand")
    sample = receiver.accept(
        codec.encode("ForceMeasurement",
                     {"force": force, "position": position, "applied_command_counter": 0})
    )  # fmt: skip
    command = receiver.accept(
        codec.encode("VoltageCommand", {"voltage_cmd": voltage, "controller_mode": "adaptive"})
    )
    assert sample is not None and command is not None
    assert abs(sample.signals["force"] - force) <= 0.5e-4 + 1e-12
    assert abs(sample.signals["position"] - position) <= 0.5e-6 + 1e-12
    assert abs(command.signals["voltage_cmd"] - voltage) <= 0.5e-3 + 1e-12


# --- encoding -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALL_MESSAGES)
def test_round_trip_every_message(codec: FrameCodec, name: str) -> None:
    receiver = receiver_for(codec)
    msg = codec.encode(name, SAMPLES[name])
    assert msg.arbitration_id == codec.message(name).frame_id
    assert not msg.is_extended_id and msg.dlc == 8 and not msg.is_rx
    frame = receiver.accept(msg)
    assert frame is not None
    assert frame.name == name and frame.frame_id == msg.arbitration_id and frame.lost == 0
    assert_signals_match(frame.signals, SAMPLES[name])
    assert receiver.stats == {"accepted": 1, "rejected": EMPTY_REJECTED, "lost": 0, "resyncs": 0}


@pytest.mark.parametrize("name", PROTECTED)
def test_encoded_frames_pass_cantools_profile2_check(codec: FrameCodec, name: str) -> None:
    message = codec.message(name)
    for expected_counter in range(20):
        payload = bytes(codec.encode(name, SAMPLES[name]).data)
        assert payload[1] & 0x0F == expected_counter % 16
        assert check_profile2_crc(payload, message) is True


def test_sender_counter_advances_per_message(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)
    for expected in range(3):
        assert receiver.accept(codec.encode("VoltageCommand", SAMPLES["VoltageCommand"])).counter \
            == expected  # fmt: skip
    # another message has its own counter
    assert receiver.accept(codec.encode("PlantStatus", SAMPLES["PlantStatus"])).counter == 0
    assert receiver.accept(codec.encode("VoltageCommand", SAMPLES["VoltageCommand"])).counter == 3


def test_forced_counter_continues_the_sequence(codec: FrameCodec) -> None:
    assert codec.encode("VoltageCommand", SAMPLES["VoltageCommand"], counter=14).data[1] & 15 == 14
    assert codec.encode("VoltageCommand", SAMPLES["VoltageCommand"]).data[1] & 15 == 15
    assert codec.encode("VoltageCommand", SAMPLES["VoltageCommand"]).data[1] & 15 == 0


@pytest.mark.parametrize(
    ("signals", "named"),
    [
        ({"voltage_cmd": 30.5, "controller_mode": "adaptive"}, "voltage_cmd"),
        ({"voltage_cmd": -31.0, "controller_mode": "adaptive"}, "voltage_cmd"),
        ({"voltage_cmd": float("nan"), "controller_mode": "adaptive"}, "voltage_cmd"),
        ({"voltage_cmd": "high", "controller_mode": "adaptive"}, "voltage_cmd"),
        ({"voltage_cmd": 1.0, "controller_mode": "turbo"}, "controller_mode"),
        ({"voltage_cmd": 1.0, "controller_mode": 9}, "controller_mode"),
        ({"controller_mode": "adaptive"}, "voltage_cmd"),
        ({"voltage_cmd": 1.0, "controller_mode": "safe", "volts": 1}, "volts"),
        ({"voltage_cmd": 1.0, "controller_mode": "safe", "command_counter": 1}, "command_counter"),
        ({"voltage_cmd": 1.0, "controller_mode": "safe", "crc": 0}, "crc"),
    ],
)
def test_encode_errors_name_the_signal(codec: FrameCodec, signals: dict[str, object], named: str) -> None:
    with pytest.raises(FrameEncodeError, match=named) as caught:
        codec.encode("VoltageCommand", signals)
    assert isinstance(caught.value, BusError) and isinstance(caught.value, ValueError)


def test_failed_encode_does_not_advance_the_counter(codec: FrameCodec) -> None:
    with pytest.raises(FrameEncodeError):
        codec.encode("VoltageCommand", {"voltage_cmd": 99.0, "controller_mode": "safe"})
    assert codec.encode("VoltageCommand", SAMPLES["VoltageCommand"]).data[1] & 15 == 0


def test_bad_counter_and_unknown_message(codec: FrameCodec) -> None:
    with pytest.raises(FrameEncodeError, match=r"0\.\.15"):
        codec.encode("VoltageCommand", SAMPLES["VoltageCommand"], counter=16)
    with pytest.raises(FrameEncodeError, match="no E2E counter"):
        codec.encode("ControllerTelemetry", SAMPLES["ControllerTelemetry"], counter=1)
    with pytest.raises(UnknownMessageError, match="VoltageCommand"):
        codec.encode("VoltageComand", SAMPLES["VoltageCommand"])
    with pytest.raises(UnknownMessageError):
        FrameReceiver(["NoSuchMessage"], codec=codec)


# --- fast path == cantools ----------------------------------------------------------------


@settings(max_examples=500, deadline=None, derandomize=True)
@given(payload=st.binary(min_size=2, max_size=8), data_id=st.integers(0, 255))
def test_fast_crc_equals_cantools_profile2(payload: bytes, data_id: int) -> None:
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


def _signal_values(message: Any) -> st.SearchStrategy[dict[str, object]]:
    """Random in-range physical values for every signal the caller provides."""
    strategies = {}
    for signal in message.signals:
        if signal.name == "crc" or (signal.start == 8 and signal.length == 4 and message.autosar is not None):
            continue
        if signal.choices:
            strategies[signal.name] = st.sampled_from([str(c) for c in signal.choices.values()])
        elif isinstance(signal.scale, int) and isinstance(signal.offset, int):
            strategies[signal.name] = st.integers(int(signal.minimum), int(signal.maximum))
        else:
            strategies[signal.name] = st.floats(signal.minimum, signal.maximum)
    return st.fixed_dictionaries(strategies)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(data=st.data(), name=st.sampled_from(ALL_MESSAGES), counter=st.integers(0, 15))
def test_encode_and_accept_equal_cantools_on_random_values(
    shared_codec: FrameCodec, data: st.DataObject, name: str, counter: int
) -> None:
    codec = shared_codec
    message = shared_codec.message(name)
    values = data.draw(_signal_values(message))
    protection = shared_codec.protection(name)
    if protection is None:
        ours = codec.encode(name, values)  # no counter: the shared codec is stateless here
        reference = message.encode(values)
    else:
        ours = codec.encode(name, values, counter=counter)
        full = {**values, protection.counter_signal: counter, protection.crc_signal: 0}
        reference = bytes(apply_profile2_crc(message.encode(full), message))
    assert bytes(ours.data) == reference
    frame = receiver_for(codec, name).accept(ours)
    assert frame is not None
    assert frame.signals == message.decode(reference)


def test_every_message_uses_the_fast_path(shared_codec: FrameCodec) -> None:
    assert all(shared_codec.uses_fast_path(name) for name in ALL_MESSAGES)


@settings(max_examples=500, deadline=None, derandomize=True)
@given(name=st.sampled_from(ALL_MESSAGES), payload=st.binary(min_size=8, max_size=8))
def test_fast_decode_equals_cantools_on_random_payloads(
    shared_codec: FrameCodec, name: str, payload: bytes
) -> None:
    """Any bit pattern (raw enum values without a name, sign extremes) decodes alike."""
    message = shared_codec.message(name)
    protection = shared_codec.protection(name)
    data = bytearray(payload)
    if protection is not None:
        data[0] = profile2_crc(data, protection.data_ids[data[1] & 15])
    frame = FrameReceiver([name], codec=shared_codec).accept(
        can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)
    )
    assert frame is not None
    reference = message.decode(bytes(data))
    assert frame.signals == reference
    assert [type(value) for value in frame.signals.values()] == \
        [type(reference[key]) for key in frame.signals]  # fmt: skip


def test_values_the_fast_path_declines_still_encode_like_cantools(codec: FrameCodec) -> None:
    message = codec.message("ControllerStatus")
    running = message.get_signal_by_name("state").choices[1]  # a NamedSignalValue
    signals = {"state": running, "fault_code": "none", "cycle_count": 7, "voltage_ceiling": 12.0}
    ours = codec.encode("ControllerStatus", signals, counter=3)
    full = {**signals, "counter": 3, "crc": 0}
    assert bytes(ours.data) == bytes(apply_profile2_crc(message.encode(full), message))
    decoded = receiver_for(codec, "ControllerStatus").accept(ours)
    assert decoded is not None and decoded.signals["state"] == "running"


def test_numpy_values(codec: FrameCodec) -> None:
    numpy = pytest.importorskip("numpy")
    command = codec.encode("VoltageCommand", {"voltage_cmd": numpy.float64(1.5), "controller_mode": True})
    decoded = receiver_for(codec, "VoltageCommand").accept(command)
    assert decoded is not None and decoded.signals["voltage_cmd"] == pytest.approx(1.5)
    assert decoded.signals["controller_mode"] == "bang_bang_up"
    with pytest.raises(FrameEncodeError, match='signal "cycle_count": cannot encode a uint32'):
        codec.encode(
            "ControllerStatus",
            {
                "state": "running",
                "fault_code": "none",
                "cycle_count": numpy.uint32(7),
                "voltage_ceiling": 12.0,
            },
        )


# --- the receiver's rejections --------------------------------------------------------------


def test_bad_crc_is_rejected_and_counted(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)
    msg = codec.encode("ForceMeasurement", SAMPLES["ForceMeasurement"])
    for byte in range(8):
        corrupted = bytearray(msg.data)
        corrupted[byte] ^= 0x04
        assert receiver.accept(can.Message(arbitration_id=0x110, data=corrupted,
                                           is_extended_id=False)) is None  # fmt: skip
    assert receiver.stats["rejected"]["crc"] == 8
    assert receiver.stats["accepted"] == 0
    assert receiver.accept(msg) is not None  # the intact frame is still good


def test_payload_of_another_message_fails_the_crc(codec: FrameCodec) -> None:
    """The data ID differs per message: a frame routed to the wrong ID is refused."""
    receiver = receiver_for(codec)
    status = codec.encode("ControllerStatus", SAMPLES["ControllerStatus"])
    assert receiver.accept(can.Message(arbitration_id=0x710, data=status.data,
                                       is_extended_id=False)) is None  # fmt: skip
    assert receiver.stats["rejected"]["crc"] == 1


def test_duplicate_frame_is_rejected_as_stale(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)
    msg = codec.encode("VoltageCommand", SAMPLES["VoltageCommand"])
    assert receiver.accept(msg) is not None
    assert receiver.accept(msg) is None
    assert receiver.accept(msg) is None
    assert receiver.stats["rejected"]["stale"] == 2
    assert receiver.accept(codec.encode("VoltageCommand", SAMPLES["VoltageCommand"])) is not None


def test_older_frame_is_rejected_as_stale(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)
    old = codec.encode("VoltageCommand", SAMPLES["VoltageCommand"])
    assert receiver.accept(codec.encode("VoltageCommand", SAMPLES["VoltageCommand"])) is not None
    assert receiver.accept(old) is None
    assert receiver.stats["rejected"]["stale"] == 1


@pytest.mark.parametrize("length", [0, 1, 7, 9, 64])
def test_wrong_length_is_rejected(codec: FrameCodec, length: int) -> None:
    receiver = receiver_for(codec)
    data = (bytes(codec.encode("ForceMeasurement", SAMPLES["ForceMeasurement"]).data) * 8)[:length]
    msg = can.Message(arbitration_id=0x110, data=data, is_extended_id=False,
                      is_fd=length > 8)  # fmt: skip
    assert receiver.accept(msg) is None
    assert receiver.stats["rejected"] == {**EMPTY_REJECTED, "length": 1}


def test_unexpected_ids_are_rejected(codec: FrameCodec) -> None:
    controller_rx = receiver_for(codec, "ForceMeasurement", "PlantStatus")
    good = codec.encode("ForceMeasurement", SAMPLES["ForceMeasurement"])
    unexpected = [
        can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),  # not in DBC
        codec.encode("VoltageCommand", SAMPLES["VoltageCommand"]),  # in DBC, not listened to
        can.Message(arbitration_id=0x110, data=good.data, is_extended_id=True),  # 29-bit ID
        can.Message(arbitration_id=0x110, is_error_frame=True, is_extended_id=False),
        can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False),
    ]
    for msg in unexpected:
        assert controller_rx.accept(msg) is None
    assert controller_rx.stats["rejected"] == {**EMPTY_REJECTED, "unknown_id": len(unexpected)}
    assert controller_rx.listen_to == {"ForceMeasurement", "PlantStatus"}


def test_garbage_instead_of_a_message_is_counted_not_raised(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)
    assert receiver.accept(None) is None  # type: ignore[arg-type]
    assert receiver.accept("frame") is None  # type: ignore[arg-type]
    assert sum(receiver.stats["rejected"].values()) == 2


# --- counters: wrap, loss, resync ---------------------------------------------------------


def test_counter_wraps_without_loss(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)
    counters = []
    for _ in range(3 * COUNTER_MODULO + 5):
        frame = receiver.accept(codec.encode("ForceMeasurement", SAMPLES["ForceMeasurement"]))
        assert frame is not None and frame.lost == 0
        counters.append(frame.counter)
    assert counters[14:18] == [14, 15, 0, 1]
    assert receiver.stats["lost"] == 0 and receiver.stats["accepted"] == len(counters)


def test_counter_jumps_count_lost_frames(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)

    def send(counter: int) -> int | None:
        frame = receiver.accept(
            codec.encode("ForceMeasurement", SAMPLES["ForceMeasurement"], counter=counter)
        )
        return None if frame is None else frame.lost

    assert send(0) == 0  # first frame: any counter
    assert send(1) == 0  # jump of 1 = nothing lost
    assert send(3) == 1
    assert send(7) == 3
    assert send(14) == 6
    assert send(2) == 3  # wraps: 14 -> 2 is a jump of 4
    assert receiver.stats["lost"] == 1 + 3 + 6 + 3
    assert receiver.stats_for("ForceMeasurement")["lost"] == 13


def test_jump_beyond_max_delta_is_stale_and_resyncs(codec: FrameCodec) -> None:
    receiver = receiver_for(codec, max_delta_counter=DEFAULT_MAX_DELTA_COUNTER)

    def send(counter: int) -> DecodedFrame | None:
        return receiver.accept(codec.encode("VoltageCommand", SAMPLES["VoltageCommand"], counter=counter))

    assert send(0) is not None
    assert send(DEFAULT_MAX_DELTA_COUNTER) is not None  # largest accepted jump
    jump = DEFAULT_MAX_DELTA_COUNTER + DEFAULT_MAX_DELTA_COUNTER + 1 & 15
    assert send(jump) is None
    assert receiver.stats["rejected"]["stale"] == 1 and receiver.stats["resyncs"] == 0
    frame = send(jump + 1 & 15)  # in sequence after the jump: the receiver resyncs on it
    assert frame is not None and frame.lost == 0
    assert receiver.stats["resyncs"] == 1
    assert send(jump + 2 & 15) is not None


def test_an_old_frame_does_not_move_the_counter(codec: FrameCodec) -> None:
    """A command held back behind its successor (reorder) is stale, and the repeat of the
    successor (a lockstep re-send) must stay a repeat: taking the old frame's counter made it
    look new, and the drive applied one command twice."""
    receiver = receiver_for(codec)

    def send(counter: int) -> DecodedFrame | None:
        return receiver.accept(codec.encode("VoltageCommand", SAMPLES["VoltageCommand"], counter=counter))

    assert send(4) is not None and send(5) is not None
    assert send(4) is None  # old (a jump of 15)
    assert send(5) is None  # the re-send of 5: still a repeat
    assert send(6) is not None and receiver.stats["resyncs"] == 0


def test_reset_forgets_the_counter(codec: FrameCodec) -> None:
    receiver = receiver_for(codec)
    msg = codec.encode("PlantStatus", SAMPLES["PlantStatus"])
    assert receiver.accept(msg) is not None
    receiver.reset()
    assert receiver.accept(msg) is not None  # same counter again, but history was reset
    assert receiver.stats["accepted"] == 2


def test_unprotected_telemetry_has_no_counter(codec: FrameCodec) -> None:
    receiver = receiver_for(codec, "ControllerTelemetry")
    msg = codec.encode("ControllerTelemetry", SAMPLES["ControllerTelemetry"])
    first, second = receiver.accept(msg), receiver.accept(msg)
    assert first is not None and second is not None and first.counter is None


def test_receivers_are_independent(codec: FrameCodec) -> None:
    msg = codec.encode("ForceMeasurement", SAMPLES["ForceMeasurement"])
    one, two = receiver_for(codec), receiver_for(codec)
    assert one.accept(msg) is not None and two.accept(msg) is not None


# --- fuzz: 100,000 random frames, never an exception ----------------------------------------

FUZZ_BATCHES = 20
FUZZ_BATCH_SIZE = 5_000  # 20 x 5,000 = 100,000 frames


def _random_frame(rng: random.Random, codec: FrameCodec, ids: list[int]) -> can.Message:
    arbitration_id = rng.choice(ids) if rng.random() < 0.6 else rng.randrange(0x800)
    data = bytearray(rng.randbytes(8 if rng.random() < 0.5 else rng.randrange(9)))
    name = codec.database.get_message_by_frame_id(arbitration_id).name \
        if arbitration_id in ids else None  # fmt: skip
    protection = codec.protection(name) if name else None
    if protection is not None and len(data) >= 2 and rng.random() < 0.3:
        data[0] = profile2_crc(data, protection.data_ids[data[1] & 15])  # reaches the decoder
    return can.Message(
        arbitration_id=arbitration_id,
        data=data,
        is_extended_id=rng.random() < 0.05,
        is_error_frame=rng.random() < 0.01,
        is_remote_frame=rng.random() < 0.01,
    )


@settings(max_examples=FUZZ_BATCHES, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_random_frames_never_raise(shared_codec: FrameCodec, seed: int) -> None:
    rng = random.Random(seed)
    ids = [message.frame_id for message in shared_codec.database.messages]
    receiver = FrameReceiver(ALL_MESSAGES, codec=shared_codec)
    accepted = 0
    for _ in range(FUZZ_BATCH_SIZE):
        frame = receiver.accept(_random_frame(rng, shared_codec, ids))
        accepted += frame is not None
    stats = receiver.stats
    assert stats["accepted"] == accepted
    assert stats["accepted"] + sum(stats["rejected"].values()) == FUZZ_BATCH_SIZE
    assert stats["rejected"]["decode"] == 0


# --- DBC errors -----------------------------------------------------------------------------


def test_missing_dbc_names_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere.dbc"
    with pytest.raises(DbcError, match=r"nowhere\.dbc") as caught:
        FrameCodec(missing)
    assert isinstance(caught.value.__cause__, FileNotFoundError)


def test_malformed_dbc_names_the_file(tmp_path: Path) -> None:
    broken = tmp_path / "broken.dbc"
    broken.write_text(DEFAULT_DBC.read_text().replace("BO_ 256 VoltageCommand: 8", "BO_ 256 :"))
    with pytest.raises(DbcError, match=r"broken\.dbc") as caught:
        FrameCodec(broken)
    assert caught.value.__cause__ is not None


def test_bad_e2e_data_ids_are_refused(tmp_path: Path) -> None:
    text = DEFAULT_DBC.read_text().replace('BO_ 256 "0x10,0x11,', 'BO_ 256 "0x10,')
    bad = tmp_path / "bad_ids.dbc"
    bad.write_text(text)
    with pytest.raises(DbcError, match=r"VoltageCommand.*16 data IDs"):
        FrameCodec(bad)


@pytest.mark.parametrize(
    ("old", "new", "refusal"),
    [
        ('"E2ECounterSignal" BO_ 256 "command_counter"', '"E2ECounterSignal" BO_ 256 "controller_mode"',
         r"VoltageCommand attribute E2ECounterSignal: profile 2 puts it at start bit 8"),
        ('"E2ECRCSignal" BO_ 272 "crc"', '"E2ECRCSignal" BO_ 272 "crc_byte"',
         r"ForceMeasurement attribute E2ECRCSignal names 'crc_byte'"),
        ('BA_ "E2ECounterSignal" BO_ 1792 "counter";\n', "",
         r"ControllerStatus attribute E2ECounterSignal is missing"),
        ('"E2ECRCPolynomial" BO_ 1808 47', '"E2ECRCPolynomial" BO_ 1808 7',
         r"PlantStatus attribute E2ECRCPolynomial is 0x07; profile 2 fixes it to 0x2F"),
    ],
)  # fmt: skip
def test_e2e_attributes_that_are_not_profile2_are_refused(
    tmp_path: Path, old: str, new: str, refusal: str
) -> None:
    text = DEFAULT_DBC.read_text()
    assert old in text
    bad = tmp_path / "bad_e2e.dbc"
    bad.write_text(text.replace(old, new))
    with pytest.raises(DbcError, match=refusal):
        FrameCodec(bad)


def test_counter_of_reads_the_e2e_counter(codec: FrameCodec) -> None:
    for expected in (5, 6, 7):
        msg = codec.encode("VoltageCommand", SAMPLES["VoltageCommand"], counter=expected)
        assert codec.counter_of(msg) == expected
    assert codec.counter_of(codec.encode("ControllerTelemetry", SAMPLES["ControllerTelemetry"])) is None
    with pytest.raises(UnknownMessageError, match="0x123"):
        codec.counter_of(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))


# --- following a run with cantools ----------------------------------------------------------


@pytest.mark.slow
def test_cantools_decode_reads_a_candump_log(tmp_path: Path, codec: FrameCodec) -> None:
    log_path = tmp_path / "run.log"
    writer = open_bus_log(log_path)
    for index, name in enumerate(["VoltageCommand", "ForceMeasurement", "ControllerStatus"]):
        msg = codec.encode(name, SAMPLES[name])
        msg.timestamp = 1_700_000_000.0 + index * 0.001
        writer.on_message_received(msg)
    writer.stop()
    assert log_path.read_text().startswith("(1700000000.000000) vcan0 100#")
    with log_path.open() as log:
        result = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", "--single-line", str(DEFAULT_DBC)],
            stdin=log, capture_output=True, text=True, timeout=60, check=True,
        )  # fmt: skip
    lines = result.stdout.splitlines()
    assert "VoltageCommand(" in lines[0] and "voltage_cmd: 12.345 V" in lines[0]
    assert "controller_mode: bang_bang_up" in lines[0]
    assert "ForceMeasurement(" in lines[1] and "force: -123.4567" in lines[1]
    assert "ControllerStatus(" in lines[2] and "state: running" in lines[2]
