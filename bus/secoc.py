"""Authenticated frames (AUTOSAR SecOC style) on CAN FD, for buses shared with other nodes.

Each message's classic 8-byte frame (E2E counter and CRC as before) becomes the authentic PDU of
a 24-byte CAN FD frame, on the same arbitration ID::

    bytes 0..7    the authentic PDU: the classic frame, unchanged
    bytes 8..15   freshness value, unsigned 64 bit, little endian (transmitted in full)
    bytes 16..23  MAC: AES-CMAC over (data ID, PDU, freshness), the first 8 bytes (64 bits)

The MAC covers ``data_id (uint16, little endian) || bytes 0..15``; the data ID is the message's
DBC attribute ``SecOCDataID``, so a valid frame of one message does not verify as another. The
DBC declares the layout per message (``SecOCDataID``, ``SecOCFrameLength``,
``SecOCFreshnessLength``, ``SecOCMacLength``) and the algorithm (network attribute
``SecOCAlgorithm``); :class:`SecOCCodec` refuses a DBC that says otherwise.

Freshness: each sender keeps one 64-bit value, ``max(previous + 1, CLOCK_REALTIME in ns)`` per
frame. It cannot wrap (2^64 ns is 584 years) and a sender that restarts starts above every value
it sent before, with no state file, as long as the wall clock does not step back between the two
runs. The receiver accepts a frame only when its MAC verifies and its freshness is strictly
greater than the last accepted for that message; the first frame of a message (after the
receiver starts or :meth:`SecOCReceiver.reset`) must also be at most ``freshness_window_s`` older
than the receiver's clock, so a receiver that restarts is not fed frames recorded earlier (the
nodes' wall clocks must agree to within that window: the same host, or NTP/PTP).

The key: 16 or 32 bytes (AES-128 or AES-256), written as hex in a file of mode 0600 (or 0400)
belonging to this user (:func:`load_key`). One key per deployment, shared by its nodes.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Final

import can
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from bus.codec import DecodedFrame, FrameCodec, FrameReceiver, SignalValue, message_attribute
from bus.errors import BusError, DbcError

__all__ = [
    "DEFAULT_FRESHNESS_WINDOW_S",
    "FRESHNESS_BYTES",
    "MAC_BYTES",
    "SECOC_FRAME_LENGTH",
    "FreshnessClock",
    "SecOCCodec",
    "SecOCKeyError",
    "SecOCReceiver",
    "load_key",
    "receiver_for",
    "write_key_file",
]

ALGORITHM: Final = "AES-CMAC"
PDU_BYTES: Final = 8
FRESHNESS_BYTES: Final = 8
MAC_BYTES: Final = 8
SECOC_FRAME_LENGTH: Final = PDU_BYTES + FRESHNESS_BYTES + MAC_BYTES
_AUTHENTICATED_BYTES: Final = PDU_BYTES + FRESHNESS_BYTES
#: Largest age (s) of the first frame of a message a receiver accepts: long enough that a host
#: stall cannot lock a lockstep pair out (a re-sent frame keeps its freshness).
DEFAULT_FRESHNESS_WINDOW_S: Final = 5.0
_KEY_LENGTHS: Final = (16, 32)
_NS: Final = 1_000_000_000

DATA_ID_ATTRIBUTE: Final = "SecOCDataID"
FRAME_LENGTH_ATTRIBUTE: Final = "SecOCFrameLength"
FRESHNESS_LENGTH_ATTRIBUTE: Final = "SecOCFreshnessLength"
MAC_LENGTH_ATTRIBUTE: Final = "SecOCMacLength"
ALGORITHM_ATTRIBUTE: Final = "SecOCAlgorithm"

#: Rejection reasons of the authentication layer, beside FrameReceiver's own.
SECOC_REASONS: Final = ("unauthenticated", "bad_mac", "stale_freshness")


class SecOCKeyError(BusError, ValueError):
    """The key file is missing, not private, or does not hold a key."""


def load_key(path: str | Path) -> bytes:
    """The AES key written as hex in ``path``, a regular file of this user with mode 0600 or 0400.

    Raises :class:`SecOCKeyError` in one line saying what is wrong (and how to fix the mode).
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as exc:
        raise SecOCKeyError(f"key file {path}: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise SecOCKeyError(f"key file {path} is not a regular file")
        if info.st_uid != os.geteuid():
            raise SecOCKeyError(f"key file {path} belongs to uid {info.st_uid}, not to uid {os.geteuid()}")
        mode = stat.S_IMODE(info.st_mode)
        if mode & 0o177:
            raise SecOCKeyError(f"key file {path} has mode {mode:04o}; it must be 0600 (chmod 600 {path})")
        text = handle.read(256)
    try:
        key = bytes.fromhex(text.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise SecOCKeyError(f"key file {path} does not hold a hex key (openssl rand -hex 16)") from None
    if len(key) not in _KEY_LENGTHS:
        raise SecOCKeyError(f"key file {path} holds {len(key)} bytes; an AES key has 16 or 32")
    return key


def write_key_file(path: str | Path, length: int = 16) -> bytes:
    """Create ``path`` (mode 0600, must not exist) with a fresh random key; return the key."""
    if length not in _KEY_LENGTHS:
        raise SecOCKeyError(f"an AES key has 16 or 32 bytes, not {length}")
    key = secrets.token_bytes(length)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as handle:
        handle.write(key.hex() + "\n")
    return key


class FreshnessClock:
    """A sender's freshness: strictly increasing 64-bit values that follow CLOCK_REALTIME (ns)."""

    __slots__ = ("_last",)

    def __init__(self) -> None:
        self._last = 0

    def next(self) -> int:
        """The next value: the wall clock in ns, or one above the previous value if that is larger."""
        value = max(self._last + 1, time.time_ns())
        self._last = value
        return value


class _Authenticator:
    """AES-CMAC of one key, truncated to :data:`MAC_BYTES` (a keyed context copied per frame)."""

    __slots__ = ("_base",)

    def __init__(self, key: bytes) -> None:
        self._base = cmac.CMAC(algorithms.AES(key))

    def mac(self, data_id: bytes, authenticated: bytes | bytearray | memoryview) -> bytes:
        context = self._base.copy()
        context.update(data_id)
        context.update(authenticated)
        return context.finalize()[:MAC_BYTES]


def _int_attribute(message: Any, name: str) -> int | None:
    text = message_attribute(message, name)
    return int(text, 0) if text not in (None, "") else None


def _read_data_ids(codec: FrameCodec) -> dict[int, bytes]:
    """Each message's SecOC data ID (2 bytes, little endian) by frame ID, checked against the DBC."""
    path = codec.dbc_path
    algorithm = None
    attribute = codec.database.dbc.attributes.get(ALGORITHM_ATTRIBUTE) if codec.database.dbc else None
    if attribute is not None:
        algorithm = str(attribute.value)
    if algorithm != ALGORITHM:
        raise DbcError(
            f"{path}: network attribute {ALGORITHM_ATTRIBUTE} must be {ALGORITHM!r}, got {algorithm!r}"
        )
    data_ids: dict[int, bytes] = {}
    for name in codec.message_names:
        message = codec.message(name)
        where = f"{path}: message {name}"
        data_id = _int_attribute(message, DATA_ID_ATTRIBUTE)
        if data_id is None or not 0 <= data_id <= 0xFFFF:
            raise DbcError(f"{where}: attribute {DATA_ID_ATTRIBUTE} must be a 16-bit data ID, got {data_id}")
        expected = {
            FRAME_LENGTH_ATTRIBUTE: SECOC_FRAME_LENGTH,
            FRESHNESS_LENGTH_ATTRIBUTE: 8 * FRESHNESS_BYTES,
            MAC_LENGTH_ATTRIBUTE: 8 * MAC_BYTES,
        }
        for attribute_name, value in expected.items():
            if (found := _int_attribute(message, attribute_name)) != value:
                raise DbcError(f"{where}: attribute {attribute_name} must be {value}, got {found}")
        if message.length != PDU_BYTES:
            raise DbcError(f"{where}: a SecOC PDU has {PDU_BYTES} bytes, the message {message.length}")
        if data_id.to_bytes(2, "little") in data_ids.values():
            raise DbcError(f"{where}: {DATA_ID_ATTRIBUTE} 0x{data_id:04X} is used by another message")
        data_ids[message.frame_id] = data_id.to_bytes(2, "little")
    return data_ids


class SecOCCodec:
    """A :class:`FrameCodec` whose frames go out authenticated (CAN FD, 24 bytes).

    ``encode`` has FrameCodec's signature; every other attribute is the wrapped codec's. One per
    sending thread, as FrameCodec (it owns the sender's freshness).
    """

    def __init__(self, codec: FrameCodec, key: bytes) -> None:
        self.plain = codec
        self._data_ids = _read_data_ids(codec)
        self._authenticator = _Authenticator(key)
        self._freshness = FreshnessClock()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.plain, name)

    def encode(
        self, message_name: str, signals: Mapping[str, SignalValue], *, counter: int | None = None
    ) -> can.Message:
        """The frame FrameCodec encodes, as the PDU of an authenticated FD frame."""
        plain = self.plain.encode(message_name, signals, counter=counter)
        return self.authenticate(plain)

    def authenticate(self, plain: can.Message) -> can.Message:
        """``plain`` (a classic frame of the DBC) with freshness and MAC appended, as CAN FD."""
        data = bytearray(plain.data)
        data += self._freshness.next().to_bytes(FRESHNESS_BYTES, "little")
        data += self._authenticator.mac(self._data_ids[plain.arbitration_id], data)
        return can.Message(
            arbitration_id=plain.arbitration_id,
            is_extended_id=plain.is_extended_id,
            is_fd=True,
            bitrate_switch=True,
            data=data,
            is_rx=False,
        )

    def verify(self, msg: can.Message) -> tuple[str | None, int]:
        """``(reason, freshness)``: reason None when the MAC of ``msg`` verifies, else why not
        (``unauthenticated``, ``length``, ``bad_mac``); freshness 0 unless it verifies."""
        data = msg.data
        if not msg.is_fd:
            return "unauthenticated", 0
        if len(data) != SECOC_FRAME_LENGTH:
            return "length", 0
        data_id = self._data_ids.get(msg.arbitration_id)
        if data_id is None:
            return "unknown_id", 0
        view = memoryview(data)
        expected = self._authenticator.mac(data_id, view[:_AUTHENTICATED_BYTES])
        if not hmac.compare_digest(expected, view[_AUTHENTICATED_BYTES:]):
            return "bad_mac", 0
        return None, int.from_bytes(view[PDU_BYTES:_AUTHENTICATED_BYTES], "little")


class SecOCReceiver:
    """A :class:`FrameReceiver` behind a SecOC check: MAC, then strictly increasing freshness.

    ``accept`` returns a :class:`DecodedFrame` or None, never raises, and counts each rejection
    by reason, in this order: ``unknown_id`` (not listened to), ``unauthenticated`` (a classic
    frame where an authenticated one is due), ``length`` (an FD frame of another length),
    ``bad_mac``, ``stale_freshness`` (not above the last accepted of its message: a replay or a
    reorder; or a first frame older than ``freshness_window_s``), then FrameReceiver's checks of
    the PDU (``crc``, ``stale``, ``decode``).
    """

    def __init__(
        self,
        listen_to: Iterable[str],
        *,
        codec: SecOCCodec,
        freshness_window_s: float = DEFAULT_FRESHNESS_WINDOW_S,
    ) -> None:
        self._codec = codec
        self._inner = FrameReceiver(listen_to, codec=codec.plain)
        self._window_ns = int(freshness_window_s * _NS)
        self._listened = frozenset(codec.plain.message(name).frame_id for name in self._inner.listen_to)
        self._last_freshness: dict[int, int] = {}
        self._rejected = dict.fromkeys(("unknown_id", "length", *SECOC_REASONS), 0)

    @property
    def codec(self) -> SecOCCodec:
        return self._codec

    @property
    def listen_to(self) -> frozenset[str]:
        return self._inner.listen_to

    def accept(self, msg: can.Message) -> DecodedFrame | None:
        """Check and decode ``msg``; None (and one rejection counted) when refused."""
        try:
            frame_id = msg.arbitration_id
            if frame_id not in self._listened or msg.is_error_frame or msg.is_remote_frame:
                return self._inner.accept(msg)  # counts it as unknown_id
            reason, freshness = self._codec.verify(msg)
            if reason is None and not self._is_fresh(frame_id, freshness):
                reason = "stale_freshness"
            if reason is not None:
                self._rejected[reason] += 1
                return None
            self._last_freshness[frame_id] = freshness
            pdu = can.Message(
                arbitration_id=frame_id,
                is_extended_id=msg.is_extended_id,
                data=msg.data[:PDU_BYTES],
                timestamp=msg.timestamp,
            )
            return self._inner.accept(pdu)
        except Exception:  # a frame from the wire must never stop the control loop
            self._rejected["unknown_id"] += 1
            return None

    def _is_fresh(self, frame_id: int, freshness: int) -> bool:
        last = self._last_freshness.get(frame_id)
        if last is None:
            return freshness >= time.time_ns() - self._window_ns
        return freshness > last

    def reset(self) -> None:
        """Forget the freshness and counter history; keeps the stats. The next first frame of a
        message must again be within the freshness window."""
        self._last_freshness.clear()
        self._inner.reset()

    @property
    def stats(self) -> dict[str, Any]:
        """FrameReceiver's stats, with the SecOC rejections added under ``rejected``."""
        total = self._inner.stats
        for reason, count in self._rejected.items():
            total["rejected"][reason] = total["rejected"].get(reason, 0) + count
        return total

    def stats_for(self, message_name: str) -> dict[str, Any]:
        """The PDU checks' counters of one message (FrameReceiver.stats_for)."""
        return self._inner.stats_for(message_name)


def receiver_for(
    listen_to: Iterable[str],
    codec: FrameCodec | SecOCCodec,
    *,
    freshness_window_s: float = DEFAULT_FRESHNESS_WINDOW_S,
) -> FrameReceiver | SecOCReceiver:
    """The receiver that matches ``codec``: authenticated when the codec is a SecOCCodec."""
    if isinstance(codec, SecOCCodec):
        return SecOCReceiver(listen_to, codec=codec, freshness_window_s=freshness_window_s)
    return FrameReceiver(listen_to, codec=codec)
