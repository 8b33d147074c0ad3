"""Fault injection: a python-can bus around any other bus that loses, delays, duplicates,
reorders, corrupts and floods frames, and fakes sensor faults; seeded, so a run repeats.

    bus = FaultyBus(open_bus("remote:ws://127.0.0.1:PORT"), "drop=0.05,rx.burst=5@2.0,seed=3")

The node using the bus does not know: it sends and receives as usual. ``tx`` faults act on
what the node sends, before the frame reaches the wire (a dropped command is never on the
bus, nor in a bus log); ``rx`` faults act on what the node receives, after the wire (the
bus log shows the frame, the node never sees it). The bus is driven by the node's own
``send``/``recv`` calls (no thread): delayed frames go out or come in during the next call,
and ``recv`` never blocks past the next such event.

SPEC grammar (``rtforce hil --faults SPEC``, ``rtforce plant --faults SPEC``, ...)::

    SPEC := ITEM ("," ITEM)*
    ITEM := [DIR "."] KEY "=" VALUE        DIR: tx | rx (none: both directions)

    drop=P          each frame is lost with probability P (0 <= P <= 1)
    burst=N@T       the first N frames at or after T seconds are lost (repeat the key for more)
    burst=N~P       at each frame, with probability P, a burst of N lost frames begins
    cut=T           every frame from T seconds on is lost (a broken wire, a dead peer)
    delay=S         each frame arrives S seconds late (order kept)
    jitter=S        and a further uniform 0..S seconds late (order may change)
    dup=P           a frame is delivered twice with probability P
    reorder=P       a frame is held back and delivered after the next one, probability P
    corrupt=P       one payload byte is XORed with a random non-zero value (the CRC-8 of
                    E2E profile 2 detects every such error), probability P
    length=P        the payload is cut to 0..len-1 bytes, probability P (a frame is
                    corrupted, or cut, or duplicated: one damage per frame)
    foreign=P       after a frame, with probability P, a frame whose ID the DBC does not define
    flood=N@T+D     from T for D seconds, N frames with ID 0x000 (the highest CAN priority)
                    before each frame
    stuck=T         sensor fault: from T seconds on, every ForceMeasurement reports the force
                    it had at T (a frozen sensor; E2E counter and CRC stay valid)
    force=F@T       sensor fault: from T on, the force reads F newtons (E2E valid); F@T+D: for D s
    only=ID|NAME..  the faults of this direction touch only these frames (IDs or DBC names)
    seed=N          random seed (one value for the spec; no direction)

Times (T) count from the first frame the node sends: the controller's first command (its
first cycle), the plant emulator's first measurement (its start); frames received before
that are at T = 0. Probabilities apply per frame, independently per direction.
Sensor faults need the DBC (``codec``); the default DBC is used when none is given.
"""

from __future__ import annotations

import heapq
import math
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Final

import can

from bus.errors import BusError, BusSpecError

__all__ = ["DirectionFaults", "FaultSpec", "FaultSpecError", "FaultyBus", "parse_fault_spec"]

FLOOD_ID: Final = 0x000
FORCE_MESSAGE: Final = "ForceMeasurement"
#: A frame held back by ``reorder`` goes out after this long when no next frame comes.
REORDER_HOLD_S: Final = 0.05
_MAX_DELAY_S: Final = 10.0
_MAX_COUNT: Final = 1_000_000
_NS: Final = 1_000_000_000
_WIRE_FORCE_LIMIT: Final = 838.8607  # N, the ForceMeasurement signal's range in the DBC


class FaultSpecError(BusSpecError):
    """A malformed fault spec; the message names the item and what is wrong."""


@dataclass(frozen=True, slots=True)
class Burst:
    count: int
    at: float | None = None  # fixed start (s), or
    probability: float = 0.0  # a random start at each frame


@dataclass(frozen=True, slots=True)
class Flood:
    per_frame: int
    at: float
    duration: float


