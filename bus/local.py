"""A private local CAN bus: Unix-domain sockets in a 0700 run directory, no broker.

Every node binds one ``SOCK_SEQPACKET`` listener in the run directory (and one stream
listener for listen-only nodes) and, when it
opens, connects to each listener already there: one connection per pair of nodes,
used both ways. A frame sent by one node goes straight to every other node, as on a
CAN bus (not back to the sender unless ``receive_own_messages=True``). No process
relays frames, so a round trip costs two wake-ups, not four (docs/local-bus.md).

Who can join: the run directory must belong to this process's effective uid with no
group or other permission bits, and every connection, made or accepted, is checked
with ``SO_PEERCRED``: a peer of another uid is closed before any frame is read from it
or sent to it.

A peer that does not read loses frames once about 2,700 wait for it (counted in
:attr:`LocalBus.dropped`) instead of blocking the sender, as a SocketCAN reader whose
receive buffer overflows.

Every frame is stamped by the kernel when it is queued to the reader (``SO_TIMESTAMPNS``,
as SocketCAN does), so its timestamp is its send time however late it is read. A node that
only listens (a bus logger) can therefore read in batches (``batch_ms``): it is not woken by
each frame, and the loop's nodes are not preempted by it twice a cycle. A listen-only node
(``listen_only=True``) goes further: the others write each frame to it, stamped with its send
time, over one stream per sender, which it reads many frames to a system call
(:meth:`LocalBus.drain`, :func:`candump_lines` for a log without a ``can.Message`` a frame). A node that takes
turns with another (lockstep) can poll for the answer before it blocks (``spin_us``): the
answer comes within tens of microseconds, and a blocked process's wake-up costs as much.

Python::

    with PrivateBus() as private:              # a fresh 0700 run directory
        bus = LocalBus(str(private.path))      # or open_bus(private.spec)

python-can: the ``can.interface`` entry point ``rtforce_local`` (pyproject.toml), so
``python -m can.logger -i rtforce_local -c RUN_DIR -f run.log`` records a run.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import re
import secrets
import select
import shutil
import socket
import stat
import struct
import tempfile
import threading
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Final, Self

import can

__all__ = [
    "FEED_SUFFIX",
    "SOCKET_SUFFIX",
    "TAP_SUFFIX",
    "LocalBus",
    "PrivateBus",
    "candump_line",
    "candump_lines",
    "check_private_directory",
    "decode_frame",
    "encode_frame",
    "local_channel_path",
    "packet_id",
]

_log = logging.getLogger(__name__)

SOCKET_SUFFIX: Final = ".sock"  # a node's frames (SOCK_SEQPACKET)
FEED_SUFFIX: Final = ".feed"  # a node's stream listener, where listen-only nodes connect
TAP_SUFFIX: Final = ".tap"  # a listen-only node's stream listener, where nodes connect
_JOIN_LOCK: Final = ".join.lock"
_PRIVATE_MODE: Final = 0o700
_LISTEN_BACKLOG: Final = 64
#: Longest path a Unix-domain socket address holds on Linux (sun_path, less the NUL).
_SUN_PATH_MAX: Final = 107
_NAME: Final = re.compile(r"[A-Za-z0-9_.\-]{1,64}")

# Wire format of one frame: arbitration id, flags, DLC, then the data bytes.
_HEADER: Final = struct.Struct("<IBB")
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = (1 << bit for bit in range(6))
_MAX_PACKET: Final = _HEADER.size + 64
_SEND_FLAGS: Final = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_PEERCRED: Final = struct.Struct("3i")  # pid, uid, gid
_SO_TIMESTAMPNS: Final = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC: Final = struct.Struct("qq")  # struct timespec: seconds, nanoseconds
_ANCILLARY: Final = socket.CMSG_SPACE(_TIMESPEC.size)
_BATCH_MAX_MS: Final = 1000.0
_SPIN_MAX_US: Final = 10_000.0
_BATCH_MAX_FRAMES: Final = 4096  # read from one connection at a time, at most
#: A frame on a listener's stream: its send time (ns since the epoch, the sender's clock, which
#: on one machine is the kernel's stamp's clock) and the packet's length, then the packet.
_RECORD: Final = struct.Struct("<qB")
_FEED_READ_BYTES: Final = 1 << 18
#: the socket type of each kind of connection: a peer (frames both ways), a tap (this node
#: writes its frames to a listen-only node), a feed (a listen-only node reads a node's frames)
_SOCKET_TYPE: Final = {"peer": socket.SOCK_SEQPACKET, "tap": socket.SOCK_STREAM, "feed": socket.SOCK_STREAM}
# candump -L's error-frame identifier and its CAN FD flags, as python-can writes them
_CAN_ERR_BUSERROR_ID: Final = 0x20000080
_CANFD_BRS, _CANFD_ESI = 0x01, 0x02
#: Bytes queued towards one peer (the kernel doubles it): about 2,700 frames, over a
#: second of a 1 kHz loop, before a peer that does not read loses any.
_SEND_BUFFER: Final = 1 << 20


def _base_directory() -> Path:
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and Path(runtime).is_dir():
        return Path(runtime)
    return Path(tempfile.gettempdir())


def check_private_directory(path: Path) -> None:
    """Raise :class:`can.CanInitializationError` unless ``path`` is a real directory of
    this effective uid that no group or other user can enter."""
    try:
        info = os.lstat(path)
    except OSError as exc:
        raise can.CanInitializationError(f"local bus directory {path}: {exc.strerror}") from exc
    if not stat.S_ISDIR(info.st_mode):
        raise can.CanInitializationError(f"local bus directory {path} is not a directory (or is a link)")
    if info.st_uid != os.geteuid():
        raise can.CanInitializationError(
            f"local bus directory {path} belongs to uid {info.st_uid}, "
            f"not to this process (uid {os.geteuid()})"
        )
    if info.st_mode & 0o077:
        raise can.CanInitializationError(
            f"local bus directory {path} has mode {stat.S_IMODE(info.st_mode):o}; "
            f"a private bus needs {_PRIVATE_MODE:o} (no group or other access)"
        )


def local_channel_path(channel: str) -> Path:
    """The run directory a ``local:`` channel names: an absolute path as given, or NAME
    under ``$XDG_RUNTIME_DIR/rtforce-UID/`` (else the system temporary folder), created
    0700 when absent."""
    if os.path.isabs(channel):
        return Path(channel)
    if not _NAME.fullmatch(channel):
        raise can.CanInitializationError(
            f"local bus channel {channel!r} is neither an absolute path nor a name of letters, digits, '._-'"
        )
    parent = _base_directory() / f"rtforce-{os.geteuid()}"
    for folder in (parent, parent / channel):
        with contextlib.suppress(FileExistsError):
            folder.mkdir(mode=_PRIVATE_MODE)
        check_private_directory(folder)
    return parent / channel


class PrivateBus:
    """A run's private local bus: :meth:`start` creates a fresh 0700 run directory
    (under ``$XDG_RUNTIME_DIR``, else the system temporary folder), :meth:`stop`
    removes it with whatever sockets are left in it.

    >>> with PrivateBus() as private:           # doctest: +SKIP
    ...     bus = open_bus(private.spec)
    """

    def __init__(self, prefix: str = "rtforce-bus-") -> None:
        self._prefix = prefix
        self._path: Path | None = None

    @property
    def path(self) -> Path:
        """The run directory (only while started)."""
        if self._path is None:
            raise can.CanOperationError("the private bus is not started (call start() or use 'with')")
        return self._path

    @property
    def spec(self) -> str:
        """Bus spec for :func:`bus.transport.open_bus`: ``local:RUN_DIR``."""
        return f"local:{self.path}"

    def start(self) -> Self:
        """Create the run directory; returns self."""
        if self._path is None:
            self._path = Path(tempfile.mkdtemp(prefix=self._prefix, dir=_base_directory()))
        return self

    def stop(self) -> None:
        """Remove the run directory; the nodes still open lose their peers."""
        if self._path is not None:
            shutil.rmtree(self._path, ignore_errors=True)
            self._path = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"PrivateBus({self._path or 'not started'})"


def _peer_uid(sock: socket.socket) -> int:
    _pid, uid, _gid = _PEERCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size))
    return uid


def _kernel_timestamp(ancillary: list[tuple[int, int, bytes]]) -> float | None:
    """The SCM_TIMESTAMPNS time (s since the epoch) of a received frame; None without one."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            seconds, nanoseconds = _TIMESPEC.unpack_from(data)
            return seconds + nanoseconds * 1e-9
    return None


