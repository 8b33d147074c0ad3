"""Transport factory: one spec string -> one python-can bus.

The control loop receives a :class:`can.BusABC` and never learns which bus it is.

Spec strings (``INTERFACE:CHANNEL``)::

    socketcan:vcan0             SocketCAN (vcan0, can0, ...)
    local:/RUN/DIR  local:NAME  the private local bus (bus.local): Unix-domain sockets in a
                                0700 run directory, peers of another uid refused
    remote:ws://127.0.0.1:PORT/TOKEN
                                python-can-remote hub (see bus.hub); loopback hosts only
    virtual:NAME                python-can's in-process virtual bus
    auto                        socketcan:vcan0 when /sys/class/net/vcan0 exists; else a
                                private local bus, which resolve_auto() creates for a run
    INTERFACE:CHANNEL           any other python-can interface, except udp_multicast
"""

from __future__ import annotations

import base64
import ipaddress
import os
import re
import time
from dataclasses import dataclass
from http.client import HTTPConnection, HTTPException, HTTPSConnection
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final
from urllib.parse import urlsplit

import can
from can_remote.client import DEFAULT_SSL_CONTEXT, RemoteBus, RemoteClientProtocol
from can_remote.protocol import RemoteError, RemoteProtocolBase
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

from bus.errors import BusSpecError, BusUnavailableError

if TYPE_CHECKING:
    from bus.local import PrivateBus

__all__ = [
    "AUTO",
    "DEFAULT_CONNECT_TIMEOUT_S",
    "LISTENER_BATCH_MS",
    "LISTENER_RCVBUF_BYTES",
    "LOCAL",
    "BusSpec",
    "enlarge_receive_buffer",
    "log_channel_name",
    "open_bus",
    "open_listener",
    "parse_bus_spec",
    "resolve_auto",
    "valid_interfaces",
    "vcan_available",
]

AUTO: Final = "auto"
LOCAL: Final = "local"
#: The name python-can knows the local bus by (entry point ``can.interface``).
LOCAL_ENTRY_POINT: Final = "rtforce_local"
DEFAULT_VCAN: Final = "vcan0"
#: Bound on the WebSocket handshake and the hub's bus response.
DEFAULT_CONNECT_TIMEOUT_S: Final = 2.0
#: Bound on the close handshake when a remote bus shuts down.
REMOTE_CLOSE_TIMEOUT_S: Final = 1.0

_SYS_CLASS_NET: Final = Path("/sys/class/net")
_NETDEV_NAME: Final = re.compile(r"[A-Za-z0-9_.\-]{1,15}")
_WEBSOCKET_PROTOCOLS: Final = ["can.binary+json.v1", "can.json.v1"]

_REFUSED_INTERFACES: Final = {
    "udp_multicast": (
        "the udp_multicast interface is refused: it sends every frame as IP multicast, "
        "which leaves this machine. For two processes use the private local bus "
        "(bus.local.PrivateBus, spec local:/RUN/DIR) or socketcan:vcan0"
    ),
}

_EXAMPLES: Final = "virtual:rtforce, socketcan:vcan0, local:/run/user/1000/rtforce-bus-x"


@dataclass(frozen=True, slots=True)
class BusSpec:
    """A validated bus spec: python-can interface name and channel."""

    interface: str
    channel: str

    def __str__(self) -> str:
        return AUTO if self.interface == AUTO else f"{self.interface}:{self.channel}"


def valid_interfaces() -> list[str]:
    """Interface names a spec may use (python-can's, less the refused ones, plus auto)."""
    return [*sorted(set(can.VALID_INTERFACES) - set(_REFUSED_INTERFACES) | {LOCAL}), AUTO]


def vcan_available(name: str = DEFAULT_VCAN) -> bool:
    """True when the network interface ``name`` (e.g. vcan0) exists on this machine."""
    return (_SYS_CLASS_NET / name).exists()


def parse_bus_spec(spec: str) -> BusSpec:
    """Validate ``spec``; raises :class:`BusSpecError` saying what is wrong."""
    if not isinstance(spec, str):
        raise BusSpecError(f"a bus spec is a string like {_EXAMPLES}; got {spec!r}")
    text = spec.strip()
    if text.lower() == AUTO:
        return BusSpec(AUTO, "")
    interface, separator, channel = text.partition(":")
    interface = interface.strip().lower()
    channel = channel.strip()
    if not separator or not interface or not channel:
        raise BusSpecError(f"bus spec {spec!r} is not INTERFACE:CHANNEL (e.g. {_EXAMPLES})")
    if interface in _REFUSED_INTERFACES:
        raise BusSpecError(_REFUSED_INTERFACES[interface])
    if interface in (LOCAL, LOCAL_ENTRY_POINT):
        return BusSpec(LOCAL, _local_channel(channel, spec))
    if interface not in can.VALID_INTERFACES:
        raise BusSpecError(
            f"unknown interface {interface!r} in bus spec {spec!r}; valid: {', '.join(valid_interfaces())}"
        )
    if interface == "remote":
        channel = _normalize_remote_url(channel, spec)
    elif interface == "socketcan" and not _NETDEV_NAME.fullmatch(channel):
        raise BusSpecError(f"bus spec {spec!r}: {channel!r} is not a network interface name")
    return BusSpec(interface, channel)


