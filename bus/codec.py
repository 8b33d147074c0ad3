"""Frame codec: DBC-driven encoding and E2E-checked decoding of the rtforce frames.

The DBC (``bus/rtforce.dbc``) is the single source of truth: message IDs, signal layout,
scaling, ranges, enumerations and the E2E protection (message attributes ``E2EProfile``
and ``E2EDataIDList``).

Fast path: cantools' strict encode (signal gathering, range checks, bitstruct) costs ~6 us
per frame and its profile-2 CRC (through ``crccheck``) ~9-15 us, too much next to a 1-4 kHz
control loop. At start-up the codec therefore derives, from each cantools ``Signal``, its
bit position, mask and raw limits, and packs/unpacks a message as one integer; scaling
and enumerations still go through the signal's cantools ``conversion``. Whatever the fast
path does not handle plainly (a missing or extra signal, an out-of-range value, a numpy
or ``NamedSignalValue`` value, a big-endian or multiplexed message) goes to cantools'
strict encode, which encodes it or raises its usual error. Tests keep both paths equal
on random values.

E2E protection follows AUTOSAR profile 2: the CRC-8 (polynomial 0x2F, init 0xFF,
xor-out 0xFF, as ``cantools.autosar.end_to_end.compute_profile2_crc``) covers payload
bytes 1..7 followed by one data ID byte, picked by the 4-bit counter from the message's
16-entry data ID list; the CRC sits in byte 0, the counter in the low nibble of byte 1.
The DBC declares all of it per message (attributes ``E2ECRCSignal``, ``E2ECounterSignal``,
``E2EDataIDList``, ``E2ECRCPolynomial``, ``E2ECRCInit``, ``E2ECRCXorOut``), so a reader
with plain cantools can check a frame; the codec reads the signals and data IDs from
there and refuses a DBC whose positions or CRC parameters are not profile 2's.
The DBC loader of cantools does not populate ``Message.autosar.e2e``, so the codec
fills it from the DBC attributes (cantools' own profile-2 functions then work on these
messages) and computes the CRC with a 256-entry table built once (~0.5 us; a test keeps
it equal to ``compute_profile2_crc``).

One :class:`FrameCodec` per sending thread (it owns the senders' counters); one
:class:`FrameReceiver` per receiving node (it owns the receivers' counter state).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import can
import cantools
from cantools.database.can.formats.arxml import (
    AutosarEnd2EndProperties,
    AutosarMessageSpecifics,
)
from cantools.database.can.message import Message as DbcMessage
from cantools.database.conversion import IdentityConversion, LinearConversion
from cantools.database.namedsignalvalue import NamedSignalValue

from bus.errors import BusSpecError, DbcError, FrameEncodeError, UnknownMessageError
from bus.frames import DEFAULT_DBC, load_dbc

__all__ = [
    "COUNTER_MODULO",
    "DEFAULT_DBC",
    "DEFAULT_MAX_DELTA_COUNTER",
    "DecodedFrame",
    "E2EProtection",
    "FrameCodec",
    "FrameReceiver",
    "load_dbc",
    "message_attribute",
    "profile2_crc",
]


E2E_PROFILE_ATTRIBUTE: Final = "E2EProfile"
E2E_DATA_IDS_ATTRIBUTE: Final = "E2EDataIDList"
E2E_COUNTER_SIGNAL_ATTRIBUTE: Final = "E2ECounterSignal"
E2E_CRC_SIGNAL_ATTRIBUTE: Final = "E2ECRCSignal"
E2E_CRC_POLYNOMIAL_ATTRIBUTE: Final = "E2ECRCPolynomial"
E2E_CRC_INIT_ATTRIBUTE: Final = "E2ECRCInit"
E2E_CRC_XOR_OUT_ATTRIBUTE: Final = "E2ECRCXorOut"
E2E_PROFILE2: Final = "Profile2"
E2E_NONE: Final = "None"

#: The profile-2 counter has 4 bits.
COUNTER_MODULO: Final = 16
#: Largest accepted counter jump (profile 2's MaxDeltaCounter): a jump of d means d - 1
#: frames were lost; a larger jump is taken as a stale frame / a re-synchronisation.
DEFAULT_MAX_DELTA_COUNTER: Final = 8

CRC8_POLYNOMIAL: Final = 0x2F
CRC8_INIT: Final = 0xFF
CRC8_XOR_OUT: Final = 0xFF

# Profile 2 fixes where the protection lives: CRC = byte 0, counter = low nibble of byte 1.
_CRC_START_BIT: Final = 0
_CRC_LENGTH: Final = 8
_COUNTER_START_BIT: Final = 8
_COUNTER_LENGTH: Final = 4
_COUNTER_BYTE: Final = _COUNTER_START_BIT // 8
_COUNTER_MASK: Final = COUNTER_MODULO - 1

SignalValue = int | float | str

_ENCODE_FAILURES = (
    cantools.database.EncodeError,
    KeyError,
    ValueError,
    TypeError,
    AttributeError,
    OverflowError,
)


def _build_crc8_table(polynomial: int) -> tuple[int, ...]:
    """CRC-8 lookup table for a non-reflected polynomial (MSB first)."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ polynomial) if crc & 0x80 else (crc << 1)
            crc &= 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE: Final = _build_crc8_table(CRC8_POLYNOMIAL)


