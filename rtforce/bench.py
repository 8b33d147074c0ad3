"""``rtforce bench``: the real-time loop with the real control law against the plant emulator.

For each bus and rate, one *run* is

1. the bare timer (:func:`rtforce.core.runtime.baseline.measure_bare_timer`: the same scheduler, the
   same spin and real-time set-up, no work) for ``duration`` seconds, the baseline the loop is
   judged against on this machine at this moment;
2. the plant emulator started on that bus, and the controller's real-time loop
   (:class:`rtforce.controller_node.ControllerNode`, phase-locked to the plant, running the
   reference profile with fixed gains) for ``duration * rate`` cycles in this process's main
   thread, then the plant stopped.

Buses (``--bus``): ``virtual`` is python-can's in-process virtual bus, so the plant runs on a
*thread of the bench process* and shares its GIL with the loop (labelled as such in every
table and JSON record); ``local`` is a private local bus (bus.local, the default bus of ``rtforce
hil`` without vcan0) with the plant as its own process (``python -m firmware_model``), as ``rtforce
hil`` runs it; ``hub`` starts a python-can-remote hub, the plant again a process; ``vcan`` is SocketCAN
``vcan0`` with the plant as a process, offered only where the interface exists. A bus spec
(``local:RUN_DIR``, ``remote:ws://127.0.0.1:PORT``, ``socketcan:vcan1``, ``virtual:NAME``) names
the bus itself.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtforce import __version__
from rtforce.core.config import Config, render_config
from rtforce.core.errors import RtforceError, UsageError
from rtforce.core.host import describe_host, load_average
from rtforce.core.runtime import LoopStatistics, RtConfig, measure_bare_timer
from rtforce.core.runtime.baseline import format_number

__all__ = [
    "BUS_KINDS",
    "BenchRun",
    "BusTarget",
    "available_kinds",
    "format_bench_table",
    "parse_bus_argument",
    "plant_on_thread",
    "run_bench",
]

Progress = Callable[[str], None]
BUS_KINDS = ("virtual", "local", "hub", "vcan")
_PLANT_START_TIMEOUT_S = 60.0
_PLANT_STOP_TIMEOUT_S = 10.0
_SUMMARY_KEYS = {
    "period_error_us": ("p50", "p99", "p999", "max"),
    "wake_latency_us": ("p50", "p99", "p999", "max"),
    "exec_us": ("p50", "p99", "max"),
    "cycle_us": ("p50", "p99", "max"),
    "rtt_us": ("p50", "p99", "max"),
}


@dataclass(frozen=True)
class BusTarget:
    """One bus to benchmark: its kind (virtual, local, hub, vcan, or the interface of a spec) and,
    for a named bus, its spec (None: the bench makes one: a fresh virtual channel, a private local
    bus, a new hub)."""

    kind: str
    spec: str | None = None

    @property
    def plant_in_thread(self) -> bool:
        """python-can's virtual bus reaches only this process: the plant runs on a thread."""
        return self.kind == "virtual"

    @property
    def label(self) -> str:
        return self.kind if self.spec is None else self.spec


@dataclass
class BenchRun:
    """One loop run and the bare timer measured just before it."""

    record: dict[str, Any]
    """JSON-ready summary (see :func:`run_bench`)."""
    loop: LoopStatistics
    bare: LoopStatistics


def available_kinds() -> list[str]:
    """Bus kinds this machine offers: virtual, local and hub always, vcan where vcan0 exists."""
    from bus.transport import vcan_available

    return ["virtual", "local", "hub", *(["vcan"] if vcan_available() else [])]


