"""A third party with plain cantools and bus/rtforce.dbc alone can check a frame's E2E CRC.

Nothing here imports the codec to check a frame: the DBC's attributes name the CRC and counter
signals, the data IDs and the CRC-8 parameters, and a bitwise CRC-8 written out below computes
the CRC. The frames checked are the codec's.
"""

from __future__ import annotations

import random

import cantools
import pytest

from bus.codec import DEFAULT_DBC, FrameCodec

SAMPLES: dict[str, dict[str, object]] = {
    "VoltageCommand": {"voltage_cmd": -7.25, "controller_mode": "bang_bang_down"},
    "ForceMeasurement": {"force": 12.3456, "position": -0.654321, "applied_command_counter": 3},
    "ControllerStatus": {
        "state": "running",
        "fault_code": "none",
        "cycle_count": 987654,
        "voltage_ceiling": 12.0,
    },
    "PlantStatus": {"state": "running", "watchdog_tripped": 0, "applied_voltage": 1.5, "fault_code": "none"},
    "ControllerEstimate": {"trusted": 0, "k_env": 1234.56, "k_env_std": 167772.15},
}


def crc8(data: bytes, polynomial: int, init: int, xor_out: int) -> int:
    """Bitwise CRC-8, MSB first, no reflection (the textbook shift register)."""
    crc = init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ polynomial) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ xor_out


def third_party_crc_ok(database: cantools.database.can.Database, frame_id: int, data: bytes) -> bool:
    """Check one frame's CRC from the DBC's E2E attributes only."""
    message = database.get_message_by_frame_id(frame_id)
    attributes = {name: attribute.value for name, attribute in message.dbc.attributes.items()}
    crc_signal = message.get_signal_by_name(attributes["E2ECRCSignal"])
    assert crc_signal.length == 8 and crc_signal.start % 8 == 0  # a whole byte, as profile 2 has it
    decoded = message.decode(data, decode_choices=False, scaling=False)
    data_ids = [int(item, 0) for item in attributes["E2EDataIDList"].split(",")]
    data_id = data_ids[decoded[attributes["E2ECounterSignal"]]]
    crc_byte = crc_signal.start // 8
    covered = data[:crc_byte] + data[crc_byte + 1 :] + bytes([data_id])
    expected = crc8(
        covered, attributes["E2ECRCPolynomial"], attributes["E2ECRCInit"], attributes["E2ECRCXorOut"]
    )
    return decoded[crc_signal.name] == expected


@pytest.fixture(scope="module")
def database() -> cantools.database.can.Database:
    return cantools.database.load_file(DEFAULT_DBC)


def test_the_dbc_declares_profile2_for_every_protected_message(
    database: cantools.database.can.Database,
) -> None:
    protected = [
        message.name
        for message in database.messages
        if message.dbc.attributes["E2EProfile"].value
        == database.dbc.attribute_definitions["E2EProfile"].choices.index("Profile2")
    ]
    assert sorted(protected) == sorted(SAMPLES)
    for name in protected:
        attributes = database.get_message_by_name(name).dbc.attributes
        assert {
            "E2ECRCSignal", "E2ECounterSignal", "E2EDataIDList",
            "E2ECRCPolynomial", "E2ECRCInit", "E2ECRCXorOut",
        } <= set(attributes)  # fmt: skip


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_third_party_check_accepts_every_counter_of_codec_frames(
    database: cantools.database.can.Database, name: str
) -> None:
    codec = FrameCodec()
    for _ in range(16):  # every counter value, so every data ID
        msg = codec.encode(name, SAMPLES[name])
        assert third_party_crc_ok(database, msg.arbitration_id, bytes(msg.data))


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_third_party_check_refuses_a_flipped_bit(database: cantools.database.can.Database, name: str) -> None:
    codec = FrameCodec()
    chooser = random.Random(name)
    for counter in range(16):
        data = bytearray(codec.encode(name, SAMPLES[name], counter=counter).data)
        bit = chooser.randrange(64)
        data[bit // 8] ^= 1 << (bit % 8)
        frame_id = codec.message(name).frame_id
        assert not third_party_crc_ok(database, frame_id, bytes(data)), f"bit {bit}"


def test_third_party_check_refuses_another_messages_data_ids(
    database: cantools.database.can.Database,
) -> None:
    """The same payload under another protected ID fails: the data IDs tell the messages apart."""
    codec = FrameCodec()
    status = codec.encode("ControllerStatus", SAMPLES["ControllerStatus"])
    plant_status_id = codec.message("PlantStatus").frame_id
    assert third_party_crc_ok(database, status.arbitration_id, bytes(status.data))
    assert not third_party_crc_ok(database, plant_status_id, bytes(status.data))


def test_the_reference_crc8_is_crc8_autosar() -> None:
    """Check value of CRC-8/AUTOSAR (the CRC catalogue: "123456789" -> 0xDF)."""
    assert crc8(b"123456789", 0x2F, 0xFF, 0xFF) == 0xDF