def encode_frame(msg: can.Message) -> bytes:
    """The bytes of ``msg`` on the local bus (6-byte header, then the data)."""
    flags = (
        (_EXTENDED if msg.is_extended_id else 0)
        | (_REMOTE if msg.is_remote_frame else 0)
        | (_ERROR if msg.is_error_frame else 0)
        | (_FD if msg.is_fd else 0)
        | (_BRS if msg.bitrate_switch else 0)
        | (_ESI if msg.error_state_indicator else 0)
    )
    return _HEADER.pack(msg.arbitration_id, flags, msg.dlc) + bytes(msg.data)


def decode_frame(packet: bytes, channel: str | None = None, timestamp: float | None = None) -> can.Message:
    """The message carried by ``packet`` (see :func:`encode_frame`), stamped ``timestamp``
    (seconds since the epoch; default now)."""
    arbitration_id, flags, dlc = _HEADER.unpack_from(packet)
    return can.Message(
        timestamp=time.time() if timestamp is None else timestamp,
        arbitration_id=arbitration_id,
        is_extended_id=bool(flags & _EXTENDED),
        is_remote_frame=bool(flags & _REMOTE),
        is_error_frame=bool(flags & _ERROR),
        is_fd=bool(flags & _FD),
        bitrate_switch=bool(flags & _BRS),
        error_state_indicator=bool(flags & _ESI),
        dlc=dlc,
        data=packet[_HEADER.size :],
        channel=channel,
        is_rx=True,
        check=False,
    )


