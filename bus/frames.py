"""Frame facts the rest of rtforce needs (scales, ranges, value tables), read from the DBC.

``bus/rtforce.dbc`` is loaded once, on first use, with cantools (~5 ms after cantools'
import). Code that must agree with the wire (the configuration's quantization defaults,
the controller's mode names) asks here instead of restating the numbers.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Final

import cantools

from bus.errors import DbcError, UnknownMessageError
from bus.signal_facts import SignalFacts

__all__ = ["DEFAULT_DBC", "SignalFacts", "load_dbc", "signal_facts", "value_names"]

DEFAULT_DBC: Final = Path(__file__).with_name("rtforce.dbc")


def load_dbc(path: str | Path) -> cantools.database.can.Database:
    """Load a DBC file strictly; :class:`DbcError` names the file when it is missing or malformed."""
    try:
        database = cantools.database.load_file(path, database_format="dbc", strict=True)
    except FileNotFoundError as exc:
        raise DbcError(f"DBC file not found: {path}") from exc
    except Exception as exc:  # cantools raises many kinds for a malformed file
        raise DbcError(f"cannot load DBC file {path}: {exc}") from exc
    if not isinstance(database, cantools.database.can.Database):
        raise DbcError(f"DBC file {path} does not describe a CAN database")
    return database


@functools.cache
def _database() -> cantools.database.can.Database:
    return load_dbc(DEFAULT_DBC)


def _signal(message_name: str, signal_name: str) -> cantools.database.can.Signal:
    try:
        message = _database().get_message_by_name(message_name)
    except KeyError:
        raise UnknownMessageError(f"no message {message_name!r} in {DEFAULT_DBC.name}") from None
    try:
        return message.get_signal_by_name(signal_name)
    except KeyError:
        raise UnknownMessageError(f"{message_name} has no signal {signal_name!r}") from None


def signal_facts(message_name: str, signal_name: str) -> SignalFacts:
    """Scale, DBC minimum/maximum and unit of one signal of ``bus/rtforce.dbc``."""
    signal = _signal(message_name, signal_name)
    if signal.minimum is None or signal.maximum is None:
        raise DbcError(f"{DEFAULT_DBC.name}: {message_name}.{signal_name} has no [min|max] range")
    return SignalFacts(float(signal.scale), float(signal.minimum), float(signal.maximum), signal.unit or "")


def value_names(message_name: str, signal_name: str) -> tuple[str, ...]:
    """The value table of an enumerated signal as names indexed by raw value 0, 1, 2, ...

    Raises :class:`DbcError` when the table is missing or its raw values are not 0..n-1.
    """
    choices = _signal(message_name, signal_name).choices or {}
    if sorted(choices) != list(range(len(choices))) or not choices:
        raise DbcError(
            f"{DEFAULT_DBC.name}: {message_name}.{signal_name} needs a value table numbered 0..n-1, "
            f"got {sorted(choices)}"
        )
    return tuple(str(choices[raw]) for raw in range(len(choices)))
