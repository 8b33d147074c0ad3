"""The wire: DBC frame definitions, E2E codec (counter + CRC) and the python-can transport factory.

Modules (import what you need; importing ``bus`` itself loads nothing):

* ``bus.codec``: :class:`FrameCodec` (encode, fills E2E counter + CRC) and
  :class:`FrameReceiver` (checks ID, length, CRC, counter; counts rejections and losses).
* ``bus.secoc``: :class:`SecOCCodec` and :class:`SecOCReceiver`, authenticated frames on CAN FD
  (AES-CMAC, 64-bit freshness; docs/frames.md), :func:`load_key` (a 0600 key file).
* ``bus.transport``: :func:`open_bus` and :func:`parse_bus_spec` for spec strings such as
  ``socketcan:vcan0``, ``remote:ws://127.0.0.1:PORT`` or ``virtual:NAME``;
  :func:`resolve_auto`.
* ``bus.frames``: :func:`signal_facts` and :func:`value_names`, frame facts read from the DBC.
* ``bus.hub``: :class:`Hub`, a python-can-remote server in its own process.
* ``bus.logging``: :func:`open_bus_log`, python-can's writer by file suffix.
* ``bus.errors``: :class:`BusError` and its subclasses.

The names below are also available as ``bus.NAME`` (loaded on first use).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "FrameCodec": "bus.codec",
    "FrameReceiver": "bus.codec",
    "signal_facts": "bus.frames",
    "value_names": "bus.frames",
    "DecodedFrame": "bus.codec",
    "DEFAULT_DBC": "bus.codec",
    "open_bus": "bus.transport",
    "parse_bus_spec": "bus.transport",
    "resolve_auto": "bus.transport",
    "BusSpec": "bus.transport",
    "Hub": "bus.hub",
    "open_bus_log": "bus.logging",
    "BusError": "bus.errors",
    "BusSpecError": "bus.errors",
    "BusUnavailableError": "bus.errors",
    "DbcError": "bus.errors",
    "FrameEncodeError": "bus.errors",
    "UnknownMessageError": "bus.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'bus' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