@dataclass(frozen=True, slots=True)
class ForceOverride:
    value: float
    at: float
    duration: float = math.inf


@dataclass(frozen=True)
class DirectionFaults:
    """The faults of one direction (what a node sends, or what it receives)."""

    drop: float = 0.0
    bursts: tuple[Burst, ...] = ()
    cut: float | None = None
    delay: float = 0.0
    jitter: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    length: float = 0.0
    foreign: float = 0.0
    floods: tuple[Flood, ...] = ()
    stuck: float | None = None
    force: tuple[ForceOverride, ...] = ()
    only: tuple[int | str, ...] = ()

    @property
    def active(self) -> bool:
        return self != DirectionFaults(only=self.only)

    @property
    def sensor(self) -> bool:
        return self.stuck is not None or bool(self.force)


@dataclass(frozen=True)
class FaultSpec:
    tx: DirectionFaults = field(default_factory=DirectionFaults)
    rx: DirectionFaults = field(default_factory=DirectionFaults)
    seed: int = 0
    text: str = ""

    @property
    def active(self) -> bool:
        return self.tx.active or self.rx.active


# ------------------------------------------------------------------ parsing
def _number(item: str, text: str, *, low: float = 0.0, high: float = math.inf) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"fault spec item {item!r}: {text!r} is not a number") from None
    if not (math.isfinite(value) and low <= value <= high):
        bounds = f"{low:g} <= value" + (f" <= {high:g}" if math.isfinite(high) else "")
        raise FaultSpecError(f"fault spec item {item!r}: expected a finite number with {bounds}, got {text}")
    return value


def _probability(item: str, text: str) -> float:
    return _number(item, text, high=1.0)


