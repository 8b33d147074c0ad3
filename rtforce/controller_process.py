"""The controller process's one entry point, for ``rtforce hil``, ``rtforce control`` and the gateway.

:func:`controller_main` runs a :class:`rtforce.controller_node.ControllerNode` on the bus named
by ``spec`` and talks over ``link`` with typed messages (:mod:`rtforce.protocol`):

- ``rtforce hil`` spawns it (a fresh interpreter and GIL); the plan comes over the link, pieces
  of long segments and the :class:`ControllerReport` go back.
- the gateway spawns it with ``handshake=True``: it reports :class:`RealtimeSetup`, compiles the
  law on a private in-process bus while the service finishes its checks, waits for :class:`Go`
  (a :class:`Stop` or a signal instead: :class:`NotStarted`), then opens the real bus, says
  :class:`Ready` and runs; :class:`Refused` when it will not run.
- with ``parent_pid`` (the gateway, ``rtforce hil``) it gets SIGTERM when that parent dies
  (:func:`rtforce.core.lifeline.die_with_parent`), and stops into the safe state instead of
  driving on unsupervised.
- ``rtforce control`` calls it in its own process with no link; it returns the report.

A SIGTERM or SIGINT before the loop installs its own handler is kept and stops the loop at its
first cycle (user_stop); none is lost while the process starts.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Any

from rtforce.core.config import Config
from rtforce.core.errors import UsageError
from rtforce.core.lifeline import die_with_parent

__all__ = ["controller_main", "rt_config_of", "rt_problems"]

_GO_POLL_S = 0.1


def rt_config_of(config: Config, mode: str = "realtime"):
    """The real-time set-up a controller run asks for (:func:`realtime_section`'s ``RtConfig``)."""
    from rtforce.core.runtime import RtConfig

    runtime = config.runtime
    return RtConfig(
        fifo=runtime.sched_fifo and mode == "realtime",
        priority=runtime.priority,
        cpus=runtime.cpus or None,
        lock_memory=runtime.lock_memory and mode == "realtime",
    )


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


class _EarlySignals:
    """SIGTERM/SIGINT before the node exists are kept, then handed to it."""

    def __init__(self) -> None:
        self.node: Any = None
        self.pending: list[int] = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: object) -> None:
        if self.node is not None:
            self.node.request_stop(signum)
        else:
            self.pending.append(signum)

    def hand_to(self, node: Any) -> None:
        self.node = node
        if self.pending:
            node.request_stop(self.pending[0])


def _probe_and_wait_for_go(config: Config, link: Any, gains: tuple[float, float, float], dbc: str | None,
                           signals: _EarlySignals) -> bool:  # fmt: skip
    """The gateway's handshake up to :class:`Go`; False when the process must not run."""
    import can

    from bus.codec import FrameCodec
    from bus.errors import BusError
    from rtforce.controller_node import ControllerNode
    from rtforce.core.runtime import realtime_section
    from rtforce.protocol import Go, NotStarted, RealtimeSetup, Refused

    with realtime_section(rt_config_of(config)) as setup:
        pass
    link.send(RealtimeSetup(setup.to_dict()))
    problems = rt_problems(setup.to_dict(), config)
    if config.gateway.require_rt and problems:
        link.send(Refused(f"real time refused under [gateway] require_rt: {'; '.join(problems)}"))
        return False
    try:
        codec = FrameCodec(dbc) if dbc else FrameCodec()
    except BusError as err:
        link.send(Refused(str(err)))
        return False
    # compile the law now, on a private in-process bus: the real one is opened after Go, so no
    # frames pile up for us while the service finishes its checks
    warm_up = can.Bus(interface="virtual", channel=f"rtforce-warm-up-{os.getpid()}")
    try:
        ControllerNode(config, warm_up, None, mode="realtime", gains=gains, codec=codec)
    finally:
        warm_up.shutdown()
    while not signals.pending:
        if link.poll(_GO_POLL_S):
            return isinstance(link.recv(), Go)
    link.send(NotStarted("stopped by a signal before the loop started"))
    return False


def controller_main(
    config: Config,
    spec: str,
    link: Any,
    *,
    gains: tuple[float, float, float],
    mode: str = "realtime",
    dbc: str | None = None,
    faults: str | None = None,
    duration: float | None = None,
    plan_from_link: bool = True,
    stream_every: int | None = None,
    handshake: bool = False,
    parent_pid: int | None = None,
    ready: Any = None,
    detach: bool = True,
) -> Any:
    """Run one controller until it stops; return its :class:`ControllerReport` (None if it never
    ran) and send it over ``link`` when there is one.

    ``gains`` (M, K, B) until the plan says otherwise; ``mode``: realtime or lockstep;
    ``faults``: a :mod:`bus.faults` SPEC around the controller's bus; ``duration`` (s): without a
    plan, stop after it; ``plan_from_link``: the segments come over ``link`` (else the reference
    profile with ``gains``); ``stream_every``: hand long segments over in pieces of this many
    samples; ``handshake``: the gateway's start-up (see the module); ``parent_pid``: stop when
    that process dies; ``ready`` (an Event): set once a stop signal is handled, no longer fatal;
    ``detach``: leave the terminal's process group (its Ctrl-C reaches the parent, which stops
    us in order).
    """
    if detach:
        os.setpgrp()
    signals = _EarlySignals()
    if parent_pid is not None:
        die_with_parent(parent_pid)
    if ready is not None:
        ready.set()
    if handshake and not _probe_and_wait_for_go(config, link, gains, dbc, signals):
        return None
    from bus.errors import BusError
    from rtforce.controller_node import ControllerNode
    from rtforce.core.node_io import node_bus
    from rtforce.protocol import ControllerReport, Ready, Refused

    try:
        bus, codec = node_bus(spec, dbc, faults, mode)
    except BusError as err:
        if link is None:
            raise UsageError(str(err)) from err
        if handshake:
            link.send(Refused(str(err)))
        else:
            link.send(ControllerReport("bus_error", "bus_error", 0, {}, {}))
            print(f"rtforce control: error: {err}", file=sys.stderr)
        return None
    try:
        node = ControllerNode(
            config,
            bus,
            link if plan_from_link else None,
            mode=mode,
            gains=gains,
            codec=codec,
            duration=duration,
            stream_every=stream_every,
        )
        signals.hand_to(node)
        if handshake:
            link.send(Ready(os.getpid()))
        report = node.run()
        if faults:
            report.injected = bus.stats  # bus.faults.FaultyBus's counts
        if link is not None:
            link.send(report)
        return report
    finally:
        bus.shutdown()