def profile2_crc(payload: bytes | bytearray, data_id: int) -> int:
    """AUTOSAR E2E profile-2 CRC-8 of ``payload[1:]`` followed by ``data_id``.

    Equal to ``cantools.autosar.end_to_end.compute_profile2_crc(payload, data_id)``
    for payloads of 2 bytes or more, an order of magnitude faster (table lookup).
    """
    table = _CRC8_TABLE
    crc = CRC8_INIT
    for byte in memoryview(payload)[1:]:
        crc = table[crc ^ byte]
    return table[crc ^ (data_id & 0xFF)] ^ CRC8_XOR_OUT


@dataclass(frozen=True, slots=True)
class E2EProtection:
    """Profile-2 protection of one message, as read from the DBC."""

    counter_signal: str
    crc_signal: str
    data_ids: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class _FastSignal:
    """Bit position, raw limits and cantools conversion of one signal."""

    name: str
    conversion: Any
    start: int
    mask: int
    sign_bit: int
    raw_min: int
    raw_max: int
    minimum: float | None
    maximum: float | None
    tolerance: float
    choices: Mapping[int, Any] | None

    @classmethod
    def from_dbc(cls, signal: Any) -> _FastSignal:
        mask = (1 << signal.length) - 1
        sign_bit = 1 << (signal.length - 1) if signal.is_signed else 0
        return cls(
            name=signal.name,
            conversion=signal.conversion,
            start=signal.start,
            mask=mask,
            sign_bit=sign_bit,
            raw_min=-sign_bit,
            raw_max=mask - sign_bit if signal.is_signed else mask,
            minimum=signal.minimum,
            maximum=signal.maximum,
            # cantools' range check allows a millionth of a step of slack
            tolerance=abs(signal.conversion.scale) * 1e-6,
            choices=signal.conversion.choices,
        )


# how the fast path turns one signal's value into its raw integer (and back): cantools' own
# arithmetic for its plain conversions, inlined; anything else calls the conversion
_GENERIC, _IDENTITY, _LINEAR = range(3)
_INF: Final = math.inf


def _conversion_kind(conversion: Any) -> int:
    if type(conversion) is IdentityConversion and not conversion.is_float:
        return _IDENTITY
    if type(conversion) is LinearConversion and not conversion.is_float:
        return _LINEAR
    return _GENERIC


