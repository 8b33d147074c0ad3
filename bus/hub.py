"""python-can-remote hub: one virtual CAN bus shared over WebSocket on the loopback.

An opt-in alternative to the private local bus (bus.local), for tools that speak
python-can-remote. It runs in its own OS process so that neither the controller nor the
plant pays for it with its GIL::

    python -m bus.hub --port 0        # prints ws://127.0.0.1:PORT/TOKEN on stdout, serves
                                      # until SIGTERM or SIGINT, then exits with status 0

or, from Python, ``with Hub() as hub: open_bus(hub.spec)``.
Clients connect with ``open_bus("remote:ws://127.0.0.1:PORT/TOKEN")``. Every client gets
its own python-can virtual bus on the hub's channel, so frames sent by one client reach
all the others (not the sender itself, unless it asks with ``receive_own_messages=True``).

Unlike python-can-remote's own server, the hub serves no file (its trace page let any
path be read), refuses a WebSocket whose ``Origin`` is not the hub's own (a web page in a
browser), and refuses a client whose URL path is not the run's token. The token keeps out
what cannot read the process table; a process of the same machine that can read the
nodes' command lines can read it too: the private local bus, which checks the peer's
uid, is the one to use against other local users.
"""

from __future__ import annotations

import argparse
import contextlib
import hmac
import ipaddress
import logging
import os
import re
import secrets
import select
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from types import FrameType, TracebackType
from typing import Final, Self
from urllib.parse import urlsplit

from can_remote import RemoteServer
from can_remote.server import ClientRequestHandler

from bus.errors import BusSpecError, BusUnavailableError

__all__ = ["DEFAULT_HUB_CHANNEL", "DEFAULT_HUB_HOST", "Hub", "main", "new_token", "serve"]

DEFAULT_HUB_HOST: Final = "127.0.0.1"
DEFAULT_HUB_CHANNEL: Final = "rtforce"
HUB_START_TIMEOUT_S: Final = 15.0
HUB_STOP_TIMEOUT_S: Final = 5.0
_POLL_S: Final = 0.2
_TOKEN: Final = re.compile(r"[A-Za-z0-9_\-]{16,128}")
_LOOPBACK_NAMES: Final = frozenset({"localhost", "127.0.0.1", "::1"})

_log = logging.getLogger(__name__)


def _require_loopback(host: str) -> None:
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise BusSpecError(f"the hub serves loopback addresses only (127.0.0.0/8, ::1), not {host!r}")


def new_token() -> str:
    """A fresh per-run hub token (URL-safe, 192 bits)."""
    return secrets.token_urlsafe(24)


class _GuardedHandler(ClientRequestHandler):
    """python-can-remote's client handler that serves no file and lets a WebSocket in
    only with the run's token as its path and no foreign Origin."""

    server: _GuardedServer

    def do_GET(self) -> None:
        if self.headers.get("Upgrade", "").lower() != "websocket":
            self.send_error(404, "this hub serves no files")
            return
        refusal = self._refusal()
        if refusal is not None:
            _log.warning("refused a client from %s: %s", self.address_string(), refusal)
            self.send_error(403, refusal)
            return
        self.start_websocket()

    def _refusal(self) -> str | None:
        origin = self.headers.get("Origin")
        if origin is not None and not self.server.is_own_origin(origin):
            return f"origin {origin!r} is not this hub's"
        token = urlsplit(self.path).path.strip("/")
        if not hmac.compare_digest(token.encode(), self.server.token.encode()):
            return "no valid token in the URL path"
        return None


class _GuardedServer(RemoteServer):
    """python-can-remote's server with :class:`_GuardedHandler` and a token."""

    def __init__(self, host: str, port: int, token: str, **config: object) -> None:
        super().__init__(host, port, **config)
        self.RequestHandlerClass = _GuardedHandler
        self.token = token

    def is_own_origin(self, origin: str) -> bool:
        """True for an Origin naming this hub itself (a loopback name and its port)."""
        parts = urlsplit(origin)
        try:
            port = parts.port
        except ValueError:
            return False
        names = _LOOPBACK_NAMES | {self.server_address[0]}
        return parts.scheme in ("http", "https") and parts.hostname in names and port == self.server_port


