"""Authenticated frames (bus.secoc): the key file, the frame layout, and what an attacker gets through."""

from __future__ import annotations

import os
import random
import re
import time
from collections import Counter
from pathlib import Path

import can
import numpy as np
import pytest

from bus.codec import FrameCodec
from bus.errors import DbcError
from bus.secoc import (
    SECOC_FRAME_LENGTH,
    FreshnessClock,
    SecOCCodec,
    SecOCKeyError,
    SecOCReceiver,
    load_key,
    write_key_file,
)
from rtforce.core.bus_auth import node_codec, node_receiver, require_authentication
from rtforce.core.config import Config, ConfigError, load_config, parse_config

COMMAND = {"voltage_cmd": 1.5, "controller_mode": "adaptive"}
STATUS = {"state": "running", "fault_code": "none", "cycle_count": 7}


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    path = tmp_path / "secoc.key"
    write_key_file(path)
    return path


@pytest.fixture
def key(key_file: Path) -> bytes:
    return load_key(key_file)


def _pair(key: bytes, *listen: str) -> tuple[SecOCCodec, SecOCReceiver]:
    names = listen or ("VoltageCommand", "ControllerStatus")
    return SecOCCodec(FrameCodec(), key), SecOCReceiver(names, codec=SecOCCodec(FrameCodec(), key))


# ------------------------------------------------------------------------------------ key file
def test_a_key_file_readable_by_others_is_refused_in_one_line(key_file):
    key_file.chmod(0o644)
    with pytest.raises(SecOCKeyError, match=r"mode 0644; it must be 0600 \(chmod 600") as info:
        load_key(key_file)
    assert "\n" not in str(info.value)


def test_a_symlink_a_short_key_and_a_missing_file_are_refused(tmp_path, key_file):
    link = tmp_path / "link.key"
    link.symlink_to(key_file)
    with pytest.raises(SecOCKeyError):
        load_key(link)
    short = tmp_path / "short.key"
    short.write_text("00" * 8)
    short.chmod(0o600)
    with pytest.raises(SecOCKeyError, match="16 or 32"):
        load_key(short)
    with pytest.raises(SecOCKeyError, match="No such file"):
        load_key(tmp_path / "absent.key")


def test_the_key_file_is_written_0600_and_read_back(tmp_path):
    path = tmp_path / "k"
    key = write_key_file(path, 32)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert load_key(path) == key and len(key) == 32


# ------------------------------------------------------------------------------------ layout
def test_an_authenticated_frame_is_the_classic_frame_plus_freshness_and_mac(key):
    sender, receiver = _pair(key)
    plain = FrameCodec().encode("VoltageCommand", COMMAND)
    msg = sender.encode("VoltageCommand", COMMAND)
    assert msg.is_fd and len(msg.data) == SECOC_FRAME_LENGTH == 24
    assert msg.arbitration_id == plain.arbitration_id
    assert bytes(msg.data[:8]) == bytes(plain.data)  # same E2E counter 0, same CRC
    freshness = int.from_bytes(msg.data[8:16], "little")
    assert abs(freshness - time.time_ns()) < 5e9
    assert sender.counter_of(msg) == 0
    frame = receiver.accept(msg)
    assert frame is not None and frame.signals["voltage_cmd"] == 1.5 and frame.counter == 0


def test_the_mac_is_aes_cmac_over_data_id_pdu_and_freshness_as_documented(key):
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    msg = SecOCCodec(FrameCodec(), key).encode("VoltageCommand", COMMAND)
    data_id = FrameCodec().message("VoltageCommand").dbc.attributes["SecOCDataID"].value
    reference = cmac.CMAC(algorithms.AES(key))
    reference.update(data_id.to_bytes(2, "little") + bytes(msg.data[:16]))
    assert reference.finalize()[:8] == bytes(msg.data[16:24])