def parse_bus_argument(text: str) -> list[BusTarget]:
    """``all`` | kind[,kind...] | a bus spec -> the buses to run; UsageError when unusable."""
    from bus.errors import BusError
    from bus.transport import parse_bus_spec, vcan_available

    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise UsageError("--bus: expected all, a kind (virtual, local, hub, vcan) or a bus spec, got ''")
    targets: list[BusTarget] = []
    for item in items:
        if item.lower() == "all":
            targets += [BusTarget(kind) for kind in available_kinds()]
        elif item.lower() in BUS_KINDS:
            if item.lower() == "vcan" and not vcan_available():
                raise UsageError("--bus vcan: no vcan0 on this machine (see docs/vcan-vm.md)")
            targets.append(BusTarget(item.lower()))
        elif ":" in item:
            try:
                spec = parse_bus_spec(item)
            except BusError as err:
                raise UsageError(f"--bus: {err}") from None
            kind = {"remote": "hub", "socketcan": "vcan"}.get(spec.interface, spec.interface)
            targets.append(BusTarget(kind, str(spec)))
        else:
            raise UsageError(
                f"--bus: {item!r} is not all, virtual, local, hub, vcan or a bus spec like "
                "remote:ws://127.0.0.1:PORT or socketcan:vcan0"
            )
    return list(dict.fromkeys(targets))


# ------------------------------------------------------------------------------------- plant
@contextlib.contextmanager
def plant_on_thread(config: Config, spec: str) -> Iterator[dict[str, Any]]:
    """The plant emulator running on a thread of this process on ``spec`` (python-can's virtual
    bus reaches only this process), from entry until exit; the loop must run in the main thread.

    The plant thread does not spin before its ticks (``spin_us = 0``: a deadline sleep, which
    wakes some tens of us late): a spinning thread holds the GIL that the loop needs.
    """
    from bus.transport import open_bus
    from firmware_model.node import PlantNode

    bus = open_bus(spec)
    node = PlantNode(config.with_values("runtime", spin_us=0.0), bus, mode="realtime")
    failure: list[BaseException] = []

    def body() -> None:
        try:
            node.run(handle_signals=False)
        except BaseException as err:  # reported by the caller after join
            failure.append(err)

    thread = threading.Thread(target=body, name="rtforce-bench-plant", daemon=True)
    thread.start()
    try:
        yield {
            "plant": "thread of the bench process (shares the GIL with the loop; no spin)",
            "alive": thread.is_alive,
        }
    finally:
        node.request_stop()
        thread.join(_PLANT_STOP_TIMEOUT_S)
        bus.shutdown()
    if failure:
        raise RtforceError(f"the plant thread failed: {failure[0]!r}") from failure[0]


@contextlib.contextmanager
def _plant_process(config: Config, spec: str) -> Iterator[dict[str, Any]]:
    """The plant emulator as its own process (``python -m firmware_model``) on ``spec``."""
    from rtforce.plant_process import start_plant_process, stop_plant_process

    with tempfile.TemporaryDirectory(prefix="rtforce-bench-") as folder:
        config_file = Path(folder) / "config.toml"
        config_file.write_text(render_config(config, "rtforce bench: plant configuration"), encoding="utf-8")
        plant = start_plant_process(spec, config_file, mode="realtime")
        try:
            yield {
                "plant": f"process (python -m firmware_model, pid {plant.pid})",
                "alive": lambda: plant.poll() is None,
            }
        finally:
            stop_plant_process(plant, _PLANT_STOP_TIMEOUT_S)


def _wait_for_plant(bus: Any, frame_id: int, timeout_s: float, alive: Callable[[], bool]) -> None:
    """Block until the plant's first force frame (its start-up takes seconds as a process)."""
    from bus.errors import BusUnavailableError

    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=min(left, 0.5))
        if msg is not None and msg.arbitration_id == frame_id:
            return
        if not alive():
            raise RtforceError("the plant emulator stopped before it sent a force frame")
    raise BusUnavailableError(f"no force frame from the plant emulator within {timeout_s:g} s")


@contextlib.contextmanager
def _bus_of(target: BusTarget, config: Config, progress: Progress) -> Iterator[str]:
    """The spec to run on: a fresh virtual channel, a private local bus or a hub started here,
    vcan0, or the given one."""
    if target.spec is not None:
        yield target.spec
    elif target.kind == "virtual":
        yield f"virtual:rtforce-bench-{os.getpid()}-{time.monotonic_ns()}"
    elif target.kind == "local":
        from bus.local import PrivateBus

        with PrivateBus(prefix="rtforce-bench-") as private:
            progress(f"private local bus in {private.path}")
            yield private.spec
    elif target.kind == "vcan":
        yield "socketcan:vcan0"
    else:
        from bus.hub import Hub

        with Hub(fifo_priority=config.firmware.hub_priority) as hub:
            progress(f"python-can-remote hub on 127.0.0.1:{hub.port} (pid {hub.pid})")
            yield hub.spec


