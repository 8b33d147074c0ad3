"""python-can-remote hub: one virtual CAN bus shared over WebSocket on the loopback.

Without SocketCAN, two processes share a bus through this hub. It runs in its own OS
process so that neither the controller nor the plant pays for it with its GIL::

    python -m bus.hub --port 0        # prints the bound port on stdout, serves until
                                      # SIGTERM or SIGINT, then exits with status 0

or, from Python, ``with Hub() as hub: open_bus(hub.spec)``.
Clients connect with ``open_bus("remote:ws://127.0.0.1:PORT")``. Every client gets its
own python-can virtual bus on the hub's channel, so frames sent by one client reach all
the others (not the sender itself, unless it asks with ``receive_own_messages=True``).
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import logging
import os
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

from can_remote import RemoteServer

from bus.errors import BusSpecError, BusUnavailableError

__all__ = ["DEFAULT_HUB_CHANNEL", "DEFAULT_HUB_HOST", "Hub", "main", "serve"]

DEFAULT_HUB_HOST: Final = "127.0.0.1"
DEFAULT_HUB_CHANNEL: Final = "rtforce"
HUB_START_TIMEOUT_S: Final = 15.0
HUB_STOP_TIMEOUT_S: Final = 5.0
_POLL_S: Final = 0.2

_log = logging.getLogger(__name__)


def _require_loopback(host: str) -> None:
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise BusSpecError(f"the hub serves loopback addresses only (127.0.0.0/8, ::1), not {host!r}")


def serve(
    host: str = DEFAULT_HUB_HOST,
    port: int = 0,
    channel: str = DEFAULT_HUB_CHANNEL,
    *,
    stop: threading.Event,
    on_ready: Callable[[int], None] | None = None,
) -> None:
    """Serve a virtual bus on ``host:port`` until ``stop`` is set.

    ``on_ready``, when callable, receives the bound port once clients can connect.
    """
    _require_loopback(host)
    server = RemoteServer(host, port, interface="virtual", channel=channel)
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


def _announce_port(port: int) -> None:
    print(port, flush=True)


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
    try:
        serve(args.host, args.port, args.channel, stop=stop, on_ready=_announce_port)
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

    @property
    def port(self) -> int:
        if self._port is None:
            raise BusUnavailableError("the hub is not running (call start() or use 'with')")
        return self._port

    @property
    def url(self) -> str:
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"ws://{host}:{self.port}/"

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
            stdin=subprocess.DEVNULL,
            text=True,
            env=self._child_env(),
            # its own session: a terminal's Ctrl-C reaches the owner, which stops the hub last,
            # after the nodes have sent their safe-state frames through it
            start_new_session=True,
            preexec_fn=self._preexec if self._fifo_priority else None,
        )
        try:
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
                    return int(line.strip())
                except ValueError as exc:
                    raise BusUnavailableError(f"hub printed {line.strip()!r}, not a port") from exc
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

    def __repr__(self) -> str:
        where = self.url if self._port is not None else "not running"
        return f"Hub({where}, pid={self.pid})"


if __name__ == "__main__":
    sys.exit(main())