def test_freshness_strictly_increases_even_when_the_clock_stands_still(monkeypatch):
    clock = FreshnessClock()
    monkeypatch.setattr(time, "time_ns", lambda: 1_000)
    assert [clock.next() for _ in range(3)] == [1_000, 1_001, 1_002]


def test_a_dbc_without_the_secoc_attributes_is_refused(tmp_path, key):
    text = Path(FrameCodec().dbc_path).read_text().replace('BA_ "SecOCMacLength" BO_ 256 64;', "")
    dbc = tmp_path / "no-mac.dbc"
    dbc.write_text(text)
    with pytest.raises(DbcError, match="VoltageCommand: attribute SecOCMacLength must be 64"):
        SecOCCodec(FrameCodec(dbc), key)


# ---------------------------------------------------------------------------- restarts
def test_a_restarted_sender_is_accepted_and_its_old_frames_are_not(key):
    first, receiver = _pair(key)
    old = [first.encode("VoltageCommand", COMMAND) for _ in range(3)]
    assert all(receiver.accept(msg) is not None for msg in old)
    restarted = SecOCCodec(FrameCodec(), key)  # E2E counter back at 0, freshness from the clock
    # its first frame passes SecOC; the E2E counter jump is stale there, as without SecOC, and
    # the receiver re-synchronises on the next one
    assert receiver.accept(restarted.encode("VoltageCommand", COMMAND)) is None
    assert receiver.accept(restarted.encode("VoltageCommand", COMMAND)) is not None
    assert all(receiver.accept(msg) is None for msg in old)
    stats = receiver.stats
    assert (stats["rejected"]["stale_freshness"], stats["rejected"]["stale"], stats["resyncs"]) == (3, 1, 1)


def test_a_restarted_receiver_refuses_frames_older_than_the_freshness_window(key):
    sender = SecOCCodec(FrameCodec(), key)
    recorded = sender.encode("VoltageCommand", COMMAND)
    time.sleep(0.02)
    receiver = SecOCReceiver(["VoltageCommand"], codec=SecOCCodec(FrameCodec(), key), freshness_window_s=0.01)
    assert receiver.accept(recorded) is None
    assert receiver.stats["rejected"]["stale_freshness"] == 1
    assert receiver.accept(sender.encode("VoltageCommand", COMMAND)) is not None


# ------------------------------------------------------------------------------- attacks
ATTACKS = ("replay", "reorder", "forged", "bit_flip", "classic", "wrong_key", "other_id", "truncated")
EXPECTED_REASON = {
    "replay": "stale_freshness",
    "reorder": "stale_freshness",
    "forged": "bad_mac",
    "bit_flip": "bad_mac",
    "classic": "unauthenticated",
    "wrong_key": "bad_mac",
    "other_id": "bad_mac",
    "truncated": "length",
}


def _attack(kind: str, rng: random.Random, sender: SecOCCodec, history: list, foreign: SecOCCodec, deliver):
    """One attack frame of ``kind`` (the genuine traffic around it goes through ``deliver``)."""
    command_id = history[0].arbitration_id
    if kind == "replay":
        return history[rng.randrange(len(history))]
    if kind == "reorder":  # a genuine frame held back until the next one went by
        held = sender.encode("VoltageCommand", COMMAND)
        deliver(sender.encode("VoltageCommand", COMMAND))
        return held
    if kind == "forged":
        return can.Message(
            arbitration_id=command_id, is_extended_id=False, is_fd=True, data=rng.randbytes(24)
        )
    if kind == "bit_flip":  # fresh and genuine but for one bit: PDU, freshness or MAC
        data = bytearray(sender.encode("VoltageCommand", COMMAND).data)
        data[rng.randrange(24)] ^= 1 << rng.randrange(8)
        return can.Message(arbitration_id=command_id, is_extended_id=False, is_fd=True, data=data)
    if kind == "classic":  # the attack: a valid E2E frame at 12 V
        return sender.plain.encode("VoltageCommand", {"voltage_cmd": 12.0, "controller_mode": "adaptive"})
    if kind == "wrong_key":
        return foreign.encode("VoltageCommand", {"voltage_cmd": 12.0, "controller_mode": "adaptive"})
    if kind == "other_id":  # a fresh genuine status frame moved onto the command's ID
        status = sender.encode("ControllerStatus", STATUS)
        return can.Message(arbitration_id=command_id, is_extended_id=False, is_fd=True, data=status.data)
    if kind == "truncated":
        data = sender.encode("VoltageCommand", COMMAND).data[:20]
        return can.Message(arbitration_id=command_id, is_extended_id=False, is_fd=True, data=data)
    raise AssertionError(kind)


