"""A private local CAN bus: Unix-domain sockets in a 0700 run directory, no broker.

Every node binds one ``SOCK_SEQPACKET`` listener in the run directory and, when it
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
each frame, and the loop's nodes are not preempted by it twice a cycle. A node that takes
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
from pathlib import Path
from typing import Any, Final, Self

import can

__all__ = [
    "LocalBus",
    "PrivateBus",
    "check_private_directory",
    "decode_frame",
    "encode_frame",
    "local_channel_path",
]

_log = logging.getLogger(__name__)

SOCKET_SUFFIX: Final = ".sock"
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


_SELECT_FD_LIMIT: Final = 1024  # FD_SETSIZE: select() takes no descriptor beyond it


class LocalBus(can.BusABC):
    """One node of the private local bus in the run directory ``channel``.

    :param channel: the run directory (absolute path) or a NAME, see :func:`local_channel_path`.
    :param receive_own_messages: also receive the frames this node sends.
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
        **kwargs: Any,
    ) -> None:
        if not 0.0 <= float(batch_ms) <= _BATCH_MAX_MS:
            raise can.CanInitializationError(f"batch_ms must be within 0-{_BATCH_MAX_MS:g}, got {batch_ms!r}")
        if not 0.0 <= float(spin_us) <= _SPIN_MAX_US:
            raise can.CanInitializationError(f"spin_us must be within 0-{_SPIN_MAX_US:g}, got {spin_us!r}")
        self._batch_s = float(batch_ms) / 1e3
        self._spin_s = float(spin_us) / 1e6
        self._directory = local_channel_path(str(channel))
        check_private_directory(self._directory)
        self.channel = str(channel)
        self.channel_info = f"rtforce local bus in {self._directory}"
        self.dropped = 0
        self.refused = 0
        self._receive_own = receive_own_messages
        self._own: deque[can.Message] = deque()
        self._batch: deque[can.Message] = deque()  # batch_ms: read, not yet handed out
        self._peers: dict[int, socket.socket] = {}
        # held while the peer table changes, from accept() to the new entry: send() and a
        # Notifier's recv() may run in two threads, and a frame sent right after a node
        # joined must find it in the table
        self._peers_lock = threading.RLock()
        self._ready: list[int] = []
        self._epoll = select.epoll()
        self._listener_poll = select.poll()
        self._path = self._directory / f"{os.getpid()}-{secrets.token_hex(4)}{SOCKET_SUFFIX}"
        if len(os.fsencode(self._path)) > _SUN_PATH_MAX:
            raise can.CanInitializationError(
                f"local bus directory {self._directory} is too long for a socket address"
            )
        try:
            self._listener = self._join()
        except OSError as exc:
            self._close_all()
            raise can.CanInitializationError(
                f"cannot join the local bus in {self._directory}: {exc}"
            ) from exc
        super().__init__(channel, can_filters, **kwargs)

    # --- joining ------------------------------------------------------------------------

    def _join(self) -> socket.socket:
        """Bind this node's listener and connect to every node already there, under the
        directory's join lock (so two nodes joining together connect once, not twice)."""
        lock = os.open(self._directory / _JOIN_LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX)
            listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET | socket.SOCK_CLOEXEC)
            listener.bind(os.fspath(self._path))
            os.chmod(self._path, 0o600)
            listener.listen(_LISTEN_BACKLOG)
            listener.setblocking(False)
            self._epoll.register(listener.fileno(), select.EPOLLIN)
            self._listener_poll.register(listener.fileno(), select.POLLIN)
            for entry in os.scandir(self._directory):
                if entry.name.endswith(SOCKET_SUFFIX) and entry.path != os.fspath(self._path):
                    self._connect(Path(entry.path))
            return listener
        finally:
            os.close(lock)

    def _connect(self, path: Path) -> None:
        # non-blocking: a node whose accept queue is full is skipped, not waited for
        sock = socket.socket(
            socket.AF_UNIX, socket.SOCK_SEQPACKET | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
        )
        try:
            sock.connect(os.fspath(path))
        except ConnectionRefusedError:
            sock.close()
            with contextlib.suppress(FileNotFoundError):
                path.unlink()  # left by a node that was killed: nobody listens there
            return
        except OSError as exc:
            sock.close()
            if exc.errno not in (errno.ENOENT, errno.EAGAIN):
                raise
            return
        self._add_peer(sock, f"listener {path.name}")

    def _add_peer(self, sock: socket.socket, what: str) -> None:
        uid = _peer_uid(sock)
        if uid != os.geteuid():
            self.refused += 1
            _log.warning("local bus %s: refused %s of uid %d", self._directory, what, uid)
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SEND_BUFFER)
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)  # the sender's kernel stamps each frame
        with self._peers_lock:
            self._peers[sock.fileno()] = sock
            self._epoll.register(sock.fileno(), select.EPOLLIN)

    def _accept_pending(self) -> None:
        # a poll of the listener alone costs a few times less than a refused accept()
        if self._listener_poll.poll(0):
            self._accept_all()

    def _accept_all(self) -> None:
        with self._peers_lock:
            while True:
                try:
                    sock, _ = self._listener.accept()
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    return  # the listener was closed by shutdown() in another thread
                self._add_peer(sock, "connection")

    def _drop_peer(self, fd: int) -> None:
        with self._peers_lock:
            sock = self._peers.pop(fd, None)
            if sock is not None:
                self._epoll.unregister(fd)
                sock.close()

    # --- frames ---------------------------------------------------------------------------

    @property
    def spin_us(self) -> float:
        """How long a receive polls before it blocks (us; 0: it blocks at once)."""
        return self._spin_s * 1e6

    @property
    def peer_count(self) -> int:
        """Nodes this one sends to now."""
        self._accept_pending()
        return len(self._peers)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every other node; never blocks (``timeout`` is not needed)."""
        packet = encode_frame(msg)
        with self._peers_lock:
            self._accept_pending()
            peers = list(self._peers.items())
        for fd, sock in peers:
            try:
                sock.send(packet, _SEND_FLAGS)
            except BlockingIOError:
                self.dropped += 1
            except OSError:
                self._drop_peer(fd)  # that node closed or died
        if self._receive_own:
            echo = decode_frame(packet)
            echo.is_rx = False
            self._own.append(echo)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Next frame, or None after ``timeout`` seconds (python-can's contract).

        Without filters it reads the socket directly: python-can's generic loop and its
        debug log cost more than the read itself.
        """
        if self.filters is not None:
            return super().recv(timeout)
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._batch_s:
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
        """``batch_ms``: every frame waiting on every connection is read at once and handed out
        in the order the kernel queued them (their timestamps: a log stays in bus order across
        its senders); with none waiting, a sleep of ``batch_ms`` (or to the deadline)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._own:
                return self._own.popleft()
            if self._batch:
                return self._batch.popleft()
            events = self._epoll.poll(0)
            if events:
                self._batch.extend(self._read_all([fd for fd, _ in events]))
                continue
            if deadline is not None and time.monotonic() >= deadline:
                return None
            self._sleep_for_batch(deadline)

    def _read_all(self, fds: list[int]) -> list[can.Message]:
        """Every frame waiting on the sockets ``fds`` (new nodes accepted), oldest first."""
        frames = []
        for fd in fds:
            if fd == self._listener.fileno():
                self._accept_all()
                continue
            sock = self._peers.get(fd)
            for _ in range(_BATCH_MAX_FRAMES if sock is not None else 0):
                msg = self._receive_from(fd, sock)
                if msg is None:
                    break
                frames.append(msg)
        frames.sort(key=lambda msg: msg.timestamp)  # stable: one sender's frames keep their order
        return frames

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
            fd = self._ready[-1]
            if fd == self._listener.fileno():
                self._ready.pop()
                self._accept_all()
                continue
            sock = self._peers.get(fd)
            if sock is None:
                self._ready.pop()
                continue
            # one frame per readiness: the level-triggered poll reports a socket again while
            # frames wait, which costs less than a refused recv() once it is empty
            self._ready.pop()
            msg = self._receive_from(fd, sock)
            if msg is not None:
                return msg
        return None

    def _receive_from(self, fd: int, sock: socket.socket) -> can.Message | None:
        """The next frame waiting on ``sock``, stamped with its send time; None when none waits,
        or when that node has gone (its connection is then dropped)."""
        try:
            packet, ancillary, _flags, _address = sock.recvmsg(_MAX_PACKET, _ANCILLARY)
        except BlockingIOError:
            return None
        except OSError:
            packet, ancillary = b"", []
        if len(packet) < _HEADER.size:
            self._drop_peer(fd)  # end of file: that node has gone
            return None
        # no channel on the frame: a log then names the bus by its own channel, not by
        # the run directory's path (which may hold blanks, and means nothing later)
        return decode_frame(packet, timestamp=_kernel_timestamp(ancillary))

    def fileno(self) -> int:
        """A descriptor that is readable when a frame (or a new node) is waiting."""
        return self._epoll.fileno()

    def shutdown(self) -> None:
        """Leave the bus: close every connection and remove this node's socket."""
        if self._is_shutdown:
            return
        self._close_all()
        super().shutdown()

    def _close_all(self) -> None:
        for fd in list(self._peers):
            self._drop_peer(fd)
        listener = getattr(self, "_listener", None)
        if listener is not None:
            listener.close()
        with contextlib.suppress(FileNotFoundError):
            self._path.unlink()
        self._epoll.close()