_LOCAL_NAME: Final = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


def _local_channel(channel: str, spec: str) -> str:
    if os.path.isabs(channel) or _LOCAL_NAME.fullmatch(channel):
        return channel
    raise BusSpecError(
        f"bus spec {spec!r}: a local bus channel is an absolute run directory or a NAME "
        "of letters, digits and '._-'"
    )


def log_channel_name(spec: str | BusSpec) -> str:
    """The channel name a bus log writes for frames of ``spec``: the SocketCAN interface,
    else ``can0`` (a run directory or a hub URL, which may hold its token, is not logged)."""
    bus_spec = spec if isinstance(spec, BusSpec) else parse_bus_spec(spec)
    return bus_spec.channel if bus_spec.interface == "socketcan" else "can0"


def _is_loopback(host: str) -> bool:
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _normalize_remote_url(channel: str, spec: str) -> str:
    url = channel if "://" in channel else f"ws://{channel}"
    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss"):
        raise BusSpecError(f"bus spec {spec!r}: the remote URL must start with ws:// or wss://")
    try:
        port = parts.port
    except ValueError as exc:
        raise BusSpecError(f"bus spec {spec!r}: bad port in {url!r}") from exc
    host = parts.hostname or ""
    if port is None:
        raise BusSpecError(f"bus spec {spec!r}: the remote URL needs a port (ws://127.0.0.1:PORT)")
    if not _is_loopback(host):
        raise BusSpecError(
            f"bus spec {spec!r}: remote host {host or '(none)'!r} is not a loopback address; "
            "the hub serves 127.0.0.0/8 or ::1 only"
        )
    netloc = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    return f"{parts.scheme}://{netloc}{parts.path or '/'}"


def open_bus(spec: str | BusSpec, **kwargs: Any) -> can.BusABC:
    """Open the bus named by ``spec``; extra keyword arguments go to python-can.

    For ``remote:`` buses, ``connect_timeout`` (seconds) bounds the connection. SocketCAN buses
    open with ``fd=True`` unless told otherwise: CAN FD frames (bus.secoc) pass, classic ones too.
    Raises :class:`BusSpecError` for a bad spec (also one the interface's constructor refuses,
    e.g. ``socketcand:HOST`` without its port), :class:`BusUnavailableError` when the bus
    cannot be opened or reached.
    """
    bus_spec = spec if isinstance(spec, BusSpec) else parse_bus_spec(spec)
    if bus_spec.interface == AUTO:
        bus_spec = _auto_spec_without_hub()
    if bus_spec.interface == "remote":
        return open_remote_bus(bus_spec.channel, **kwargs)
    try:
        if bus_spec.interface == LOCAL:
            from bus.local import LocalBus

            return LocalBus(bus_spec.channel, **kwargs)
        if bus_spec.interface == "socketcan":
            kwargs.setdefault("fd", True)  # CAN FD frames (SecOC) too; classic frames as before
        return can.Bus(interface=bus_spec.interface, channel=bus_spec.channel, **kwargs)
    except (can.CanError, OSError, ImportError) as exc:
        raise BusUnavailableError(f"cannot open {bus_spec}: {exc}{_hint(bus_spec)}") from exc
    except (TypeError, ValueError) as exc:  # an interface that needs more than INTERFACE:CHANNEL
        raise BusSpecError(
            f"cannot open {bus_spec}: the {bus_spec.interface} interface refuses it: {exc}"
        ) from exc


#: How long a node in lockstep polls the local bus for its answer before it blocks (bus.local's
#: ``spin_us``): the answer is the other node's work away (some tens of us), and a wake-up from a
#: block added 30-40 us to each of the cycle's two hops on this 2-core VM (docs/local-bus.md).
LOCKSTEP_SPIN_US: Final = 200.0