def run_attacks(key: bytes, count: int, seed: int = 0) -> tuple[int, Counter, dict]:
    """``count`` attack frames interleaved with genuine traffic; returns (attacks accepted,
    attacks by kind, the receiver's stats). Every genuine frame delivered must be accepted."""
    rng = random.Random(seed)
    sender, receiver = _pair(key)
    foreign = SecOCCodec(FrameCodec(), os.urandom(16))
    history: list[can.Message] = []

    def deliver(msg: can.Message) -> None:
        assert receiver.accept(msg) is not None, "a genuine frame was refused"
        history.append(msg)

    accepted, kinds = 0, Counter()
    for i in range(count):
        deliver(sender.encode("VoltageCommand", COMMAND))
        kind = ATTACKS[i % len(ATTACKS)]
        kinds[kind] += 1
        accepted += receiver.accept(_attack(kind, rng, sender, history, foreign, deliver)) is not None
    return accepted, kinds, receiver.stats


def _expected_rejections(kinds: Counter) -> Counter:
    expected: Counter = Counter()
    for kind, n in kinds.items():
        expected[EXPECTED_REASON[kind]] += n
    return expected


def test_crafted_replayed_and_reordered_frames_are_all_refused_each_counted_by_reason(key):
    accepted, kinds, stats = run_attacks(key, 10_000)
    assert accepted == 0
    rejected = {reason: n for reason, n in stats["rejected"].items() if n}
    assert rejected == dict(_expected_rejections(kinds))
    assert stats["accepted"] == 10_000 + kinds["reorder"]  # the genuine frames, all of them


@pytest.mark.slow
def test_a_hundred_thousand_attack_frames_get_none_through(key, capsys):
    accepted, kinds, stats = run_attacks(key, 100_000, seed=1)
    with capsys.disabled():
        print(f"\nSecOC attacks: {sum(kinds.values())} sent, {accepted} accepted; by kind {dict(kinds)}")
        print(f"receiver: accepted {stats['accepted']} genuine, rejected {stats['rejected']}")
    assert accepted == 0
    assert {r: n for r, n in stats["rejected"].items() if n} == dict(_expected_rejections(kinds))


def test_a_plain_receiver_cannot_read_authenticated_frames_and_vice_versa(key):
    """Both ends must agree: a node left on E2E only sees every authenticated frame as the wrong length."""
    from bus.codec import FrameReceiver

    plain_rx = FrameReceiver(["VoltageCommand"])
    assert plain_rx.accept(SecOCCodec(FrameCodec(), key).encode("VoltageCommand", COMMAND)) is None
    assert plain_rx.stats["rejected"]["length"] == 1


# ----------------------------------------------------------------------------- configuration
def _secoc_config(key_file: Path, **gateway) -> Config:
    return parse_config({"bus": {"authentication": "secoc", "key_file": str(key_file)}, "gateway": gateway})


def test_the_default_is_plain_e2e_frames():
    config = Config()
    assert config.bus.authentication == "none"
    codec = node_codec(config)
    assert type(codec) is FrameCodec
    assert not codec.encode("VoltageCommand", COMMAND).is_fd