def serve(
    host: str = DEFAULT_HUB_HOST,
    port: int = 0,
    channel: str = DEFAULT_HUB_CHANNEL,
    *,
    token: str,
    stop: threading.Event,
    on_ready: Callable[[int], None] | None = None,
) -> None:
    """Serve a virtual bus on ``host:port`` to clients that give ``token``, until
    ``stop`` is set.

    ``on_ready``, when callable, receives the bound port once clients can connect.
    """
    _require_loopback(host)
    if not _TOKEN.fullmatch(token):
        raise BusSpecError("a hub token is 16 to 128 characters of letters, digits, '_' and '-'")
    server = _GuardedServer(host, port, token, interface="virtual", channel=channel)
    server.handle_error = _client_gone  # a killed client: one line, not socketserver's traceback
    thread = threading.Thread(target=server.serve_forever, args=(_POLL_S,), daemon=True)
    thread.start()
    try:
        if on_ready is not None:
            on_ready(server.server_port)
        while not stop.wait(_POLL_S):
            pass
    finally:
        server.shutdown()
        server.server_close()
        thread.join(HUB_STOP_TIMEOUT_S)


def _url(host: str, port: int, token: str) -> str:
    netloc = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    return f"ws://{netloc}/{token}"


def _client_gone(_request: object, client_address: tuple) -> None:
    error = sys.exc_info()[1]
    _log.warning("client %s went away: %s: %s", client_address, type(error).__name__, error)