def packet_id(packet: bytes) -> int:
    """The arbitration ID of the frame ``packet`` (see :func:`encode_frame`)."""
    return _HEADER.unpack_from(packet)[0]


def candump_line(timestamp: float, packet: bytes, channel: str) -> str:
    """The line python-can's ``CanutilsLogWriter`` (candump -L, ``.log``) writes for the frame
    ``packet`` received at ``timestamp`` on ``channel``, made without a ``can.Message``: a bus
    logger's fast path (:meth:`LocalBus.drain`, :func:`candump_lines`). tests/test_bus_local.py
    holds it equal to python-can's writer for every kind of frame."""
    arbitration_id, flags, _dlc = _HEADER.unpack_from(packet)
    if flags & _ERROR:
        identifier, end = f"{_CAN_ERR_BUSERROR_ID:08X}", "\n"
    else:
        identifier, end = (f"{arbitration_id:08X}" if flags & _EXTENDED else f"{arbitration_id:03X}"), " R\n"
    if flags & _REMOTE:
        return f"({timestamp:f}) {channel} {identifier}#R{end}"
    fd = ""
    if flags & _FD:
        fd = f"#{(_CANFD_BRS if flags & _BRS else 0) | (_CANFD_ESI if flags & _ESI else 0):X}"
    return f"({timestamp:f}) {channel} {identifier}#{fd}{packet[_HEADER.size :].hex().upper()}{end}"


def candump_lines(records: Iterable[tuple[float, bytes]], channel: str, not_before: float) -> list[str]:
    """:func:`candump_line` of each (timestamp, packet) record, a time before ``not_before``
    written as ``not_before`` (as python-can's writer does with frames older than its first)."""
    lines = []
    unpack, data = _HEADER.unpack_from, _HEADER.size
    for timestamp, packet in records:
        arbitration_id, flags, _dlc = unpack(packet)
        if timestamp < not_before:
            timestamp = not_before
        if flags:
            lines.append(candump_line(timestamp, packet, channel))
        else:  # a classic frame with a standard ID: nearly every frame (inlined for speed)
            lines.append(f"({timestamp:f}) {channel} {arbitration_id:03X}#{packet[data:].hex().upper()} R\n")
    return lines


_SELECT_FD_LIMIT: Final = 1024  # FD_SETSIZE: select() takes no descriptor beyond it