def open_loop_bus(spec: str | BusSpec, mode: str) -> can.BusABC:
    """:func:`open_bus` for one of the loop's two nodes (the controller, the plant emulator) in
    ``mode`` (realtime or lockstep). In lockstep the two take turns, so on the local bus a
    receive polls for up to :data:`LOCKSTEP_SPIN_US` before it blocks, where this process may
    run on more than one CPU (on one, the poll would only delay the node it waits for); in real
    time a node blocks at once (its loop spins before its deadlines instead: ``[runtime]
    spin_us``)."""
    bus_spec = spec if isinstance(spec, BusSpec) else parse_bus_spec(spec)  # auto is never local
    if mode == "lockstep" and bus_spec.interface == LOCAL and len(os.sched_getaffinity(0)) > 1:
        return open_bus(bus_spec, spin_us=LOCKSTEP_SPIN_US)
    return open_bus(bus_spec)


#: How long a listening node on the local bus lets frames gather before it reads them.
LISTENER_BATCH_MS: Final = 20.0
#: A SocketCAN listener's receive buffer: a CAN frame takes ~1 kB of it in the kernel, so the
#: default (rmem_default, ~200 kB) holds ~0.1 s of a 1 kHz loop's traffic, and a logger that
#: lost the CPU for longer lost frames (seen on an emulated CPU); 4 MiB holds seconds of it.
LISTENER_RCVBUF_BYTES: Final = 4 * 1024 * 1024


def open_listener(spec: str | BusSpec, **kwargs: Any) -> can.BusABC:
    """:func:`open_bus` for a node that only listens (a bus logger, a monitor). On the local bus
    it is a listen-only node (``listen_only``: the others write their frames to it over one
    stream each, read many frames to a system call; it cannot send) and reads in batches
    (``batch_ms``, :data:`LISTENER_BATCH_MS`) instead of being woken by each frame: on two CPUs
    those wake-ups preempted the loop's nodes twice a cycle (a lockstep cycle took 150 us
    instead of 45). The frames keep their send times."""
    bus_spec = spec if isinstance(spec, BusSpec) else parse_bus_spec(spec)
    if bus_spec.interface == LOCAL:
        kwargs.setdefault("batch_ms", LISTENER_BATCH_MS)
        kwargs.setdefault("listen_only", True)
    bus = open_bus(bus_spec, **kwargs)
    if bus_spec.interface == "socketcan":
        enlarge_receive_buffer(bus, LISTENER_RCVBUF_BYTES)
    return bus


def enlarge_receive_buffer(bus: can.BusABC, size: int) -> int:
    """Ask for a receive buffer of ``size`` bytes on a socket bus (SO_RCVBUFFORCE where permitted,
    else SO_RCVBUF, which the kernel caps at net.core.rmem_max); the size granted, 0 if none."""
    import socket

    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return 0
    for option in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if option is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
            break
        except OSError:  # EPERM: no CAP_NET_ADMIN for the forced size
            continue
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def _hint(bus_spec: BusSpec) -> str:
    if bus_spec.interface == "socketcan" and not vcan_available(bus_spec.channel):
        return (
            f" (no interface {bus_spec.channel} here; create one with "
            f"'ip link add dev {bus_spec.channel} type vcan && ip link set up {bus_spec.channel}'"
            " or use a python-can-remote hub)"
        )
    return ""


def _auto_spec_without_hub() -> BusSpec:
    if vcan_available():
        return BusSpec("socketcan", DEFAULT_VCAN)
    raise BusUnavailableError(
        f"bus spec 'auto': no {DEFAULT_VCAN} on this machine, and the private local bus "
        "needs a run directory shared by every process: call bus.transport.resolve_auto() "
        "once and give its spec to each process"
    )


def resolve_auto() -> tuple[str, PrivateBus | None]:
    """Spec for the ``auto`` transport: ``socketcan:vcan0`` when it exists, else a
    private local bus in a fresh 0700 run directory.

    Returns ``(spec, private)``: ``private`` is None for SocketCAN, else a started
    :class:`bus.local.PrivateBus` that the caller owns and must stop (it is a context
    manager), which removes the run directory.
    """
    if vcan_available():
        return f"socketcan:{DEFAULT_VCAN}", None
    from bus.local import PrivateBus

    private = PrivateBus().start()
    return private.spec, private


def open_remote_bus(
    url: str, *, connect_timeout: float = DEFAULT_CONNECT_TIMEOUT_S, **config: Any
) -> can.BusABC:
    """Connect to a python-can-remote hub at ``url``, bounded by ``connect_timeout``."""
    spec = parse_bus_spec(f"remote:{url}")
    try:
        return BoundedRemoteBus(spec.channel, connect_timeout=connect_timeout, **config)
    except (OSError, HTTPException, RemoteError, WebsocketClosed, _HandshakeError) as exc:
        raise BusUnavailableError(
            f"cannot connect to the python-can-remote hub at {spec.channel} "
            f"(timeout {connect_timeout:g} s): {exc or type(exc).__name__}; "
            "is bus.hub running on that port?"
        ) from exc


