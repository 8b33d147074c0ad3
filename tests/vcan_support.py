"""Shared helpers for tests that need a real SocketCAN interface (marker ``vcan``).

The whole API::

    from tests.vcan_support import VCAN_CHANNEL, have_vcan, requires_vcan

    @requires_vcan                  # or, for a whole module: pytestmark = requires_vcan
    def test_something():
        with can.Bus(interface="socketcan", channel=VCAN_CHANNEL) as bus:
            ...

* ``VCAN_CHANNEL``: the interface to use, ``$RTFORCE_VCAN_CHANNEL`` (default ``vcan0``).
* ``have_vcan()``: True when that interface exists and is a CAN device.
* ``requires_vcan``: marks a test (function, class or module) ``vcan`` and skips it when
  ``have_vcan()`` is false, except under ``RTFORCE_REQUIRE_VCAN=1`` (CI and the VM set it):
  there a missing channel makes the tests run, and fail, instead of silently skipping.

Run them with ``pytest -m vcan`` (natively, or in a VM: see docs/vcan-vm.md).
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any, TypeVar

import pytest

__all__ = ["VCAN_CHANNEL", "have_vcan", "requires_vcan"]

VCAN_CHANNEL: str = os.environ.get("RTFORCE_VCAN_CHANNEL", "vcan0")
_REQUIRE_VCAN = os.environ.get("RTFORCE_REQUIRE_VCAN", "") == "1"
_ARPHRD_CAN = 280  # /sys/class/net/<if>/type of a CAN interface

T = TypeVar("T")


def have_vcan(channel: str = VCAN_CHANNEL) -> bool:
    """True when `channel` is an existing SocketCAN interface on this machine."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        return int(Path(f"/sys/class/net/{channel}/type").read_text()) == _ARPHRD_CAN
    except (OSError, ValueError):
        return False


class _Marks(list[Any]):
    """Marks usable both as ``@decorator`` and as ``pytestmark = ...`` (a list)."""

    def __call__(self, obj: T) -> T:
        for mark in self:
            obj = mark(obj)
        return obj


requires_vcan = _Marks([pytest.mark.vcan])
if not _REQUIRE_VCAN:
    requires_vcan.append(
        pytest.mark.skipif(
            not have_vcan(),
            reason=f"no SocketCAN interface {VCAN_CHANNEL!r} (see docs/vcan-vm.md)",
        )
    )