def test_configured_nodes_send_and_check_authenticated_frames(key_file):
    config = _secoc_config(key_file)
    codec = node_codec(config)
    assert isinstance(codec, SecOCCodec) and node_codec(config, codec) is codec
    receiver = node_receiver(config, ["VoltageCommand"], node_codec(config))
    assert isinstance(receiver, SecOCReceiver)
    assert receiver.accept(codec.encode("VoltageCommand", COMMAND)) is not None
    assert receiver.accept(FrameCodec().encode("VoltageCommand", COMMAND)) is None


def test_a_bad_key_file_is_a_one_line_config_error(key_file, tmp_path):
    key_file.chmod(0o640)
    with pytest.raises(ConfigError, match=r"^\[bus\] key_file: key file .* mode 0640"):
        node_codec(_secoc_config(key_file))
    with pytest.raises(ConfigError, match="needs a key file"):
        node_codec(parse_config({"bus": {"authentication": "secoc"}}))
    with pytest.raises(ConfigError, match="must be one of"):
        parse_config({"bus": {"authentication": "hmac"}})


def test_the_gateway_can_require_authentication(key_file):
    with pytest.raises(ConfigError, match="require_authentication: refusing to start"):
        require_authentication(parse_config({"gateway": {"require_authentication": True}}))
    require_authentication(_secoc_config(key_file, require_authentication=True))


# ------------------------------------------------------------------------------------- HIL
@pytest.mark.slow
def test_lockstep_with_authentication_is_the_simulation_sample_by_sample(tmp_path, key_file):
    from rtforce.simulate import simulate
    from rtforce.system import build_system
    from tests.hil_support import WIRE_TOML, read_report, read_traces, rtforce

    config_file = tmp_path / "secoc.toml"
    config_file.write_text(WIRE_TOML + f'[bus]\nauthentication = "secoc"\nkey_file = "{key_file}"\n')
    out = tmp_path / "run"
    seconds = 2.0
    result = rtforce("hil", "--mode", "lockstep", "--gains", "0.01,0.1,9.263", "--duration", str(seconds),
                     "--report", str(out), "--config", str(config_file), timeout=900)  # fmt: skip
    assert result.returncode == 0, result.stderr
    report, traces = read_report(out), read_traces(out)
    run = traces["segment"] == "run"
    assert run.sum() == round(seconds * 1000) == report["tracked_samples"]
    expected = simulate(build_system(load_config(config_file)), (0.01, 0.1, 9.263), seconds)["traces"]
    np.testing.assert_array_equal(traces["force"][run], expected.force[0])
    np.testing.assert_array_equal(traces["command"][run], expected.command[0])
    assert report["faults"] == []
    rejected = report["frames"]["rejected"]
    # a command re-sent because its answer was slow comes back as a duplicate: stale freshness
    assert all(n == 0 for reason, n in rejected.items() if reason != "stale_freshness"), rejected
    assert rejected["stale_freshness"] <= report["frames"]["resent"]
    assert report["frames"]["lost"] == 0
    plant_rejected = report["plant"]["frames"]["rejected"]  # the plant checked SecOC too
    assert plant_rejected["bad_mac"] == plant_rejected["unauthenticated"] == 0
    # every frame on the wire is CAN FD with 24 bytes (candump -L: ID##, flags nibble, 48 hex digits)
    fd_frame = re.compile(r" [0-9A-F]{3}##[0-9A-F]{49}( [RT])?$")
    frames = [line for line in (out / "bus.log").read_text().splitlines() if line.strip()]
    assert frames and all(fd_frame.search(line) for line in frames)