class _FastLayout:
    """Precomputed packing of one message (fast path), derived from its cantools Signals.

    Scaling and enumerations stay cantools': a signal with an identity or a linear conversion
    is scaled by the same arithmetic as cantools' own (``round((value - offset) / scale)``,
    ``raw * scale + offset``), inlined; any other calls its ``conversion``. Only the bit
    packing and the strict checks are done here, as one integer, in place of cantools'
    generic bitstruct round trip. ``pack`` returns None for anything it does not handle
    plainly (missing/extra signals, out of range, not finite, odd types): the caller then
    asks cantools, which encodes it or raises its usual error. tests/test_bus_codec.py holds
    both directions equal to cantools on random values and payloads.
    """

    __slots__ = ("_decode_plan", "_encode_plan", "length")

    def __init__(self, message: DbcMessage) -> None:
        self.length: int = message.length
        signals = tuple(_FastSignal.from_dbc(signal) for signal in message.signals)
        self._encode_plan = tuple(
            (
                signal.name,
                _conversion_kind(signal.conversion),
                signal.conversion,
                signal.conversion.scale,
                signal.conversion.offset,
                -_INF if signal.minimum is None else signal.minimum - signal.tolerance,
                _INF if signal.maximum is None else signal.maximum + signal.tolerance,
                signal.choices or None,
                {str(name): raw for raw, name in signal.choices.items()} if signal.choices else None,
                signal.raw_min,
                signal.raw_max,
                signal.mask,
                signal.start,
            )
            for signal in signals
        )
        self._decode_plan = tuple(
            (
                signal.name,
                signal.start,
                signal.mask,
                signal.sign_bit,
                _conversion_kind(signal.conversion) if not signal.choices else _GENERIC,
                signal.conversion,
                signal.conversion.scale,
                signal.conversion.offset,
            )
            for signal in signals
        )

    @staticmethod
    def supports(message: DbcMessage) -> bool:
        return (
            not message.is_multiplexed()
            and not message.is_container
            and all(
                signal.byte_order == "little_endian" and not signal.conversion.is_float
                for signal in message.signals
            )
        )

    def pack(self, values: Mapping[str, Any]) -> bytearray | None:
        if len(values) != len(self._encode_plan):
            return None
        word = 0
        for (
            name,
            kind,
            conversion,
            scale,
            offset,
            low,
            high,
            choices,
            numbers,
            raw_min,
            raw_max,
            mask,
            start,
        ) in self._encode_plan:
            value = values.get(name)
            if isinstance(value, str):
                if numbers is None or (raw := numbers.get(value)) is None:
                    return None
            elif isinstance(value, int | float):
                if not -_INF < value < _INF:
                    return None  # NaN or infinite: refused with its reason by the caller
                if kind == _LINEAR:
                    raw = round((value - offset) / scale)
                elif kind == _IDENTITY:
                    raw = round(value)
                else:
                    raw = conversion.numeric_scaled_to_raw(value)
                if (value < low or value > high) and not (choices and raw in choices):
                    return None
            else:
                return None
            if not raw_min <= raw <= raw_max:
                return None
            word |= (raw & mask) << start
        return bytearray(word.to_bytes(self.length, "little"))

    def unpack(self, data: bytes | bytearray) -> dict[str, Any]:
        word = int.from_bytes(data, "little")
        decoded = {}
        for name, start, mask, sign_bit, kind, conversion, scale, offset in self._decode_plan:
            raw = (word >> start) & mask
            if raw & sign_bit:
                raw -= mask + 1
            if kind == _LINEAR:
                decoded[name] = raw * scale + offset
            elif kind == _IDENTITY:
                decoded[name] = raw
            else:
                decoded[name] = conversion.raw_to_scaled(raw)
        return decoded