def _client_thread_hook(args: threading.ExceptHookArgs) -> None:
    """A client that vanished (killed, connection reset) ends its can_remote server thread
    with an error: one warning line, not a traceback; anything else goes to the default hook."""
    frames = traceback.extract_tb(args.exc_traceback) if args.exc_traceback is not None else []
    if any("can_remote" in frame.filename for frame in frames):
        name = args.thread.name if args.thread is not None else "?"
        _log.warning("client connection lost (%s): %s: %s", name, args.exc_type.__name__, args.exc_value)
        return
    threading.__excepthook__(args)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point of ``python -m bus.hub``."""
    parser = argparse.ArgumentParser(prog="python -m bus.hub", description=__doc__.split("\n")[0])
    parser.add_argument("--host", default=DEFAULT_HUB_HOST, help="loopback address to bind")
    parser.add_argument("--port", type=int, default=0, help="TCP port, 0 picks a free one")
    parser.add_argument("--channel", default=DEFAULT_HUB_CHANNEL, help="virtual bus channel")
    parser.add_argument("--exit-with-parent", action="store_true", help="stop when the parent process ends")
    parser.add_argument(
        "--token-stdin",
        action="store_true",
        help="read the clients' token from the first line of stdin (else a fresh one is made)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log connections")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s bus.hub %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    stop = threading.Event()
    threading.excepthook = _client_thread_hook

    def request_stop(signum: int, _frame: FrameType | None) -> None:
        _log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    if args.exit_with_parent:
        _watch_parent(stop)
    token = sys.stdin.readline().strip() if args.token_stdin else new_token()

    def announce(port: int) -> None:
        print(_url(args.host, port, token), flush=True)

    try:
        serve(args.host, args.port, args.channel, token=token, stop=stop, on_ready=announce)
    except (BusSpecError, OSError) as exc:
        print(f"bus.hub: {exc}", file=sys.stderr)
        return 2
    return 0


def _watch_parent(stop: threading.Event) -> None:
    parent = os.getppid()

    def watch() -> None:
        while not stop.wait(_POLL_S):
            if os.getppid() != parent:
                _log.warning("parent process %d ended: stopping", parent)
                stop.set()

    threading.Thread(target=watch, name="hub-parent-watch", daemon=True).start()


class Hub:
    """Runs ``python -m bus.hub`` in a child process for the lifetime of a ``with`` block.

    >>> with Hub() as hub:                      # doctest: +SKIP
    ...     bus = open_bus(hub.spec)
    """

    def __init__(
        self,
        *,
        host: str = DEFAULT_HUB_HOST,
        port: int = 0,
        channel: str = DEFAULT_HUB_CHANNEL,
        start_timeout: float = HUB_START_TIMEOUT_S,
        fifo_priority: int | None = None,
    ) -> None:
        _require_loopback(host)
        self._fifo_priority = fifo_priority
        self._host = host
        self._requested_port = port
        self._channel = channel
        self._start_timeout = start_timeout
        self._process: subprocess.Popen[str] | None = None
        self._port: int | None = None
        self._token = new_token()

    @property
    def port(self) -> int:
        if self._port is None:
            raise BusUnavailableError("the hub is not running (call start() or use 'with')")
        return self._port

    @property
    def url(self) -> str:
        """Where clients connect, the run's token as the path."""
        return _url(self._host, self.port, self._token)

    @property
    def spec(self) -> str:
        """Bus spec for :func:`bus.transport.open_bus`."""
        return f"remote:{self.url}"

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def start(self) -> Self:
        """Start the hub process and wait until it listens; returns self."""
        if self.running:
            return self
        self._process = subprocess.Popen(
            self._command(),
            stdout=subprocess.PIPE,
            stdin=subprocess.PIPE,  # the token: a command line is readable by every local user
            text=True,
            env=self._child_env(),
            # its own session: a terminal's Ctrl-C reaches the owner, which stops the hub last,
            # after the nodes have sent their safe-state frames through it
            start_new_session=True,
            preexec_fn=self._preexec if self._fifo_priority else None,
        )
        try:
            assert self._process.stdin is not None
            self._process.stdin.write(self._token + "\n")
            self._process.stdin.close()
            self._port = self._read_port(self._process)
        except BaseException:
            self.stop()
            raise
        return self

    def _command(self) -> list[str]:
        return [
            sys.executable, "-m", "bus.hub",
            "--host", self._host,
            "--port", str(self._requested_port),
            "--channel", self._channel,
            "--exit-with-parent",
            "--token-stdin",
        ]  # fmt: skip

    def _preexec(self) -> None:
        """In the child, before exec: SCHED_FIFO for the hub and every thread it starts, if allowed."""
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._fifo_priority))

    @staticmethod
    def _child_env() -> dict[str, str]:
        """Environment in which the child imports this very ``bus`` package."""
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
        return env

    def _read_port(self, process: subprocess.Popen[str]) -> int:
        assert process.stdout is not None
        deadline = time.monotonic() + self._start_timeout
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([process.stdout], [], [], min(left, _POLL_S))
            if ready:
                line = process.stdout.readline()
                if not line:
                    break
                try:
                    port = urlsplit(line.strip()).port
                except ValueError:
                    port = None
                if port is None:
                    raise BusUnavailableError(f"hub printed {line.strip()!r}, not its URL")
                return port
            if process.poll() is not None:
                break
        code = process.poll()
        state = f"exited with status {code}" if code is not None else "did not report a port"
        raise BusUnavailableError(
            f"the python-can-remote hub {state} within {self._start_timeout:g} s "
            f"(command: {' '.join(self._command())})"
        )

    def stop(self, timeout: float = HUB_STOP_TIMEOUT_S) -> int | None:
        """Stop the hub (SIGTERM, then SIGKILL after ``timeout``); returns its exit status."""
        process = self._process
        if process is None:
            return None
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if process.stdout is not None:
            with contextlib.suppress(OSError):
                process.stdout.close()
        self._port = None
        return process.returncode

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()

    def __repr__(self) -> str:  # without the token
        where = f"{self._host}:{self._port}" if self._port is not None else "not running"
        return f"Hub({where}, pid={self.pid})"


if __name__ == "__main__":
    sys.exit(main())
