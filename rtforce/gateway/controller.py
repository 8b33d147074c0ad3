"""The gateway's controller process: :class:`rtforce.control_node.ControllerNode` on the real bus.

Spawned (a fresh interpreter and GIL) by :mod:`rtforce.gateway.service`; never imports cvxpy.
It compiles the law while the service finishes its checks, then waits for ``("go",)`` (or
``("abort",)``) before it sends a single frame. It tells the service, over its pipe, in order:

``("rt", RtSetup.to_dict())``   what :func:`realtime_section` achieves in this process (a probe
                                with the loop's own settings, undone at once; the loop enters
                                its own section later);
``("refused", message)``        it will not run (real time refused under ``require_rt``, bus);
``("stopped", message)``        SIGTERM came before the loop started (nothing was sent);
``("ready", pid)``              the law is compiled, the service said "go" (every start-up
                                check passed): the loop starts now;
``("report", ControllerReport)``  the loop ended, in the safe state (0 V commanded).

With the supervisor, the same pipe is the node's link (segments in, results out).
If the service dies, the kernel sends this process SIGTERM (PR_SET_PDEATHSIG): the node then
stops into the safe state instead of driving on unsupervised.
"""

from __future__ import annotations

import ctypes
import os
import signal
from multiprocessing.connection import Connection

from rtforce.core.config import Config

__all__ = ["controller_main", "rt_config_of"]

_PR_SET_PDEATHSIG = 1


def rt_config_of(config: Config):
    """The RtConfig ControllerNode.run() uses in real time (kept in step with it)."""
    from rtforce.core.runtime import RtConfig

    runtime = config.runtime
    return RtConfig(
        fifo=runtime.sched_fifo,
        priority=runtime.priority,
        cpus=runtime.cpus or None,
        lock_memory=runtime.lock_memory,
    )


def _die_with_parent(parent_pid: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before the call
        os.kill(os.getpid(), signal.SIGTERM)


def rt_problems(setup: dict, config: Config) -> list[str]:
    """Under ``require_rt``: the requested real-time steps that were not granted."""
    problems = []
    if config.runtime.sched_fifo and setup.get("policy") != "SCHED_FIFO":
        problems.append(f"SCHED_FIFO: {setup.get('policy_error') or 'not applied'}")
    if config.runtime.lock_memory and not setup.get("memory_locked"):
        problems.append(f"mlockall: {setup.get('memory_error') or 'not applied'}")
    if config.runtime.cpus and setup.get("affinity_error"):
        problems.append(f"affinity: {setup['affinity_error']}")
    return problems


def _wait_for_go(conn: Connection, stop: list[int]) -> bool:
    """Block until the service says "go" (True) or "abort", or a signal comes (False)."""
    while not stop:
        if conn.poll(0.1):
            return conn.recv() == ("go",)
    conn.send(("stopped", "stopped by a signal before the loop started"))
    return False


def controller_main(
    config: Config,
    spec: str,
    gains: tuple[float, float, float],
    conn: Connection,
    dbc: str | None,
    supervised: bool,
    parent_pid: int,
) -> None:
    os.setpgrp()  # a terminal's Ctrl-C reaches the service only; it stops us in order
    stop = []
    signal.signal(signal.SIGTERM, lambda signum, _frame: stop.append(signum))
    _die_with_parent(parent_pid)
    from rtforce.core.runtime import realtime_section

    with realtime_section(rt_config_of(config)) as setup:
        pass
    conn.send(("rt", setup.to_dict()))
    problems = rt_problems(setup.to_dict(), config)
    if config.gateway.require_rt and problems:
        conn.send(("refused", f"real time refused under [gateway] require_rt: {'; '.join(problems)}"))
        return

    import can

    from bus.codec import FrameCodec
    from bus.errors import BusError
    from bus.transport import open_bus
    from rtforce.control_node import ControllerNode

    try:
        codec = FrameCodec(dbc) if dbc else FrameCodec()
    except BusError as err:
        conn.send(("refused", str(err)))
        return
    # compile the law now, on a private in-process bus: the real one is opened after "go", so
    # no frames pile up for us while the service finishes its checks
    warm_up = can.Bus(interface="virtual", channel=f"rtforce-warm-up-{os.getpid()}")
    try:
        ControllerNode(config, warm_up, None, mode="realtime", gains=gains, codec=codec)
    finally:
        warm_up.shutdown()
    if not _wait_for_go(conn, stop):
        return
    try:
        bus = open_bus(spec)
    except BusError as err:
        conn.send(("refused", str(err)))
        return
    try:
        node = ControllerNode(
            config, bus, conn if supervised else None, mode="realtime", gains=gains, codec=codec
        )
        # from here a signal is the node's: one that comes before run() installs its handler is kept
        signal.signal(signal.SIGTERM, lambda signum, _frame: node.request_stop(signum))
        if stop:
            node.request_stop(stop[0])
        conn.send(("ready", os.getpid()))
        report = node.run()
        conn.send(("report", report))
    finally:
        bus.shutdown()