@dataclass(frozen=True, slots=True)
class _Layout:
    """What the codec needs per message, derived once from the DBC."""

    message: DbcMessage
    e2e: E2EProtection | None
    fast: _FastLayout | None

    def encode(self, values: Mapping[str, Any]) -> bytearray:
        """Strict encode: the fast path, or cantools when the fast path declines."""
        if self.fast is not None and (payload := self.fast.pack(values)) is not None:
            return payload
        return bytearray(self.message.encode(dict(values), strict=True))

    def decode(self, data: bytes | bytearray) -> dict[str, Any]:
        if self.fast is not None:
            return self.fast.unpack(data)
        return self.message.decode(bytes(data))

    @property
    def name(self) -> str:
        return self.message.name


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One accepted frame.

    ``signals`` holds every signal of the message (counter and CRC included); enumerated
    signals are cantools ``NamedSignalValue`` objects (they compare equal to their name)
    or a plain int for a raw value the DBC does not name. ``counter`` is the E2E counter
    (None for an unprotected message), ``lost`` how many frames of this message went
    missing just before this one.
    """

    name: str
    frame_id: int
    signals: dict[str, Any]
    counter: int | None
    lost: int
    timestamp: float


def message_attribute(message: DbcMessage, name: str) -> str | None:
    """The value of a DBC message attribute as text (enum attributes by choice name); None if unset."""
    attributes = message.dbc.attributes if message.dbc is not None else {}
    attribute = attributes.get(name)
    if attribute is None:
        return None
    value = attribute.value
    choices = attribute.definition.choices if attribute.definition is not None else None
    if isinstance(value, int) and choices:
        return choices[value] if 0 <= value < len(choices) else str(value)
    return str(value)


def _named_signal(message: DbcMessage, attribute: str, start: int, length: int, path: Path) -> str:
    """The signal the ``attribute`` names; profile 2 fixes its ``start`` bit and ``length``."""
    name = message_attribute(message, attribute)
    where = f"{path}: message {message.name} attribute {attribute}"
    if not name:
        raise DbcError(f"{where} is missing (profile 2 needs it)")
    signal = next((signal for signal in message.signals if signal.name == name), None)
    if signal is None:
        raise DbcError(f"{where} names {name!r}, which is not a signal of {message.name}")
    if signal.start != start or signal.length != length or signal.is_signed:
        raise DbcError(
            f"{where}: profile 2 puts it at start bit {start}, unsigned, {length} bits; "
            f"{name!r} is at start bit {signal.start}, {signal.length} bits"
        )
    return name


def _check_crc_parameters(message: DbcMessage, path: Path) -> None:
    """The DBC states the CRC-8 parameters for third parties; they must be profile 2's."""
    for attribute, expected in (
        (E2E_CRC_POLYNOMIAL_ATTRIBUTE, CRC8_POLYNOMIAL),
        (E2E_CRC_INIT_ATTRIBUTE, CRC8_INIT),
        (E2E_CRC_XOR_OUT_ATTRIBUTE, CRC8_XOR_OUT),
    ):
        text = message_attribute(message, attribute)
        where = f"{path}: message {message.name} attribute {attribute}"
        if text is None:
            raise DbcError(f"{where} is missing (profile 2: 0x{expected:02X})")
        if int(text, 0) != expected:
            raise DbcError(f"{where} is 0x{int(text, 0):02X}; profile 2 fixes it to 0x{expected:02X}")


def _parse_data_ids(text: str | None, message: DbcMessage, path: Path) -> tuple[int, ...]:
    where = f"{path}: message {message.name} attribute {E2E_DATA_IDS_ATTRIBUTE}"
    if not text:
        raise DbcError(f"{where} is missing (profile 2 needs 16 data IDs)")
    try:
        data_ids = tuple(int(item.strip(), 0) for item in text.split(","))
    except ValueError as exc:
        raise DbcError(f"{where} is not a comma-separated list of integers: {text!r}") from exc
    if len(data_ids) != COUNTER_MODULO or not all(0 <= i <= 0xFF for i in data_ids):
        raise DbcError(f"{where} must list 16 data IDs in 0..255, got {text!r}")
    return data_ids


def _read_protection(message: DbcMessage, path: Path) -> E2EProtection | None:
    profile = message_attribute(message, E2E_PROFILE_ATTRIBUTE)
    if profile in (None, E2E_NONE):
        return None
    if profile != E2E_PROFILE2:
        raise DbcError(f"{path}: message {message.name} has unsupported E2E profile {profile!r}")
    if message.length < 2 or message.is_multiplexed():
        raise DbcError(f"{path}: message {message.name} cannot carry E2E profile 2")
    _check_crc_parameters(message, path)
    return E2EProtection(
        counter_signal=_named_signal(
            message, E2E_COUNTER_SIGNAL_ATTRIBUTE, _COUNTER_START_BIT, _COUNTER_LENGTH, path
        ),
        crc_signal=_named_signal(message, E2E_CRC_SIGNAL_ATTRIBUTE, _CRC_START_BIT, _CRC_LENGTH, path),
        data_ids=_parse_data_ids(message_attribute(message, E2E_DATA_IDS_ATTRIBUTE), message, path),
    )


def _publish_to_cantools(message: DbcMessage, protection: E2EProtection) -> None:
    """Fill ``message.autosar.e2e`` so cantools' profile-2 helpers accept the message."""
    if message.autosar is None:
        message.autosar = AutosarMessageSpecifics()
    e2e = AutosarEnd2EndProperties()
    e2e.category = E2E_PROFILE2
    e2e.data_ids = list(protection.data_ids)
    e2e.payload_length = message.length
    message.autosar.e2e = e2e


