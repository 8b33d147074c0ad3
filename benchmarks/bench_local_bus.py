"""Local bus designs compared in one run: lockstep round trips/s and one-way latency.

Three processes per design, as in ``rtforce hil``: a controller that sends, a plant that
answers every frame, and a logger that only listens. Designs:

* ``mesh``: bus.local.LocalBus, brokerless (every node connected to every other one);
* ``broker``: the same sockets through a relay process of our own (epoll, in Python);
* ``zmq``: pyzmq's XPUB/XSUB proxy over ipc:// (its loop in C); skipped without pyzmq;
* ``hub``: the python-can-remote hub (bus.hub), the reference the ratios are against.

Lockstep: the controller sends, waits for the plant's answer, sends again: cycles/s.
Latency: the controller sends at 1 kHz; each frame carries ``CLOCK_MONOTONIC`` at send
(ns), read again on arrival (one clock for every process): p50/p99 of both directions.

    PYTHONPATH=$PWD python benchmarks/bench_local_bus.py [--seconds 2] [--repeat 3] [--pin CPU]
        [--fifo PRIO] [--json out.json]

``--fifo`` (root, or CAP_SYS_NICE) runs every process SCHED_FIFO, as rtforce's real-time
mode does: figures then depend much less on the other load of the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import select
import socket
import struct
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import can
import numpy as np

from bus.local import decode_frame, encode_frame

COMMAND_ID = 0x100
ANSWER_ID = 0x110
STOP_ID = 0x7FF
LOOP_PERIOD_NS = 1_000_000  # the 1 kHz loop
_STAMP = struct.Struct("<q")
DESIGNS = ("mesh", "broker", "zmq", "hub")


# --- the broker design: one relay process ------------------------------------------------------


def run_broker(path: str, ready: Any, schedule: Schedule) -> None:
    """Relay every packet from one client to all the others until the last one leaves."""
    schedule.apply()
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(path)
    listener.listen(16)
    poller = select.epoll()
    poller.register(listener.fileno(), select.EPOLLIN)
    clients: dict[int, socket.socket] = {}
    ready.set()
    while True:
        for fd, _ in poller.poll(0.5):
            if fd == listener.fileno():
                client, _ = listener.accept()
                clients[client.fileno()] = client
                poller.register(client.fileno(), select.EPOLLIN)
                continue
            try:
                packet = clients[fd].recv(128)
            except ConnectionResetError:
                packet = b""
            if not packet:
                poller.unregister(fd)
                clients.pop(fd).close()
                if not clients:
                    return
                continue
            for other_fd, other in clients.items():
                if other_fd != fd:
                    with contextlib.suppress(OSError):  # full, or that client has gone
                        other.send(packet, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL)


class BrokerNode(can.BusABC):
    """A client of the relay: one SOCK_SEQPACKET connection (a python-can bus, so that it
    pays python-can's recv() overhead as the other designs do)."""

    def __init__(self, path: str) -> None:
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._sock.connect(path)
        super().__init__(path)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._sock.send(encode_frame(msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not select.select([self._sock], [], [], timeout)[0]:
            return None, False
        return decode_frame(self._sock.recv(128), "broker"), False

    def shutdown(self) -> None:
        self._sock.close()
        super().shutdown()


# --- the zmq design: XPUB/XSUB proxy -----------------------------------------------------------


def run_zmq_proxy(directory: str, ready: Any, schedule: Schedule) -> None:
    schedule.apply()  # before zmq starts its I/O thread, which inherits it
    import zmq

    context = zmq.Context()
    frontend = context.socket(zmq.XSUB)
    frontend.bind(f"ipc://{directory}/in")
    backend = context.socket(zmq.XPUB)
    backend.bind(f"ipc://{directory}/out")
    ready.set()
    with contextlib.suppress(zmq.ContextTerminated, KeyboardInterrupt):
        zmq.proxy(frontend, backend)


class ZmqNode(can.BusABC):
    """PUB to the proxy's XSUB, SUB from its XPUB; its own frames are filtered out by id."""

    def __init__(self, directory: str) -> None:
        import zmq

        self._zmq = zmq
        self._context = zmq.Context()
        self._pub = self._context.socket(zmq.PUB)
        self._pub.connect(f"ipc://{directory}/in")
        self._sub = self._context.socket(zmq.SUB)
        self._sub.connect(f"ipc://{directory}/out")
        self._sub.setsockopt(zmq.SUBSCRIBE, b"")
        self._me = os.getpid().to_bytes(4, "little")
        time.sleep(0.5)  # subscriptions reach the proxy (zmq's slow joiner)
        super().__init__(directory)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._pub.send(self._me + encode_frame(msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self._sub.poll(None if left is None else left * 1000):
                return None, False
            packet = self._sub.recv()
            if packet[:4] != self._me:
                return decode_frame(packet[4:], "zmq"), False

    def shutdown(self) -> None:
        self._pub.close(0)
        self._sub.close(0)
        self._context.term()
        super().shutdown()


# --- the nodes -----------------------------------------------------------------------------


def open_node(design: str, where: str, *, listener: bool = False) -> can.BusABC:
    """A node of ``design``; ``listener``: one that only listens (the logger), which on the
    mesh reads in batches as rtforce's bus loggers do (bus.transport.open_listener)."""
    if design == "broker":
        return BrokerNode(os.path.join(where, "broker.sock"))
    if design == "zmq":
        return ZmqNode(where)
    from bus.transport import open_bus, open_listener

    return (open_listener if listener else open_bus)(where)  # mesh: local:DIR; hub: remote:ws://...


@dataclass(frozen=True)
class Schedule:
    """Where and how every process of a measurement runs: one CPU, SCHED_FIFO."""

    cpu: int | None = None
    fifo: int | None = None

    def apply(self) -> None:
        if self.cpu is not None:
            os.sched_setaffinity(0, {self.cpu})
        if self.fifo is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo))


def _stamped(arbitration_id: int) -> can.Message:
    return can.Message(
        arbitration_id=arbitration_id, data=_STAMP.pack(time.monotonic_ns()), is_extended_id=False
    )


def _latency_ns(msg: can.Message) -> int:
    return time.monotonic_ns() - _STAMP.unpack_from(msg.data)[0]


def plant_main(design: str, where: str, schedule: Schedule, ready: Any, results: Connection) -> None:
    """Answer every command with a frame of its own; one-way latencies of the commands."""
    schedule.apply()
    node = open_node(design, where)
    ready.set()
    latencies = []
    while (msg := node.recv(10.0)) is not None and msg.arbitration_id != STOP_ID:
        if msg.arbitration_id == COMMAND_ID:
            latencies.append(_latency_ns(msg))
            node.send(_stamped(ANSWER_ID))
    results.send(latencies)
    node.shutdown()


def logger_main(design: str, where: str, schedule: Schedule, ready: Any, results: Connection) -> None:
    schedule.apply()
    node = open_node(design, where, listener=True)
    ready.set()
    count = 0
    while (msg := node.recv(10.0)) is not None and msg.arbitration_id != STOP_ID:
        count += 1
    results.send(count)
    node.shutdown()


def lockstep(node: can.BusABC, seconds: float) -> float:
    """Round trips per second through the plant."""
    cycles = 0
    started = time.monotonic()
    while (elapsed := time.monotonic() - started) < seconds:
        node.send(_stamped(COMMAND_ID))
        while (answer := node.recv(1.0)) is not None and answer.arbitration_id != ANSWER_ID:
            pass
        if answer is None:
            raise RuntimeError("the plant did not answer within 1 s")
        cycles += 1
    return cycles / elapsed


def paced(node: can.BusABC, seconds: float) -> list[int]:
    """Commands at 1 kHz on an absolute grid; one-way latencies of the answers (ns)."""
    latencies = []
    next_tick = time.monotonic_ns()
    end = next_tick + int(seconds * 1e9)
    while next_tick < end:
        next_tick += LOOP_PERIOD_NS
        node.send(_stamped(COMMAND_ID))
        while (left := next_tick - time.monotonic_ns()) > 0:
            answer = node.recv(left / 1e9)
            if answer is not None and answer.arbitration_id == ANSWER_ID:
                latencies.append(_latency_ns(answer))
    return latencies


@contextlib.contextmanager
def design_fixture(design: str, directory: str, schedule: Schedule) -> Iterator[str]:
    """Start what ``design`` needs (relay, proxy, hub); yield where nodes connect."""
    context = multiprocessing.get_context("spawn")
    if design == "mesh":
        yield f"local:{directory}"
    elif design in ("broker", "zmq"):
        ready = context.Event()
        target: Callable[..., None] = run_broker if design == "broker" else run_zmq_proxy
        where = os.path.join(directory, "broker.sock") if design == "broker" else directory
        process = context.Process(target=target, args=(where, ready, schedule), daemon=True)
        process.start()
        ready.wait(30)
        try:
            yield directory
        finally:
            process.terminate()
            process.join(5)
    else:
        from bus.hub import Hub

        with Hub(fifo_priority=schedule.fifo) as hub:
            yield hub.spec


def measure(design: str, seconds: float, schedule: Schedule) -> dict[str, float]:
    """Both measurements for one design, each with a fresh plant and logger."""
    context = multiprocessing.get_context("spawn")
    result: dict[str, float] = {}
    for phase in ("lockstep", "paced"):
        with tempfile.TemporaryDirectory(prefix="rtf-bench-") as directory:
            os.chmod(directory, 0o700)
            with design_fixture(design, directory, schedule) as where:
                peers = []
                for main in (logger_main, plant_main):
                    ready, (mine, theirs) = context.Event(), context.Pipe()
                    process = context.Process(target=main, args=(design, where, schedule, ready, theirs))
                    process.start()
                    ready.wait(30)
                    peers.append((process, mine))
                node = open_node(design, where)
                time.sleep(0.2)
                if phase == "lockstep":
                    result["lockstep_per_s"] = lockstep(node, seconds)
                else:
                    answers = paced(node, seconds)
                node.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False))
                (logger, _logged), (plant, commands) = ((p, conn.recv()) for p, conn in peers)
                for process in (logger, plant):
                    process.join(10)
                node.shutdown()
                if phase == "paced":
                    one_way = np.asarray([*commands, *answers], dtype=float) / 1e3
                    result["p50_us"] = float(np.percentile(one_way, 50))
                    result["p99_us"] = float(np.percentile(one_way, 99))
                    result["max_us"] = float(one_way.max())
                    result["samples"] = float(one_way.size)
    return result


def _available(design: str) -> bool:
    if design != "zmq":
        return True
    try:
        import zmq  # noqa: F401
    except ImportError:
        print("zmq: skipped, pyzmq is not installed (pip install pyzmq)", file=sys.stderr)
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="per measurement (s)")
    parser.add_argument("--pin", type=int, metavar="CPU", help="pin every process to this CPU")
    parser.add_argument(
        "--fifo", type=int, metavar="PRIO", help="run every process SCHED_FIFO at PRIO (needs the right)"
    )
    parser.add_argument("--designs", default=",".join(DESIGNS), help="comma-separated subset")
    parser.add_argument("--repeat", type=int, default=1, help="rounds over the designs; medians")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    schedule = Schedule(args.pin, args.fifo)
    schedule.apply()
    designs = [design for design in args.designs.split(",") if _available(design)]
    rounds: dict[str, list[dict[str, float]]] = {design: [] for design in designs}
    for _ in range(args.repeat):  # interleaved, so that a change of load hits every design
        for design in designs:
            rounds[design].append(measure(design, args.seconds, schedule))
            print(f"{design}: {rounds[design][-1]}", file=sys.stderr, flush=True)
    figures = {
        design: {key: float(np.median([row[key] for row in rows])) for key in rows[0]}
        for design, rows in rounds.items()
    }
    hub = figures.get("hub")
    print(f"{'design':8} {'lockstep/s':>11} {'x hub':>6} {'p50 us':>8} {'p99 us':>8} {'max us':>8}")
    for design, row in figures.items():
        ratio = f"{row['lockstep_per_s'] / hub['lockstep_per_s']:6.1f}" if hub else "     -"
        print(
            f"{design:8} {row['lockstep_per_s']:11.0f} {ratio} "
            f"{row['p50_us']:8.1f} {row['p99_us']:8.1f} {row['max_us']:8.0f}"
        )
    print(
        f"medians of {args.repeat} round(s); loadavg {os.getloadavg()[0]:.1f} "
        f"on {os.cpu_count()} CPUs; pinned to {args.pin}; SCHED_FIFO {args.fifo}"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "figures": figures,
                    "rounds": rounds,
                    "pin": args.pin,
                    "fifo": args.fifo,
                    "repeat": args.repeat,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