def _count(item: str, text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise FaultSpecError(f"fault spec item {item!r}: {text!r} is not a whole number") from None
    if not 1 <= value <= _MAX_COUNT:
        raise FaultSpecError(f"fault spec item {item!r}: expected 1..{_MAX_COUNT}, got {value}")
    return value


def _at(item: str, text: str, *, needs_duration: bool = False) -> tuple[str, float, float]:
    """'X@T' or 'X@T+D' -> (X, T, D); D is inf when absent (unless required)."""
    head, sep, when = text.partition("@")
    if not sep or not head:
        form = "X@T+D" if needs_duration else "X@T"
        raise FaultSpecError(f"fault spec item {item!r}: expected {form}")
    start, plus, length = when.partition("+")
    if needs_duration and not plus:
        raise FaultSpecError(f"fault spec item {item!r}: expected N@T+D (a start and a duration)")
    at = _number(item, start)
    duration = _number(item, length, low=0.0) if plus else math.inf
    return head, at, duration


def _parse_only(item: str, text: str) -> tuple[int | str, ...]:
    targets: list[int | str] = []
    for part in text.split("|"):
        part = part.strip()
        if not part:
            raise FaultSpecError(f"fault spec item {item!r}: empty ID or message name")
        if part[0].isdigit():
            try:
                frame_id = int(part, 0)
            except ValueError:
                raise FaultSpecError(f"fault spec item {item!r}: {part!r} is not a CAN ID") from None
            if not 0 <= frame_id <= 0x1FFFFFFF:
                raise FaultSpecError(f"fault spec item {item!r}: CAN ID {part} out of range")
            targets.append(frame_id)
        elif part.isidentifier():
            targets.append(part)
        else:
            raise FaultSpecError(f"fault spec item {item!r}: {part!r} is neither an ID nor a message name")
    return tuple(targets)


def _apply(faults: DirectionFaults, item: str, key: str, value: str) -> DirectionFaults:
    if key in ("drop", "dup", "reorder", "corrupt", "length", "foreign"):
        return replace(faults, **{key: _probability(item, value)})
    if key in ("delay", "jitter"):
        return replace(faults, **{key: _number(item, value, high=_MAX_DELAY_S)})
    if key in ("cut", "stuck"):
        return replace(faults, **{key: _number(item, value)})
    if key == "burst":
        if "~" in value:
            count, _, chance = value.partition("~")
            burst = Burst(_count(item, count), probability=_probability(item, chance))
        else:
            if "@" not in value:
                raise FaultSpecError(f"fault spec item {item!r}: expected N@T or N~P")
            count, at, duration = _at(item, value)
            if math.isfinite(duration):
                raise FaultSpecError(f"fault spec item {item!r}: a burst is N@T or N~P (no +D)")
            burst = Burst(_count(item, count), at=at)
        return replace(faults, bursts=(*faults.bursts, burst))
    if key == "flood":
        count, at, duration = _at(item, value, needs_duration=True)
        return replace(faults, floods=(*faults.floods, Flood(_count(item, count), at, duration)))
    if key == "force":
        level, at, duration = _at(item, value)
        force = _number(item, level, low=-_WIRE_FORCE_LIMIT, high=_WIRE_FORCE_LIMIT)
        return replace(faults, force=(*faults.force, ForceOverride(force, at, duration)))
    if key == "only":
        return replace(faults, only=_parse_only(item, value))
    raise FaultSpecError(f"fault spec item {item!r}: unknown fault {key!r}; valid: {', '.join(_KEYS)}")


_KEYS: Final = (
    "drop", "burst", "cut", "delay", "jitter", "dup", "reorder", "corrupt", "length", "foreign",
    "flood", "stuck", "force", "only", "seed",
)  # fmt: skip


def parse_fault_spec(text: str) -> FaultSpec:
    """Parse a SPEC string (see the module docstring); raises :class:`FaultSpecError`."""
    if not isinstance(text, str) or not text.strip():
        raise FaultSpecError(f"a fault spec is KEY=VALUE[,...] such as drop=0.05,seed=1; got {text!r}")
    directions = {"tx": DirectionFaults(), "rx": DirectionFaults()}
    seed = 0
    for raw in text.split(","):
        item = raw.strip()
        key, sep, value = item.partition("=")
        key, value = key.strip().lower(), value.strip()
        if not sep or not key or not value:
            raise FaultSpecError(f"fault spec item {item!r} is not KEY=VALUE (e.g. drop=0.05)")
        where, dot, name = key.partition(".")
        if dot and where not in directions:
            raise FaultSpecError(f"fault spec item {item!r}: direction must be tx or rx, got {where!r}")
        if name == "seed" or key == "seed":
            if dot:
                raise FaultSpecError(f"fault spec item {item!r}: seed applies to the whole spec")
            try:
                seed = int(value, 0)
            except ValueError:
                raise FaultSpecError(f"fault spec item {item!r}: the seed must be a whole number") from None
            if seed < 0:
                raise FaultSpecError(f"fault spec item {item!r}: the seed must be >= 0")
            continue
        for direction in (where,) if dot else ("tx", "rx"):
            directions[direction] = _apply(directions[direction], item, name if dot else key, value)
    spec = FaultSpec(directions["tx"], directions["rx"], seed, text.strip())
    _check_names(spec)
    return spec


def _check_names(spec: FaultSpec) -> None:
    names = {t for d in (spec.tx, spec.rx) for t in d.only if isinstance(t, str)}
    if not names:
        return
    from bus.codec import FrameCodec

    known = FrameCodec().message_names
    for name in sorted(names):
        if name not in known:
            raise FaultSpecError(f"fault spec: only={name}: no such message; known: {', '.join(known)}")


# --------------------------------------------------------------- injection
def _clone(msg: can.Message, data: bytes | bytearray | None = None) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=msg.channel,
        dlc=len(data) if data is not None else msg.dlc,
        data=bytearray(msg.data if data is None else data),
        is_fd=msg.is_fd,
        is_rx=msg.is_rx,
        check=False,
    )