class FrameCodec:
    """Encoder for the frames a node sends, built from the DBC at construction.

    ``encode`` fills the E2E counter and CRC of protected messages; the counter of each
    message starts at 0 and advances by one per encoded frame.
    """

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        self._path = Path(dbc_path)
        self._database = load_dbc(self._path)
        self._layouts: dict[str, _Layout] = {}
        for message in self._database.messages:
            protection = _read_protection(message, self._path)
            if protection is not None:
                _publish_to_cantools(message, protection)
            fast = _FastLayout(message) if _FastLayout.supports(message) else None
            self._layouts[message.name] = _Layout(message, protection, fast)
        self._by_frame_id = {layout.message.frame_id: layout for layout in self._layouts.values()}
        self._next_counter: dict[str, int] = dict.fromkeys(self._layouts, 0)

    @property
    def dbc_path(self) -> Path:
        return self._path

    @property
    def database(self) -> cantools.database.can.Database:
        """The cantools database (read it, do not modify it)."""
        return self._database

    @property
    def message_names(self) -> tuple[str, ...]:
        return tuple(self._layouts)

    def message(self, message_name: str) -> DbcMessage:
        """The cantools message definition for ``message_name``."""
        return self._layout(message_name).message

    def uses_fast_path(self, message_name: str) -> bool:
        """True when ``message_name`` is packed by the precomputed fast path, not cantools."""
        return self._layout(message_name).fast is not None

    def protection(self, message_name: str) -> E2EProtection | None:
        """The E2E protection of ``message_name`` (None when unprotected)."""
        return self._layout(message_name).e2e

    def counter_of(self, msg: can.Message) -> int | None:
        """The E2E counter ``msg`` carries (0..15); None when its message is not protected.

        Raises :class:`UnknownMessageError` for an ID the DBC does not define.
        """
        layout = self._by_frame_id.get(msg.arbitration_id)
        if layout is None:
            raise UnknownMessageError(f"no message with ID 0x{msg.arbitration_id:X} in {self._path.name}")
        if layout.e2e is None:
            return None
        return msg.data[_COUNTER_BYTE] & _COUNTER_MASK

    def _layout(self, message_name: str) -> _Layout:
        try:
            return self._layouts[message_name]
        except KeyError:
            raise UnknownMessageError(
                f"no message {message_name!r} in {self._path.name}; known: {', '.join(sorted(self._layouts))}"
            ) from None

    def encode(
        self,
        message_name: str,
        signals: Mapping[str, SignalValue],
        *,
        counter: int | None = None,
    ) -> can.Message:
        """Encode one frame; every signal except counter and CRC must be given.

        Values are physical (scaled) values or, for enumerated signals, the choice name.
        ``counter`` forces the E2E counter (the sequence then continues from it).
        Raises :class:`FrameEncodeError` naming the message and the offending signal.
        """
        layout = self._layout(message_name)
        values = dict(signals)
        _reject_non_finite(message_name, values)
        protection = layout.e2e
        if protection is not None:
            counter = self._claim_counter(message_name, protection, values, counter)
            values[protection.counter_signal] = counter
            values[protection.crc_signal] = 0
        elif counter is not None:
            raise FrameEncodeError(f"{message_name} has no E2E counter; do not pass counter=")
        try:
            payload = layout.encode(values)
        except _ENCODE_FAILURES as exc:
            reason = _explain_encode_failure(layout.message, values) or str(exc) or repr(exc)
            raise FrameEncodeError(f"cannot encode {message_name}: {reason}") from exc
        if protection is not None:
            payload[0] = profile2_crc(payload, protection.data_ids[counter])
            self._next_counter[message_name] = (counter + 1) % COUNTER_MODULO
        return can.Message(
            arbitration_id=layout.message.frame_id,
            is_extended_id=layout.message.is_extended_frame,
            data=payload,
            is_rx=False,
        )

    def _claim_counter(
        self,
        message_name: str,
        protection: E2EProtection,
        values: Mapping[str, SignalValue],
        counter: int | None,
    ) -> int:
        for owned in (protection.counter_signal, protection.crc_signal):
            if owned in values:
                raise FrameEncodeError(
                    f'{message_name}: signal "{owned}" is filled by the codec '
                    "(pass counter=... to force the counter)"
                )
        if counter is None:
            return self._next_counter[message_name]
        if isinstance(counter, bool) or not isinstance(counter, int):
            raise FrameEncodeError(f"{message_name}: counter must be an int, got {counter!r}")
        if not 0 <= counter < COUNTER_MODULO:
            raise FrameEncodeError(f"{message_name}: counter must be in 0..15, got {counter}")
        return counter