# --------------------------------------------------------------------------------------- run
def _summary(report: dict[str, Any], name: str) -> dict[str, float | None]:
    summary = report[name]
    return {key: summary[key] for key in _SUMMARY_KEYS[name]}


def _bare_timer(config: Config, rt: RtConfig, duration_s: float) -> tuple[dict[str, Any], LoopStatistics]:
    rate = config.loop.rate_hz
    stats = LoopStatistics.for_run(rate, duration_s)
    result = measure_bare_timer(
        rate, duration_s, spin_s=config.runtime.spin_us * 1e-6, realtime=rt, stats=stats
    )
    setup = result["realtime"] or {}
    record = {
        "rate_hz": rate,
        "duration_s": duration_s,
        "cycles": result["cycles"],
        "expected_cycles": result["expected_cycles"],
        "overruns": result["overruns"],
        "period_error_us": {k: result["period_error_us"][k] for k in ("p50", "p99", "p999", "max")},
        "wake_latency_us": {k: result["wake_latency_us"][k] for k in ("p50", "p99", "p999", "max")},
        "rt_policy": setup.get("policy", "SCHED_OTHER"),
        "loadavg_before": result["loadavg_before"],
    }
    return record, stats


def _loop(
    config: Config, target: BusTarget, spec: str, duration_s: float, progress: Progress
) -> tuple[dict[str, Any], LoopStatistics]:
    from bus.codec import FrameCodec
    from bus.transport import open_bus
    from rtforce.controller_node import ControllerNode

    rate = config.loop.rate_hz
    codec = FrameCodec()
    plant = plant_on_thread if target.plant_in_thread else _plant_process
    bus = open_bus(spec)
    try:
        node = ControllerNode(
            config,
            bus,
            None,
            mode="realtime",
            gains=config.gains.initial,
            codec=codec,
            duration=duration_s,
            stats=LoopStatistics.for_run(rate, duration_s),
        )
        with plant(config, spec) as plant_info:
            force_id = codec.message("ForceMeasurement").frame_id
            _wait_for_plant(bus, force_id, _PLANT_START_TIMEOUT_S, plant_info["alive"])
            load = load_average()
            started = time.monotonic()
            report = node.run()
            wall_s = time.monotonic() - started
    finally:
        bus.shutdown()
    loop = report.loop
    record: dict[str, Any] = {
        "bus": target.kind,
        "bus_spec": spec,
        "plant": plant_info["plant"],
        "rate_hz": rate,
        "duration_s": duration_s,
        "wall_s": round(wall_s, 3),
        "cycles": loop["cycles"],
        "expected_cycles": round(rate * duration_s),
        "overruns": loop["overruns"],
        **{name: _summary(loop, name) for name in _SUMMARY_KEYS},
        "rt_policy": report.rt_setup["policy"],
        "rt_setup": report.rt_setup["describe"],
        "fault": report.fault,
        "exit_reason": report.exit_reason,
        "frames": report.frames,
        "loadavg_before": load,
        "loadavg_after": load_average(),
    }
    progress(
        f"{target.label} {rate:g} Hz: {record['cycles']} cycles, {record['overruns']} overruns, "
        f"fault {report.fault}"
    )
    return record, node.stats