_STAT_KEYS: Final = (
    "passed", "dropped", "duplicated", "delayed", "reordered", "corrupted", "resized",
    "foreign", "flood", "sensor",
)  # fmt: skip


class _Direction:
    """The fault pipeline of one direction: frame in, list of (release_ns, frame) out."""

    def __init__(self, faults: DirectionFaults, seed: int, codec_of: Callable[[], Any]) -> None:
        self.faults = faults
        self.rng = random.Random(seed)
        self._codec_of = codec_of
        self._only: frozenset[int] | None = None
        self._burst_left = 0
        self._bursts_started = [False] * len(faults.bursts)
        self._stuck_value: float | None = None
        self._held: tuple[int, can.Message] | None = None  # (expiry_ns, frame) held by reorder
        self.stats = dict.fromkeys(_STAT_KEYS, 0)
        self.first: dict[str, float] = {}  # fault kind -> fault clock (s) of its first occurrence
        self._foreign_ids: tuple[int, ...] = ()
        if faults.only:
            codec = codec_of()
            ids = set()
            for target in faults.only:
                ids.add(target if isinstance(target, int) else codec.message(target).frame_id)
            self._only = frozenset(ids)
        if faults.foreign:
            used = {message.frame_id for message in codec_of().database.messages}
            self._foreign_ids = tuple(i for i in range(1, 0x800) if i not in used)

    def _count(self, kind: str, t: float, n: int = 1) -> None:
        self.stats[kind] += n
        self.first.setdefault(kind, t)

    def held_expiry(self) -> int | None:
        return self._held[0] if self._held else None

    def release_held(self, now_ns: int, force: bool = False) -> list[tuple[int, can.Message]]:
        if self._held is None or not (force or now_ns >= self._held[0]):
            return []
        _, msg = self._held
        self._held = None
        return [(now_ns, msg)]

    def process(self, msg: can.Message, t: float, now_ns: int) -> list[tuple[int, can.Message]]:
        faults = self.faults
        rng = self.rng
        if (self._only is not None and msg.arbitration_id not in self._only) or not faults.active:
            self.stats["passed"] += 1
            return [(now_ns, msg), *self.release_held(now_ns, force=True)]
        out: list[can.Message] = []
        for flood in faults.floods:
            if flood.at <= t < flood.at + flood.duration:
                for _ in range(flood.per_frame):
                    out.append(
                        can.Message(arbitration_id=FLOOD_ID, is_extended_id=False, data=rng.randbytes(8))
                    )
                self._count("flood", t, flood.per_frame)
        if faults.sensor and self._is_force(msg):
            msg = self._sensor(msg, t)
        if self._lost(t):
            self._count("dropped", t)
            return [(now_ns, m) for m in out] + self.release_held(now_ns, force=True)
        # one kind of damage per frame (corrupt, else resize, else duplicate), so that each
        # is counted once by the receiver: crc, length, stale
        frames = [msg]
        if faults.corrupt and rng.random() < faults.corrupt and len(msg.data):
            data = bytearray(msg.data)
            data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
            frames = [_clone(msg, data)]
            self._count("corrupted", t)
        elif faults.length and rng.random() < faults.length and len(msg.data):
            frames = [_clone(msg, bytes(msg.data[: rng.randrange(len(msg.data))]))]
            self._count("resized", t)
        elif faults.dup and rng.random() < faults.dup:
            frames.append(_clone(msg))
            self._count("duplicated", t)
        msg = frames[0]
        if faults.foreign and rng.random() < faults.foreign:
            frames.append(self._foreign_frame())
            self._count("foreign", t)
        self.stats["passed"] += 1
        out.extend(frames)
        release = now_ns
        if faults.delay or faults.jitter:
            release += round((faults.delay + rng.uniform(0.0, faults.jitter)) * _NS)
            self._count("delayed", t)
        timed = [(now_ns if m.arbitration_id == FLOOD_ID else release, m) for m in out]
        timed += self.release_held(now_ns, force=True)
        if faults.reorder and self._held is None and rng.random() < faults.reorder:
            self._held = (now_ns + round(REORDER_HOLD_S * _NS), msg)
            timed = [(r, m) for r, m in timed if m is not msg]
            self._count("reordered", t)
        return timed

    def _lost(self, t: float) -> bool:
        faults = self.faults
        if faults.cut is not None and t >= faults.cut:
            return True
        for i, burst in enumerate(faults.bursts):
            if burst.at is not None and not self._bursts_started[i] and t >= burst.at:
                self._bursts_started[i] = True
                self._burst_left += burst.count
            elif burst.at is None and self._burst_left == 0 and self.rng.random() < burst.probability:
                self._burst_left += burst.count
        if self._burst_left > 0:
            self._burst_left -= 1
            return True
        return bool(faults.drop) and self.rng.random() < faults.drop

    def _foreign_frame(self) -> can.Message:
        kind = self.rng.randrange(4)
        data = self.rng.randbytes(self.rng.randrange(9))
        if kind == 0:  # an extended-ID frame whose number equals one of ours
            codec = self._codec_of()
            frame_id = self.rng.choice([m.frame_id for m in codec.database.messages])
            return can.Message(arbitration_id=frame_id, is_extended_id=True, data=data)
        if kind == 1:
            return can.Message(
                arbitration_id=self.rng.randrange(0x800, 0x20000000), is_extended_id=True, data=data
            )
        return can.Message(arbitration_id=self.rng.choice(self._foreign_ids), is_extended_id=False, data=data)

    def _is_force(self, msg: can.Message) -> bool:
        codec = self._codec_of()
        force = codec.message(FORCE_MESSAGE)
        return (
            msg.arbitration_id == force.frame_id and not msg.is_extended_id and len(msg.data) == force.length
        )

    def _sensor(self, msg: can.Message, t: float) -> can.Message:
        faults = self.faults
        value = None
        if faults.stuck is not None and t >= faults.stuck:
            if self._stuck_value is None:
                self._stuck_value = float(self._decode(msg)["force"])
            value = self._stuck_value
        for override in faults.force:
            if override.at <= t < override.at + override.duration:
                value = override.value
        if value is None:
            return msg
        signals = self._decode(msg)
        protection = self._codec_of().protection(FORCE_MESSAGE)
        counter = int(signals.pop(protection.counter_signal))
        signals.pop(protection.crc_signal)
        signals["force"] = value
        signals = {k: (int(v) if not isinstance(v, float) else v) for k, v in signals.items()}
        encoded = self._codec_of().encode(FORCE_MESSAGE, signals, counter=counter)
        self._count("sensor", t)
        out = _clone(msg, encoded.data)
        return out

    def _decode(self, msg: can.Message) -> dict[str, Any]:
        return dict(self._codec_of().message(FORCE_MESSAGE).decode(bytes(msg.data), decode_choices=False))