class _HandshakeError(Exception):
    """The peer did not answer the WebSocket upgrade as a python-can-remote hub does."""


class _TimedWebSocket(WebSocket):
    """can_remote's client WebSocket with a bounded opening handshake."""

    def __init__(self, url: str, connect_timeout: float) -> None:
        self._connect_timeout = connect_timeout
        super().__init__(url, _WEBSOCKET_PROTOCOLS, ssl_context=DEFAULT_SSL_CONTEXT)

    def connect(self, protocols, headers=None, ssl_context=None):  # type: ignore[no-untyped-def]
        parts = urlsplit(self.url)
        if parts.scheme == "wss":
            conn: HTTPConnection = HTTPSConnection(
                parts.netloc, timeout=self._connect_timeout, context=ssl_context
            )
            self._ssl = True
        else:
            conn = HTTPConnection(parts.netloc, timeout=self._connect_timeout)
        try:
            self.protocol = _upgrade(conn, parts.path or "/", protocols, headers)
        except BaseException:
            conn.close()
            raise
        self.socket = conn.sock


def _upgrade(conn: HTTPConnection, path: str, protocols: list[str], headers: dict[str, str] | None) -> str:
    """Send the WebSocket upgrade request; return the protocol the hub picked."""
    key = base64.b64encode(os.urandom(16)).decode()
    request_headers = {
        "User-Agent": f"python-can/{can.__version__} rtforce",
        "Upgrade": "WebSocket",
        "Connection": "Upgrade",
        "Sec-WebSocket-Key": key,
        "Sec-WebSocket-Version": "13",
        "Sec-WebSocket-Protocol": ",".join(protocols),
        **(headers or {}),
    }
    conn.request("GET", path, headers=request_headers)
    response = conn.getresponse()
    if response.status != 101:
        raise _HandshakeError(f"HTTP status {response.status} instead of 101")
    if response.getheader("Sec-WebSocket-Accept") != get_accept_key(key):
        raise _HandshakeError("bad Sec-WebSocket-Accept")
    protocol = response.getheader("Sec-WebSocket-Protocol")
    if protocol not in protocols:
        raise _HandshakeError(f"unsupported protocol {protocol!r}")
    return protocol


class _TimedClientProtocol(RemoteClientProtocol):
    """can_remote's client protocol, waiting ``timeout`` for the hub's bus response."""

    def __init__(self, config: dict[str, Any], websocket: WebSocket, timeout: float) -> None:
        RemoteProtocolBase.__init__(self, websocket)
        self.send_bus_request(config)
        event = self.recv(timeout)
        if not isinstance(event, dict) or event.get("type") != "bus_response":
            raise _HandshakeError("no bus response from the hub")
        self.channel_info = f"{event['payload']['channel_info']} on {websocket.url}"


class BoundedRemoteBus(RemoteBus):
    """python-can-remote client bus whose connect, send, recv and shutdown cannot hang.

    Failures of the connection surface as :class:`can.CanOperationError`, as for any
    python-can bus.
    """

    def __init__(
        self, channel: str, *, connect_timeout: float = DEFAULT_CONNECT_TIMEOUT_S, **config: Any
    ) -> None:
        websocket = _TimedWebSocket(channel, connect_timeout)
        try:
            protocol = _TimedClientProtocol(config, websocket, connect_timeout)
        except BaseException:
            websocket.socket.close()
            raise
        websocket.socket.settimeout(None)
        self.remote_protocol = protocol
        self.socket = websocket.socket
        self.channel_info = protocol.channel_info
        self.channel = channel
        can.BusABC.__init__(self, channel)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Next CAN frame from the hub, or None after ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        left = timeout
        while True:
            try:
                event = self.remote_protocol.recv(left)
            except (WebsocketClosed, OSError, ValueError) as exc:
                raise can.CanOperationError(f"connection to hub {self.channel} lost: {exc}") from exc
            if isinstance(event, can.Message):
                return event
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            super().send(msg, timeout)
        except (WebsocketClosed, OSError) as exc:
            raise can.CanOperationError(f"connection to hub {self.channel} lost: {exc}") from exc

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        try:
            self.remote_protocol.close()
            self._drain_until_closed(REMOTE_CLOSE_TIMEOUT_S)
        except (OSError, WebsocketClosed):
            pass
        finally:
            self.socket.close()
            can.BusABC.shutdown(self)

    def _drain_until_closed(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                self.remote_protocol.recv(left)
            except RemoteError:
                continue
            except (WebsocketClosed, OSError, ValueError):
                return