class LocalBus(can.BusABC):
    """One node of the private local bus in the run directory ``channel``.

    :param channel: the run directory (absolute path) or a NAME, see :func:`local_channel_path`.
    :param receive_own_messages: also receive the frames this node sends.
    :param listen_only: a node that never sends (a bus logger, a monitor): every other node
        writes its frames to it over one stream connection, which it reads many frames at a
        time (one system call per connection and batch, not one per frame); it reads them
        in batches (``batch_ms``) or as they come (0). :meth:`send` raises.
    :param batch_ms: for a node that only listens: a receive that finds no frame waiting
        sleeps up to this long before it looks again, instead of being woken by the next
        frame (0: woken by each frame, as a loop's node must be). Timestamps stay the
        frames' send times.
    :param spin_us: a receive that finds no frame waiting polls for up to this long before it
        blocks; for a node in lockstep, whose answer comes within tens of microseconds, where a
        wake-up from a block costs as much (0: block at once).
    Other keyword arguments (``bitrate``, ``fd``, ...) are accepted and ignored: the bus
    has no bit timing and carries CAN FD frames as they are.
    """

    def __init__(
        self,
        channel: str,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        batch_ms: float = 0.0,
        spin_us: float = 0.0,
        listen_only: bool = False,
        **kwargs: Any,
    ) -> None:
        if not 0.0 <= float(batch_ms) <= _BATCH_MAX_MS:
            raise can.CanInitializationError(f"batch_ms must be within 0-{_BATCH_MAX_MS:g}, got {batch_ms!r}")
        if not 0.0 <= float(spin_us) <= _SPIN_MAX_US:
            raise can.CanInitializationError(f"spin_us must be within 0-{_SPIN_MAX_US:g}, got {spin_us!r}")
        self._batch_s = float(batch_ms) / 1e3
        self._spin_s = float(spin_us) / 1e6
        self._listen_only = bool(listen_only)
        self._directory = local_channel_path(str(channel))
        check_private_directory(self._directory)
        self.channel = str(channel)
        self.channel_info = f"rtforce local bus in {self._directory}"
        self.dropped = 0
        self.refused = 0
        self.malformed = 0
        self._receive_own = receive_own_messages
        self._own: deque[can.Message] = deque()
        self._batch: deque[tuple[float, bytes]] = deque()  # read, not yet handed out
        self._peers: dict[int, socket.socket] = {}  # frames both ways; on a listener: its feeds
        self._taps: dict[int, socket.socket] = {}  # listeners this node writes its frames to
        self._streams: dict[int, bytes] = {}  # a listener's part-read records, by feed
        # held while the peer table changes, from accept() to the new entry: send() and a
        # Notifier's recv() may run in two threads, and a frame sent right after a node
        # joined must find it in the table
        self._peers_lock = threading.RLock()
        self._ready: list[int] = []
        self._epoll = select.epoll()
        self._listener_poll = select.poll()
        self._listeners: dict[int, tuple[socket.socket, str]] = {}  # by fd: socket, who joins there
        stem = self._directory / f"{os.getpid()}-{secrets.token_hex(4)}"
        suffixes = (TAP_SUFFIX,) if self._listen_only else (SOCKET_SUFFIX, FEED_SUFFIX)
        self._paths = [stem.with_name(stem.name + suffix) for suffix in suffixes]
        if max(len(os.fsencode(path)) for path in self._paths) > _SUN_PATH_MAX:
            raise can.CanInitializationError(
                f"local bus directory {self._directory} is too long for a socket address"
            )
        try:
            self._join()
        except OSError as exc:
            self._close_all()
            raise can.CanInitializationError(
                f"cannot join the local bus in {self._directory}: {exc}"
            ) from exc
        super().__init__(channel, can_filters, **kwargs)

    # --- joining ------------------------------------------------------------------------
    #
    # A node binds NAME.sock (SOCK_SEQPACKET: frames both ways with every other node) and
    # NAME.feed (SOCK_STREAM: where listeners that join later connect); a listener binds
    # NAME.tap (SOCK_STREAM: where nodes that join later connect). Whoever joins second
    # connects, under the directory's join lock, so each pair is connected once.

    def _join(self) -> None:
        lock = os.open(self._directory / _JOIN_LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if self._listen_only:  # (where it binds, who connects there) and whom it connects to
                binds, wanted = [(self._paths[0], "feed")], {FEED_SUFFIX: "feed"}
            else:
                binds = [(self._paths[0], "peer"), (self._paths[1], "tap")]
                wanted = {SOCKET_SUFFIX: "peer", TAP_SUFFIX: "tap"}
            for path, role in binds:
                self._bind(path, role)
            own = {os.fspath(path) for path in self._paths}
            for entry in os.scandir(self._directory):
                suffix = os.path.splitext(entry.name)[1]
                if suffix in wanted and entry.path not in own:
                    self._connect(Path(entry.path), wanted[suffix])
        finally:
            os.close(lock)

    def _bind(self, path: Path, role: str) -> None:
        """Listen at ``path`` for connections that join as ``role``."""
        listener = socket.socket(socket.AF_UNIX, _SOCKET_TYPE[role] | socket.SOCK_CLOEXEC)
        self._listeners[listener.fileno()] = (listener, role)
        listener.bind(os.fspath(path))
        os.chmod(path, 0o600)
        listener.listen(_LISTEN_BACKLOG)
        listener.setblocking(False)
        self._listener_poll.register(listener.fileno(), select.POLLIN)
        if role != "tap":  # a tap is only written to: it joins when this node next sends
            self._epoll.register(listener.fileno(), select.EPOLLIN)

    def _connect(self, path: Path, role: str) -> None:
        # non-blocking: a node whose accept queue is full is skipped, not waited for
        sock = socket.socket(socket.AF_UNIX, _SOCKET_TYPE[role] | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
        try:
            sock.connect(os.fspath(path))
        except ConnectionRefusedError:
            sock.close()
            # left by a process that was killed: nobody listens there (nor, for a node, at its
            # other socket)
            stale = [path] if role == "tap" else [path.with_suffix(s) for s in (SOCKET_SUFFIX, FEED_SUFFIX)]
            for leftover in stale:
                with contextlib.suppress(FileNotFoundError):
                    leftover.unlink()
            return
        except OSError as exc:
            sock.close()
            if exc.errno not in (errno.ENOENT, errno.EAGAIN):
                raise
            return
        self._add(sock, role, f"listener {path.name}")

    def _add(self, sock: socket.socket, role: str, what: str) -> None:
        """Admit ``sock`` as a ``peer`` (frames both ways), a ``tap`` (a listener this node
        writes to) or a ``feed`` (a node this listener reads), if its process has our uid."""
        uid = _peer_uid(sock)
        if uid != os.geteuid():
            self.refused += 1
            _log.warning("local bus %s: refused %s of uid %d", self._directory, what, uid)
            sock.close()
            return
        sock.setblocking(False)
        with self._peers_lock:
            if role == "tap":
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SEND_BUFFER)
                self._taps[sock.fileno()] = sock
                return
            if role == "peer":
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SEND_BUFFER)
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)  # the kernel stamps each frame
            else:
                self._streams[sock.fileno()] = b""
            self._peers[sock.fileno()] = sock
            self._epoll.register(sock.fileno(), select.EPOLLIN)

    def _accept_pending(self) -> None:
        # a poll of the listeners alone costs a few times less than a refused accept()
        if self._listener_poll.poll(0):
            self._accept_all()

    def _accept_all(self) -> None:
        with self._peers_lock:
            for listener, role in list(self._listeners.values()):
                while True:
                    try:
                        sock, _ = listener.accept()
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        return  # the listener was closed by shutdown() in another thread
                    self._add(sock, role, "connection")

    def _drop_peer(self, fd: int) -> None:
        with self._peers_lock:
            sock = self._peers.pop(fd, None)
            self._streams.pop(fd, None)
            if sock is not None:
                self._epoll.unregister(fd)
                sock.close()

    def _drop_tap(self, fd: int) -> None:
        with self._peers_lock:
            sock = self._taps.pop(fd, None)
            if sock is not None:
                sock.close()

    # --- frames ---------------------------------------------------------------------------

    @property
    def spin_us(self) -> float:
        """How long a receive polls before it blocks (us; 0: it blocks at once)."""
        return self._spin_s * 1e6

    @property
    def listen_only(self) -> bool:
        """True for a node that never sends (see the class's ``listen_only``)."""
        return self._listen_only

    @property
    def peer_count(self) -> int:
        """Nodes this one exchanges frames with (on a listener: the nodes it hears)."""
        self._accept_pending()
        return len(self._peers)

    @property
    def tap_count(self) -> int:
        """Listen-only nodes this one writes its frames to."""
        self._accept_pending()
        return len(self._taps)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every other node; never blocks (``timeout`` is not needed)."""
        if self._listen_only:
            raise can.CanOperationError("a listen-only node of the local bus does not send")
        packet = encode_frame(msg)
        with self._peers_lock:
            self._accept_pending()
            peers = list(self._peers.items())
            taps = list(self._taps.items())
        for fd, sock in peers:
            try:
                sock.send(packet, _SEND_FLAGS)
            except BlockingIOError:
                self.dropped += 1
            except OSError:
                self._drop_peer(fd)  # that node closed or died
        if taps:
            self._feed(taps, _RECORD.pack(time.time_ns(), len(packet)) + packet)
        if self._receive_own:
            echo = decode_frame(packet)
            echo.is_rx = False
            self._own.append(echo)

    def _feed(self, taps: list[tuple[int, socket.socket]], record: bytes) -> None:
        """Write one frame's record (send time, length, packet) to every listener."""
        for fd, sock in taps:
            try:
                written = sock.send(record, _SEND_FLAGS)
            except BlockingIOError:
                self.dropped += 1
                continue
            except OSError:
                self._drop_tap(fd)  # that listener closed or died
                continue
            if written != len(record):
                # a record this small is queued whole or not at all; should the kernel ever
                # split one, that stream has lost its framing: close it (the listener sees it)
                self.dropped += 1
                self._drop_tap(fd)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Next frame, or None after ``timeout`` seconds (python-can's contract).

        Without filters it reads the socket directly: python-can's generic loop and its
        debug log cost more than the read itself.
        """
        if self.filters is not None:
            return super().recv(timeout)
        return self._recv_internal(timeout)[0]

    def drain(self) -> list[tuple[float, bytes]]:
        """Every frame waiting now (none waited for), oldest first, as (send time in seconds
        since the epoch, packet) pairs, without a ``can.Message`` each: a bus logger's fast path
        (:func:`candump_lines`, :func:`decode_frame`). Frames of ``receive_own_messages`` are left
        to :meth:`recv`."""
        records = list(self._batch)
        self._batch.clear()
        events = self._epoll.poll(0)
        if events:
            records += self._read_all([fd for fd, _ in events])
        return records

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._batch_s or self._listen_only:
            return self._recv_batched(timeout), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._own:
                return self._own.popleft(), False
            msg = self._read_ready()
            if msg is not None:
                return msg, False
            if self._spin_s and timeout != 0.0 and (events := self._spin(deadline)):
                self._ready = [fd for fd, _ in events]
                continue
            if deadline is None:
                events = self._epoll.poll(-1)
            elif not self._wait_readable(max(0.0, deadline - time.monotonic())):
                return None, False
            else:
                events = self._epoll.poll(0)
            self._ready = [fd for fd, _ in events]

    def _spin(self, deadline: float | None) -> list[tuple[int, int]]:
        """Poll for up to ``spin_us`` (not past ``deadline``) for a readable socket; its events.
        It does not yield the CPU between polls: with a low-priority job busy on every CPU, a
        yield handed the CPU to that job for its whole time slice (lockstep at 6,000 cycles/s,
        round trip p99 3.6 ms, against 11,400/s and 56 us without: docs/local-bus.md)."""
        end = time.monotonic() + self._spin_s
        if deadline is not None:
            end = min(end, deadline)
        while not (events := self._epoll.poll(0)) and time.monotonic() < end:
            pass
        return events

    def _recv_batched(self, timeout: float | None) -> can.Message | None:
        """``batch_ms`` or ``listen_only``: every frame waiting on every connection is read at
        once and handed out in the order they went on the bus (their send times: a log stays in
        bus order across its senders); with none waiting, a sleep of ``batch_ms`` (or to the
        deadline), or with no batch a wait for the next frame."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._own:
                return self._own.popleft()
            if self._batch:
                timestamp, packet = self._batch.popleft()
                return decode_frame(packet, timestamp=timestamp)
            events = self._epoll.poll(0)
            if events:
                self._batch.extend(self._read_all([fd for fd, _ in events]))
                continue
            if deadline is not None and time.monotonic() >= deadline:
                return None
            if self._batch_s:
                self._sleep_for_batch(deadline)
            elif deadline is None:
                self._epoll.poll(-1)
            else:
                self._wait_readable(max(0.0, deadline - time.monotonic()))

    def _read_all(self, fds: list[int]) -> list[tuple[float, bytes]]:
        """Every frame waiting on the sockets ``fds`` (new nodes accepted), oldest first."""
        records: list[tuple[float, bytes]] = []
        for fd in fds:
            if fd in self._listeners:
                self._accept_all()
                continue
            sock = self._peers.get(fd)
            if sock is None:
                continue
            if self._listen_only:
                self._read_feed(fd, sock, records)
                continue
            for _ in range(_BATCH_MAX_FRAMES):
                record = self._receive_packet(fd, sock)
                if record is None:
                    break
                records.append(record)
        records.sort(key=_send_time)  # stable: one sender's frames keep their order
        return records

    def _read_feed(self, fd: int, sock: socket.socket, records: list[tuple[float, bytes]]) -> None:
        """Append the whole records waiting on the feed ``sock``; keep a part-read one for later."""
        chunks = [self._streams.get(fd, b"")]
        closed = False
        while True:
            try:
                chunk = sock.recv(_FEED_READ_BYTES)
            except BlockingIOError:
                break
            except OSError:
                chunk = b""
            if not chunk:
                closed = True  # end of file: that node has gone
                break
            chunks.append(chunk)
        stream = b"".join(chunks)
        at, end, header, maximum = 0, len(stream), _RECORD.size, _MAX_PACKET
        while end - at >= header:
            nanoseconds, length = _RECORD.unpack_from(stream, at)
            if not _HEADER.size <= length <= maximum:
                self.malformed += 1
                _log.warning("local bus %s: a record of %d bytes; feed closed", self._directory, length)
                closed = True
                break
            if end - at - header < length:
                break
            records.append((nanoseconds / 1e9, stream[at + header : at + header + length]))
            at += header + length
        if closed:
            self._drop_peer(fd)
        else:
            self._streams[fd] = stream[at:]

    def _sleep_for_batch(self, deadline: float | None) -> None:
        """Sleep ``batch_ms``, or less where the caller's deadline comes first."""
        seconds = self._batch_s if deadline is None else min(self._batch_s, deadline - time.monotonic())
        if seconds > 0:
            time.sleep(seconds)

    def _wait_readable(self, seconds: float) -> bool:
        """Wait up to ``seconds`` for a frame or a node. epoll's timeout is in milliseconds,
        rounded up, so a loop that sleeps until shortly before its deadline would wake up to a
        millisecond late; select's is in microseconds, and the epoll descriptor is readable
        exactly when one of the sockets it watches is."""
        fd = self._epoll.fileno()
        if fd >= _SELECT_FD_LIMIT:
            return bool(self._epoll.poll(seconds))
        return bool(select.select([fd], [], [], seconds)[0])

    def _read_ready(self) -> can.Message | None:
        """A frame from a socket the last poll found readable, or None when they are all read."""
        while self._ready:
            fd = self._ready.pop()
            if fd in self._listeners:
                self._accept_all()
                continue
            sock = self._peers.get(fd)
            if sock is None:
                continue
            # one frame per readiness: the level-triggered poll reports a socket again while
            # frames wait, which costs less than a refused recv() once it is empty
            record = self._receive_packet(fd, sock)
            if record is not None:
                return decode_frame(record[1], timestamp=record[0])
        return None

    def _receive_packet(self, fd: int, sock: socket.socket) -> tuple[float, bytes] | None:
        """The next frame waiting on ``sock`` with its send time; None when none waits, or when
        that node has gone (its connection is then dropped)."""
        try:
            packet, ancillary, _flags, _address = sock.recvmsg(_MAX_PACKET, _ANCILLARY)
        except BlockingIOError:
            return None
        except OSError:
            packet, ancillary = b"", []
        if len(packet) < _HEADER.size:
            self._drop_peer(fd)  # end of file: that node has gone
            return None
        timestamp = _kernel_timestamp(ancillary)
        return (time.time() if timestamp is None else timestamp), packet

    def fileno(self) -> int:
        """A descriptor that is readable when a frame (or a new node) is waiting."""
        return self._epoll.fileno()

    def shutdown(self) -> None:
        """Leave the bus: close every connection and remove this node's sockets."""
        if self._is_shutdown:
            return
        self._close_all()
        super().shutdown()

    def _close_all(self) -> None:
        for fd in list(self._peers):
            self._drop_peer(fd)
        for fd in list(self._taps):
            self._drop_tap(fd)
        for listener, _role in getattr(self, "_listeners", {}).values():
            listener.close()
        for path in self._paths:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        self._epoll.close()


def _send_time(record: tuple[float, bytes]) -> float:
    return record[0]
