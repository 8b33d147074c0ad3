"""Bus logs: python-can's file writers, picked by file suffix.

``.log`` is the candump -L format (``(timestamp) channel ID#DATA``), which
``python -m cantools decode bus/rtforce.dbc`` reads; ``.asc`` and ``.blf`` suit Vector
tools. Use the writer as a python-can listener (``can.Notifier(bus, [writer])``) or call
``writer(msg)`` / ``writer.on_message_received(msg)``, and ``writer.stop()`` at the end.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

import can
from can.io.generic import MessageWriter

from bus.errors import BusSpecError

__all__ = ["LOG_SUFFIXES", "open_bus_log"]

#: Suffixes this helper accepts; ``.log`` = candump -L.
LOG_SUFFIXES: Final = (".log", ".asc", ".blf", ".csv", ".trc", ".txt")


def open_bus_log(path: str | Path, **kwargs: Any) -> MessageWriter:
    """Open a python-can writer for ``path``, chosen by its suffix (see LOG_SUFFIXES).

    Extra keyword arguments go to the writer (e.g. ``channel="vcan0"`` for ``.log``, the
    channel name written for frames that carry none).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LOG_SUFFIXES:
        raise BusSpecError(
            f"cannot log to {path}: unknown suffix {suffix or '(none)'!r}; "
            f"use one of {', '.join(LOG_SUFFIXES)}"
        )
    try:
        return can.Logger(path, **kwargs)
    except (OSError, ValueError) as exc:
        raise BusSpecError(f"cannot open bus log {path}: {exc}") from exc