def _reject_non_finite(message_name: str, values: Mapping[str, SignalValue]) -> None:
    for name, value in values.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise FrameEncodeError(
                f'cannot encode {message_name}: signal "{name}" is {value}, not a finite number'
            )


def _explain_encode_failure(message: DbcMessage, values: Mapping[str, Any]) -> str | None:
    """Name the signal behind an encode failure that cantools reports without one."""
    for signal in message.signals:
        value = values.get(signal.name)
        if isinstance(value, str):
            choices = [str(choice) for choice in (signal.choices or {}).values()]
            if not choices:
                return f'signal "{signal.name}": expected a number, got {value!r}'
            if value not in choices:
                valid = ", ".join(choices)
                return f'signal "{signal.name}": unknown choice {value!r} (valid: {valid})'
        elif value is not None and not isinstance(value, int | float | NamedSignalValue):
            return (
                f'signal "{signal.name}": cannot encode a {type(value).__name__} '
                f"({value!r}); pass an int, a float or a choice name"
            )
    return None


class _RxChannel:
    """Receiver state and counters of one message."""

    __slots__ = (
        "accepted",
        "crc",
        "data_ids",
        "decode",
        "frame_id",
        "is_extended_id",
        "last_counter",
        "layout",
        "length",
        "lost",
        "name",
        "out_of_window",
        "resyncs",
        "stale",
        "wrong_length",
    )

    def __init__(self, layout: _Layout) -> None:
        self.layout = layout
        self.name = layout.name
        self.frame_id = layout.message.frame_id
        self.is_extended_id = layout.message.is_extended_frame
        self.length = layout.message.length
        self.data_ids = layout.e2e.data_ids if layout.e2e is not None else None
        self.last_counter: int | None = None
        self.out_of_window: int | None = None  # the last counter that jumped too far
        self.accepted = self.crc = self.stale = self.wrong_length = 0
        self.decode = self.lost = self.resyncs = 0

    def stats(self) -> dict[str, Any]:
        return {
            "accepted": self.accepted,
            "rejected": {
                "crc": self.crc,
                "stale": self.stale,
                "length": self.wrong_length,
                "decode": self.decode,
            },
            "lost": self.lost,
            "resyncs": self.resyncs,
        }