# --------------------------------------------------------------------------------- gateway
def _gateway_refusal(tmp_path: Path, toml: str, capsys) -> str:
    from rtforce.cli.main import main

    config = tmp_path / "gateway.toml"
    config.write_text(
        toml + '\n[gateway]\nbus = "socketcan:vcan7"\nbitrate = 0\nrequire_authentication = true\n'
    )
    assert main(["gateway", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rtforce gateway: error: "), err
    return err[0]


def test_the_gateway_refuses_to_start_without_authentication_when_required(tmp_path, capsys):
    assert "require_authentication: refusing to start" in _gateway_refusal(tmp_path, "", capsys)


def test_the_gateway_refuses_a_key_file_others_can_read(tmp_path, key_file, capsys):
    key_file.chmod(0o644)
    toml = f'[bus]\nauthentication = "secoc"\nkey_file = "{key_file}"\n'
    assert "mode 0644; it must be 0600" in _gateway_refusal(tmp_path, toml, capsys)


def test_the_gateway_monitor_checks_authenticated_frames(key):
    from rtforce.gateway.monitor import BusMonitor

    sender = SecOCCodec(FrameCodec(), key)
    monitor = BusMonitor(SecOCCodec(FrameCodec(), key))
    status = sender.encode("ControllerStatus", STATUS)
    for msg in (status, status, FrameCodec().encode("ControllerStatus", STATUS)):
        monitor.on_message_received(msg)
    seen = monitor.snapshot()
    assert seen["heartbeats"] == 1 and seen["controller"]["cycle_count"] == 7
    assert seen["frames"]["rejected"]["stale_freshness"] == seen["frames"]["rejected"]["unauthenticated"] == 1


# ------------------------------------------------------------------------------ transports
def test_the_local_and_virtual_buses_carry_authenticated_fd_frames(key):
    from bus.local import LocalBus, PrivateBus

    msg = SecOCCodec(FrameCodec(), key).encode("VoltageCommand", COMMAND)
    with PrivateBus() as private:
        a, b = LocalBus(str(private.path)), LocalBus(str(private.path))
        v1, v2 = (can.Bus(interface="virtual", channel="secoc-test") for _ in range(2))
        try:
            for sender, receiver in ((a, b), (v1, v2)):
                sender.send(msg)
                got = receiver.recv(2.0)
                assert (
                    got is not None
                    and got.is_fd
                    and got.bitrate_switch
                    and bytes(got.data) == bytes(msg.data)
                )
        finally:
            for bus in (a, b, v1, v2):
                bus.shutdown()


@pytest.mark.slow
def test_the_hub_carries_authenticated_fd_frames(key):
    from bus.hub import Hub
    from bus.transport import open_bus

    msg = SecOCCodec(FrameCodec(), key).encode("VoltageCommand", COMMAND)
    with Hub() as hub:
        a, b = open_bus(hub.spec), open_bus(hub.spec)
        try:
            a.send(msg)
            got = b.recv(5.0)
            assert got is not None and got.is_fd and bytes(got.data) == bytes(msg.data)
        finally:
            a.shutdown()
            b.shutdown()


def test_socketcan_buses_open_with_fd_frames_enabled(monkeypatch):
    from bus import transport

    opened = {}
    monkeypatch.setattr(transport.can, "Bus", lambda **kwargs: opened.update(kwargs) or object())
    transport.open_bus("socketcan:vcan0")
    assert opened["fd"] is True
    transport.open_bus("socketcan:vcan0", fd=False)
    assert opened["fd"] is False


@pytest.mark.slow
def test_hil_with_a_key_file_others_can_read_stops_before_any_frame_with_exit_2(tmp_path, key_file):
    from tests.hil_support import rtforce

    key_file.chmod(0o604)
    config_file = tmp_path / "secoc.toml"
    config_file.write_text(f'[bus]\nauthentication = "secoc"\nkey_file = "{key_file}"\n')
    out = tmp_path / "run"
    result = rtforce("hil", "--mode", "lockstep", "--duration", "0.1", "--config", str(config_file),
                     "--report", str(out), timeout=120)  # fmt: skip
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if "error" in line]
    assert errors == [f"rtforce hil: error: [bus] key_file: key file {key_file} has mode 0604; "
                      f"it must be 0600 (chmod 600 {key_file})"]  # fmt: skip
    assert not (out / "bus.log").exists()