def run_bench(
    config: Config,
    targets: Sequence[BusTarget],
    rates: Sequence[float],
    duration_s: float,
    *,
    progress: Progress = print,
) -> tuple[dict[str, Any], list[BenchRun]]:
    """Run every (bus, rate): bare timer, then the loop against the plant emulator.

    Returns the JSON-ready document ``{"tool", "version", "started_utc", "host",
    "loadavg_before", "loadavg_after", "runs": [...]}`` and the runs with their raw
    statistics (for plots). Each run record has ``rate_hz``, ``bus``, ``cycles``,
    ``overruns``, ``period_error_us`` {p50, p99, p999, max}, ``exec_us`` (the control step)
    {p50, p99, max}, ``cycle_us`` (wake to command sent), ``rtt_us`` {p50, p99, max},
    ``rt_policy`` and ``bare_timer`` (the same keys for the timer with no work), among others.
    A ``user_stop`` (Ctrl-C during a loop) ends the bench after that run.
    """
    document: dict[str, Any] = {
        "tool": "rtforce bench",
        "version": __version__,
        "started_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "host": describe_host(),
        "loadavg_before": load_average(),
        "runs": [],
    }
    runs: list[BenchRun] = []
    for target in targets:
        with _bus_of(target, config, progress) as spec:
            for rate in rates:
                cfg = config.with_values("loop", rate_hz=float(rate))
                rt = RtConfig(
                    fifo=cfg.runtime.sched_fifo,
                    priority=cfg.runtime.priority,
                    cpus=cfg.runtime.cpus or None,
                    lock_memory=cfg.runtime.lock_memory,
                )
                progress(f"{target.label} {rate:g} Hz: bare timer {duration_s:g} s")
                bare_record, bare_stats = _bare_timer(cfg, rt, duration_s)
                progress(f"{target.label} {rate:g} Hz: loop against the plant, {duration_s:g} s")
                record, loop_stats = _loop(cfg, target, spec, duration_s, progress)
                record["bare_timer"] = bare_record
                document["runs"].append(record)
                runs.append(BenchRun(record, loop_stats, bare_stats))
                if record["fault"] == "user_stop":
                    document["loadavg_after"] = load_average()
                    return document, runs
    document["loadavg_after"] = load_average()
    return document, runs


# ------------------------------------------------------------------------------------- table
BENCH_COLUMNS = (
    "bus", "rate Hz", "timer", "policy", "p50 us", "p99 us", "p99.9 us", "max us", "overruns",
    "cycles", "step p50", "step p99", "cycle p50", "cycle p99", "rtt p50", "rtt p99", "load",
)  # fmt: skip
"""Columns of :func:`format_bench_table`: period error (p50..max) then, for the loop, the
control step (``exec_us``), the whole cycle (``cycle_us``) and the frame round trip, in us;
``load`` is the 1-minute load average when that timer or loop started."""


def _bus_label(record: dict[str, Any]) -> str:
    return f"{record['bus']} (plant thread)" if record["plant"].startswith("thread") else record["bus"]


def _rows(record: dict[str, Any]) -> list[tuple[str, ...]]:
    bare = record["bare_timer"]
    rows = []
    for timer, r in (("bare timer", bare), ("loop", record)):
        err = r["period_error_us"]
        is_loop = r is record
        rows.append(
            (
                _bus_label(record),
                format_number(r["rate_hz"], 0),
                timer if not is_loop or record["fault"] == "none" else f"loop ({record['fault']})",
                "FIFO" if r["rt_policy"] == "SCHED_FIFO" else "OTHER",
                format_number(err["p50"]),
                format_number(err["p99"]),
                format_number(err["p999"]),
                format_number(err["max"]),
                format_number(r["overruns"]),
                f"{r['cycles']}/{r['expected_cycles']}",
                *(
                    (
                        format_number(record["exec_us"]["p50"]),
                        format_number(record["exec_us"]["p99"]),
                        format_number(record["cycle_us"]["p50"]),
                        format_number(record["cycle_us"]["p99"]),
                        format_number(record["rtt_us"]["p50"]),
                        format_number(record["rtt_us"]["p99"]),
                    )
                    if is_loop
                    else ("",) * 6
                ),
                format_number((r.get("loadavg_before") or [None])[0], 2),
            )
        )
    return rows


def format_bench_table(records: Sequence[dict[str, Any]], markdown: bool = False) -> str:
    """One bare-timer row and one loop row per run (plain text, or a Markdown table)."""
    rows = [BENCH_COLUMNS, *(row for record in records for row in _rows(record))]
    if markdown:
        lines = ["| " + " | ".join(row) + " |" for row in rows]
        lines.insert(1, "|" + "|".join("---" for _ in BENCH_COLUMNS) + "|")
        return "\n".join(lines)
    widths = [max(len(row[i]) for row in rows) for i in range(len(BENCH_COLUMNS))]
    return "\n".join("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)) for row in rows)
