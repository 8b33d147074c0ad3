"""Exceptions of the ``bus`` package: one root, :class:`BusError`.

Each subclass also derives from the closest built-in exception, so callers that only
know Python's vocabulary (``ValueError``, ``ConnectionError``, ``LookupError``) still
catch them. Every error raised because of a lower-level failure is chained
(``raise ... from cause``).
"""

from __future__ import annotations

__all__ = [
    "BusError",
    "BusSpecError",
    "BusUnavailableError",
    "DbcError",
    "FrameEncodeError",
    "UnknownMessageError",
]


class BusError(Exception):
    """Root of every error raised by the ``bus`` package."""


class DbcError(BusError):
    """The DBC file is missing, unreadable, malformed or breaks the E2E layout rules."""


class UnknownMessageError(BusError, LookupError):
    """A message name that the DBC does not define."""


class FrameEncodeError(BusError, ValueError):
    """Signal values that cannot be encoded (missing, unknown, out of range, wrong type)."""


class BusSpecError(BusError, ValueError):
    """A malformed or refused bus spec string (``INTERFACE:CHANNEL``) or log path."""


class BusUnavailableError(BusError, ConnectionError):
    """The bus could not be opened or reached (no such interface, hub not answering)."""
