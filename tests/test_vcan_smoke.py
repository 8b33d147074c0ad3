"""Smoke tests of the real SocketCAN path: python-can and can-utils on a vcan interface.

Skipped without the interface, except under RTFORCE_REQUIRE_VCAN=1 (CI, the VM), where
they fail.  Timeouts are generous: in CI these run in an emulated (TCG) VM.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from collections.abc import Iterator

import can
import pytest

from tests.vcan_support import VCAN_CHANNEL, have_vcan, requires_vcan

pytestmark = requires_vcan

TIMEOUT_S = 10.0


def open_bus(can_id: int, extended: bool = False) -> can.BusABC:
    """A socketcan bus on VCAN_CHANNEL that only hears `can_id` (tests may share the bus)."""
    return can.Bus(
        interface="socketcan",
        channel=VCAN_CHANNEL,
        can_filters=[{"can_id": can_id, "can_mask": 0x1FFFFFFF, "extended": extended}],
    )


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a, b = open_bus(0x321), open_bus(0x321)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def can_util(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found: apt-get install can-utils")
    return path


def test_channel_is_a_can_interface() -> None:
    assert have_vcan(), f"{VCAN_CHANNEL!r} is not an existing SocketCAN interface"


def test_python_can_round_trip(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = bus_pair
    a.send(can.Message(arbitration_id=0x321, data=b"\x01\x02\x03", is_extended_id=False))
    got = b.recv(timeout=TIMEOUT_S)
    assert got is not None, "b received nothing"
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x321, b"\x01\x02\x03", False)
    assert got.channel == VCAN_CHANNEL

    b.send(can.Message(arbitration_id=0x321, data=b"\xff" * 8, is_extended_id=False))
    back = a.recv(timeout=TIMEOUT_S)
    assert back is not None, "a received nothing"
    assert bytes(back.data) == b"\xff" * 8
    assert a.recv(timeout=0.2) is None, "a heard its own frame or a duplicate"


def test_cansend_is_received_by_python_can() -> None:
    with open_bus(0x123) as bus:
        subprocess.run([can_util("cansend"), VCAN_CHANNEL, "123#DEADBEEF"], check=True, timeout=TIMEOUT_S)
        got = bus.recv(timeout=TIMEOUT_S)
    assert got is not None, "python-can received nothing from cansend"
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x123, b"\xde\xad\xbe\xef", False)


def test_candump_captures_python_can_frame() -> None:
    dump = subprocess.Popen(
        [can_util("candump"), "-L", "-n", "1", f"{VCAN_CHANNEL},1ABCDE01:1FFFFFFF"],
        stdout=subprocess.PIPE,
        text=True,
    )
    msg = can.Message(arbitration_id=0x1ABCDE01, data=b"\xca\xfe", is_extended_id=True)
    try:
        with open_bus(0x1ABCDE01, extended=True) as bus:
            deadline = time.monotonic() + TIMEOUT_S
            while dump.poll() is None and time.monotonic() < deadline:
                bus.send(msg)  # candump may not be listening yet: resend until it has one
                time.sleep(0.1)
        out, _ = dump.communicate(timeout=TIMEOUT_S)
    finally:
        dump.kill()
    line = out.strip()
    assert re.fullmatch(rf"\(\d+\.\d+\) {re.escape(VCAN_CHANNEL)} 1ABCDE01#CAFE", line), line