class FaultyBus(can.BusABC):
    """A bus that injects the faults of ``spec`` into the traffic of ``bus`` (which it owns:
    ``shutdown`` shuts it down too). ``stats`` counts what was done, per direction."""

    def __init__(
        self,
        bus: can.BusABC,
        spec: FaultSpec | str,
        *,
        codec: Any = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.inner = bus
        self.spec = parse_fault_spec(spec) if isinstance(spec, str) else spec
        self._codec = codec
        self._clock = clock
        self._t0_ns: int | None = None
        self._tx = _Direction(self.spec.tx, self.spec.seed * 2, self._codec_of)
        self._rx = _Direction(self.spec.rx, self.spec.seed * 2 + 1, self._codec_of)
        self._seq = 0
        self._rx_heap: list[tuple[int, int, can.Message]] = []
        self._tx_heap: list[tuple[int, int, can.Message]] = []
        self.channel_info = f"faults[{self.spec.text}] on {getattr(bus, 'channel_info', bus)}"
        super().__init__(channel=getattr(bus, "channel", None))

    def _codec_of(self) -> Any:
        if self._codec is None:
            from bus.codec import FrameCodec

            self._codec = FrameCodec()
        return self._codec

    @property
    def stats(self) -> dict[str, Any]:
        """``{spec, seed, tx: {passed, dropped, ...}, rx: {...}, first: {tx: {kind: s}, rx: ...}}``."""
        return {
            "spec": self.spec.text,
            "seed": self.spec.seed,
            "tx": dict(self._tx.stats),
            "rx": dict(self._rx.stats),
            "first": {"tx": dict(self._tx.first), "rx": dict(self._rx.first)},
        }

    def fault_time(self, now_ns: int | None = None) -> float:
        """Seconds on the fault clock (0 until the node sends its first frame)."""
        if self._t0_ns is None:
            return 0.0
        return ((self._clock() if now_ns is None else now_ns) - self._t0_ns) / _NS

    def _now(self, *, start: bool) -> tuple[int, float]:
        """The clock, and the fault clock; ``start``: a frame sent starts the fault clock."""
        now = self._clock()
        if self._t0_ns is None:
            if not start:
                return now, 0.0
            self._t0_ns = now
        return now, (now - self._t0_ns) / _NS

    def _push(self, heap: list, items: Iterable[tuple[int, can.Message]]) -> None:
        for release, msg in items:
            self._seq += 1
            heapq.heappush(heap, (release, self._seq, msg))

    def _flush_tx(self, now_ns: int, *, everything: bool = False) -> None:
        self._push(self._tx_heap, self._tx.release_held(now_ns, force=everything))
        while self._tx_heap and (everything or self._tx_heap[0][0] <= now_ns):
            _, _, msg = heapq.heappop(self._tx_heap)
            self.inner.send(msg)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now, t = self._now(start=True)
        self._flush_tx(now)
        for release, out in self._tx.process(msg, t, now):
            if release <= now and not self._tx_heap:
                self.inner.send(out, timeout)
            else:
                self._push(self._tx_heap, [(release, out)])
        self._flush_tx(now)

    def _next_event(self) -> int | None:
        times = [heap[0][0] for heap in (self._rx_heap, self._tx_heap) if heap]
        times += [t for t in (self._rx.held_expiry(), self._tx.held_expiry()) if t is not None]
        return min(times) if times else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # timeouts on the monotonic clock; release times on the fault clock (injectable)
        deadline = None if timeout is None else time.monotonic_ns() + round(timeout * _NS)
        polled = False  # with the deadline passed, the inner bus is still asked once
        while True:
            now = self._clock()
            self._flush_tx(now)
            self._push(self._rx_heap, self._rx.release_held(now))
            if self._rx_heap and self._rx_heap[0][0] <= now:
                return heapq.heappop(self._rx_heap)[2], False
            left = None if deadline is None else deadline - time.monotonic_ns()
            if left is not None and left <= 0 and polled:
                return None, False
            event = self._next_event()
            waits = [w for w in (left, None if event is None else event - now) if w is not None]
            msg = self.inner.recv(timeout=max(0, min(waits)) / _NS if waits else None)
            polled = msg is None
            if msg is not None:
                now, t = self._now(start=False)
                self._push(self._rx_heap, self._rx.process(msg, t, now))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Like :meth:`can.BusABC.recv`, timed on the monotonic clock."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg, filtered = self._recv_internal(left)
            if msg is not None and (filtered or self._matches_filters(msg)):
                return msg
            if msg is None and deadline is not None and time.monotonic() >= deadline:
                return None

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        try:
            self._flush_tx(self._clock(), everything=True)
        except (can.CanError, BusError, OSError):
            pass
        finally:
            self.inner.shutdown()
            super().shutdown()