class FrameReceiver:
    """Checks and decodes the frames one node listens to (per-message-ID state).

    ``accept`` returns a :class:`DecodedFrame` or None, never raises, and counts each
    rejection by reason, in this order of checks:

    * ``unknown_id``: ID not in the DBC or not in ``listen_to`` (also error/remote frames
      and a standard/extended ID mismatch);
    * ``length``: payload length differs from the DBC length;
    * ``crc``: profile-2 CRC mismatch (bad data, or the data ID of another message);
    * ``stale``: counter equal to the last accepted one (repeated/duplicate frame) or a
      jump larger than ``max_delta_counter`` (an old frame, or a gap too long to count:
      profile 2's WRONGSEQUENCE). The counter stays; when the next frame follows the jump
      in sequence the receiver re-synchronises on that one (accepted, a resync counted).
    * ``decode``: cantools could not decode the payload (not expected to happen).

    A counter jump of ``d`` (1 <= d <= max_delta_counter, modulo 16) adds ``d - 1`` to
    ``lost``. The first frame of a message is accepted with any counter.
    """

    def __init__(
        self,
        listen_to: Iterable[str],
        *,
        codec: FrameCodec | None = None,
        max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER,
    ) -> None:
        if not 1 <= max_delta_counter < COUNTER_MODULO:
            raise BusSpecError(f"max_delta_counter must be in 1..15, got {max_delta_counter}")
        names = (listen_to,) if isinstance(listen_to, str) else tuple(listen_to)
        self._codec = codec if codec is not None else FrameCodec()
        self._max_delta = max_delta_counter
        self._channels: dict[int, _RxChannel] = {}
        for name in dict.fromkeys(names):
            channel = _RxChannel(self._codec._layout(name))
            self._channels[channel.frame_id] = channel
        self._unknown_id = 0

    @property
    def codec(self) -> FrameCodec:
        return self._codec

    @property
    def listen_to(self) -> frozenset[str]:
        return frozenset(channel.name for channel in self._channels.values())

    def accept(self, msg: can.Message) -> DecodedFrame | None:
        """Check and decode ``msg``; None (and one rejection counted) when refused."""
        channel = None
        try:
            channel = self._channels.get(msg.arbitration_id)
            if (
                channel is None
                or msg.is_extended_id != channel.is_extended_id
                or msg.is_error_frame
                or msg.is_remote_frame
            ):
                self._unknown_id += 1
                return None
            return self._check_and_decode(channel, msg)
        except Exception:  # a frame from the wire must never stop the control loop
            if channel is None:
                self._unknown_id += 1
            else:
                channel.decode += 1
            return None

    def _check_and_decode(self, channel: _RxChannel, msg: can.Message) -> DecodedFrame | None:
        data = msg.data
        if len(data) != channel.length:
            channel.wrong_length += 1
            return None
        data_ids = channel.data_ids
        counter = None
        lost = 0
        if data_ids is not None:
            counter = data[_COUNTER_BYTE] & _COUNTER_MASK
            if profile2_crc(data, data_ids[counter]) != data[0]:
                channel.crc += 1
                return None
            lost = self._advance_counter(channel, counter)
            if lost < 0:
                return None
        try:
            signals = channel.layout.decode(data)
        except Exception:  # counted, never raised: see accept()
            channel.decode += 1
            return None
        channel.accepted += 1
        channel.lost += lost
        return DecodedFrame(channel.name, channel.frame_id, signals, counter, lost, msg.timestamp)

    def _advance_counter(self, channel: _RxChannel, counter: int) -> int:
        """Frames lost before ``counter`` (>= 0), or -1 when the frame is stale.

        A jump beyond ``max_delta_counter`` is stale and does not move the counter: it may be an
        old frame (held back, reordered), and taking its counter would make the repeat of a
        frame already accepted look new again (in lockstep, a command applied twice). The
        receiver re-synchronises only when the next frame follows that jump in sequence (a
        sender that restarted, or a gap too long to count)."""
        last = channel.last_counter
        if last is None:
            channel.last_counter = counter
            return 0
        delta = (counter - last) % COUNTER_MODULO
        if 1 <= delta <= self._max_delta:
            channel.last_counter, channel.out_of_window = counter, None
            return delta - 1
        pending = channel.out_of_window
        if delta != 0 and pending is not None and (counter - pending) % COUNTER_MODULO == 1:
            channel.last_counter, channel.out_of_window = counter, None  # confirmed: resync on it
            channel.resyncs += 1
            return 0
        if delta != 0:
            channel.out_of_window = counter
        channel.stale += 1
        return -1

    def reset(self) -> None:
        """Forget the counter history (e.g. after the sender restarted); keeps the stats."""
        for channel in self._channels.values():
            channel.last_counter = None

    @property
    def stats(self) -> dict[str, Any]:
        """``{accepted, rejected: {crc, stale, length, unknown_id, decode}, lost, resyncs}``."""
        total: dict[str, Any] = {
            "accepted": 0,
            "rejected": {"crc": 0, "stale": 0, "length": 0, "unknown_id": self._unknown_id, "decode": 0},
            "lost": 0,
            "resyncs": 0,
        }
        for channel in self._channels.values():
            part = channel.stats()
            total["accepted"] += part["accepted"]
            total["lost"] += part["lost"]
            total["resyncs"] += part["resyncs"]
            for reason, count in part["rejected"].items():
                total["rejected"][reason] += count
        return total

    def stats_for(self, message_name: str) -> dict[str, Any]:
        """Counters of one message (same shape as ``stats``, without ``unknown_id``)."""
        for channel in self._channels.values():
            if channel.name == message_name:
                return channel.stats()
        raise UnknownMessageError(f"this receiver does not listen to {message_name!r}")
