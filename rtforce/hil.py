"""``rtforce hil``: bus, plant emulator, controller and supervisor, then a report.

The bus: vcan0, else a private local bus (a 0700 run directory this creates and removes),
or with ``--bus hub`` a python-can-remote hub process. Processes: the hub (if asked), the plant emulator
(``python -m firmware_model``), the controller (a spawned process with its own interpreter and
GIL) and this one, which supervises (PSO, stability gate), logs the bus and writes the report.
Each child runs in its own session, so a terminal's Ctrl-C reaches only this process, which
then stops the others in order: controller (safe state), plant, logger, hub, and writes the
report. Fault injection (``HilOptions.faults``, ``plant_faults``: bus.faults SPEC strings)
wraps the controller's or the plant's bus; docs/safety.md lists the reactions.

Nothing is held back for the end: traces.csv grows as the controller hands its samples over,
bus.log is flushed as it goes, and report.json says ``"partial": true`` with what is known until
the final report replaces it (:mod:`rtforce.run_record`); the children stop with this process
(:mod:`rtforce.core.lifeline`), so a SIGKILL leaves the record up to a second before it and no
node on the bus.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from bus.transport import log_channel_name, parse_bus_spec, resolve_auto
from rtforce.controller_process import controller_main
from rtforce.core.config import Config, render_config
from rtforce.core.errors import UsageError
from rtforce.core.files import replace_atomically
from rtforce.metrics import metrics_to_json, tracking_metrics_of
from rtforce.plant_process import start_plant_process, stop_plant_process, tell_profile_clock
from rtforce.protocol import ControllerReport, SegmentResult
from rtforce.run_record import BusRecorder, PartialReport, TraceStream, samples_from_traces
from rtforce.supervisor import ControllerGone, OnlineTuneResult, Supervisor

__all__ = ["HilOptions", "run_hil"]

Progress = Callable[[str], None]
_PLANT_START_TIMEOUT_S = 30.0
_STOP_TIMEOUT_S = 15.0
_STREAM_S = 0.5  # s of samples: a long segment reaches the supervisor in pieces this long


@dataclass(frozen=True)
class HilOptions:
    bus: str = "auto"
    mode: str = "realtime"
    duration: float = 10.0
    tune: bool = False
    adapt: bool = False  # the adapter chooses each window's gains (rtforce.adaptation)
    memory: Path | None = None  # with adapt: the gain memory file, read before, rewritten after
    seed: int | None = None
    gains: tuple[float, float, float] | None = None
    report_dir: Path = Path("out")
    dbc: Path | None = None
    faults: str | None = None  # the controller's bus (tx: its commands; rx: force, plant status)
    plant_faults: str | None = None  # the plant's bus (tx: force, status; rx: commands)
    plot: bool = True  # force.png in the report folder


class _SignalForwarder:
    """SIGTERM/SIGINT to ``rtforce hil``: remember the first, pass a SIGTERM to the controller
    (its user_stop: safe state, last segment and report sent), then shut down in order. The
    handler never raises, so no shutdown step is cut short; later signals only count.

    The SIGTERM waits until the controller has its handler (``ready``): while its interpreter
    starts, the default action would kill it without a report."""

    def __init__(self) -> None:
        self.name: str | None = None
        self.number = 0
        self._pid: int | None = None
        self._ready: Any = None
        self._waiting = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _SignalForwarder:
        self._previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGTERM, signal.SIGINT)}
        return self

    def __exit__(self, *_exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def forward_to(self, pid: int | None, ready: Any = None) -> None:
        self._pid, self._ready = pid, ready
        if self.name is not None:
            self._forward()

    def _forward(self) -> None:
        pid, ready = self._pid, self._ready
        if pid is None:
            return
        if ready is None or ready.is_set():
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGTERM)
        elif not self._waiting:
            self._waiting = True
            threading.Thread(target=self._forward_when_ready, args=(pid, ready), daemon=True).start()

    @staticmethod
    def _forward_when_ready(pid: int, ready: Any) -> None:
        if ready.wait(_PLANT_START_TIMEOUT_S):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGTERM)

    def _handle(self, signum: int, _frame: object) -> None:
        if self.name is None:
            self.name, self.number = signal.Signals(signum).name, signum
            self._forward()


@contextlib.contextmanager
def _bus_for(spec: str, progress: Progress, hub_priority: int) -> Iterator[tuple[str, int | None]]:
    """The bus spec to give every node, and the pid of the hub this started (if any).

    ``auto``: vcan0 when present, else a private local bus whose run directory this
    creates and removes; ``hub``: a python-can-remote hub with a per-run token (opt-in).
    """
    if spec not in ("auto", "hub"):
        parse_bus_spec(spec)
        if spec.startswith("virtual:"):
            raise UsageError(
                "--bus virtual:... is in-process only; hil needs auto, hub, local:, remote: or socketcan:"
            )
        yield spec, None
        return
    if spec == "auto":
        resolved, private = resolve_auto()
        if private is None:
            yield resolved, None
            return
        progress(f"private local bus in {private.path}")
        with private:
            yield resolved, None
        return
    from bus.hub import Hub

    with Hub(fifo_priority=hub_priority) as hub:
        progress(f"python-can-remote hub on {hub.url} (pid {hub.pid})")  # the token: for the user's tools
        yield hub.spec, hub.pid


class _ProfileClock:
    """Tells a real-time plant emulator where the run's force-reference profile is, so that its
    ``[plant] k_env_schedule`` runs on the run's clock: the profile advances in the run and
    evaluate segments only (their samples, back to back) and stops in the rests between them.
    Each piece the controller streams of such a segment says how far into it the loop is; the
    plant hears it over its private pipe, never over the bus (the controller learns nothing).
    The plant's clock runs on between reports at its own rate, so it can run ahead of a loop
    that misses cycles, by at most those missed since the report (a piece per 0.5 s)."""

    def __init__(self, plant: Any) -> None:
        self._plant = plant
        self._tag = -1
        self._start = 0  # profile sample at which the current segment began
        self._done = 0  # its samples the controller has handed over
        self._elapsed = 0  # profile samples of the segments finished

    def heard(self, result: SegmentResult) -> None:
        segment = result.segment
        if segment.kind not in ("run", "evaluate"):
            return
        if segment.tag != self._tag:
            self._tag, self._start, self._done = segment.tag, self._elapsed, 0
        self._done += len(result.force)
        at = self._start + self._done
        if result.final:
            self._elapsed = at
        # the plant runs on at its own rate between reports, but reaches the segment's end only
        # once the controller has: a change at a window boundary comes in the rest after it
        end = at if result.final else self._start + segment.samples - 1
        tell_profile_clock(self._plant, at, end)

    def chained(self, first: Callable[[SegmentResult], None]) -> Callable[[SegmentResult], None]:
        """A result callback that calls ``first``, then :meth:`heard`."""

        def both(result: SegmentResult) -> None:
            first(result)
            self.heard(result)

        return both


class _PlantWatch(can.Listener):
    """Follows the drive's PlantStatus on the logger's bus (its watchdog, its state)."""

    def __init__(self, config: Config) -> None:
        from rtforce.core.bus_auth import node_codec, node_receiver

        codec = node_codec(config)
        self._rx = node_receiver(config, ["PlantStatus"], codec)  # SecOC-checked if on
        self.frame_ids = frozenset({getattr(codec, "plain", codec).message("PlantStatus").frame_id})
        self._changed = threading.Condition()
        self._seen = 0
        self.status: dict[str, Any] = {}

    def on_message_received(self, msg: can.Message) -> None:
        frame = self._rx.accept(msg)
        if frame is None:
            return
        with self._changed:
            self.status = {
                "state": str(frame.signals["state"]),
                "watchdog_tripped": bool(frame.signals["watchdog_tripped"]),
                "applied_voltage": float(frame.signals["applied_voltage"]),
            }
            self._seen += 1
            self._changed.notify_all()

    def wait_safe(self, timeout: float) -> bool:
        """True once a status sent from now on shows the drive at 0 V for good: watchdog
        tripped, stopped, or never started (no command ever latched)."""
        deadline = time.monotonic() + timeout
        with self._changed:
            seen = self._seen
            while (left := deadline - time.monotonic()) > 0:
                self._changed.wait(left)
                if self._seen > seen and self.status["state"] != "running":
                    return True
        return False


@contextlib.contextmanager
def _bus_log(spec: str, path: Path, config: Config) -> Iterator[_PlantWatch]:
    from bus.transport import open_listener

    watch = _PlantWatch(config)  # first: a bad [bus] key_file stops the run before the bus opens
    bus = open_listener(spec)
    try:
        recorder = BusRecorder(
            bus, path, channel=log_channel_name(spec), watch_ids=watch.frame_ids, watcher=watch
        ).start()
        try:
            yield watch
        finally:
            time.sleep(0.2)  # let the last safe-state frames arrive
            recorder.stop()
    finally:
        bus.shutdown()


def prepare_report_dir(path: Path) -> None:
    """Create the report folder, or raise UsageError saying why it cannot be used."""
    from rtforce.core.node_io import check_output_folder

    check_output_folder(str(path), "report folder")


def run_hil(config: Config, options: HilOptions, *, screen: Any = None, progress: Progress = print) -> dict:
    """Run the system, write DIR/report.json, DIR/bus.log, DIR/traces.csv; return the report.

    SIGTERM/SIGINT stop the run in order (controller safe state, plant, logger, hub) and the
    outputs are still written; ``report["faults"]`` then holds a ``user``/``interrupted`` entry.
    """
    report_dir = Path(options.report_dir)
    prepare_report_dir(report_dir)
    config_file = report_dir / "config.toml"
    replace_atomically(config_file, render_config(config, "effective configuration of this run"))
    gains = options.gains or config.gains.initial
    tune: OnlineTuneResult | None = None
    controller_report: ControllerReport | None = None
    controller_rc: int | None = None
    plant_rc = 0
    processes: dict[str, int | None] = {"supervisor": os.getpid()}
    segments: list[SegmentResult] = []
    adaptation: dict[str, Any] = {}
    spec = options.bus
    started = time.monotonic()
    traces = TraceStream(report_dir / "traces.csv", config.loop.ts)
    live: dict[str, Any] = {"bus": spec}
    watching: list[_PlantWatch] = []

    def known_so_far() -> dict:
        return {
            "mode": options.mode,
            **live,
            "rate_hz": config.loop.rate_hz,
            "samples": traces.rows,
            "recorded_s": (traces.last_sample + 1) * config.loop.ts,
            "elapsed_s": time.monotonic() - started,
            "processes": dict(processes),
            "plant_status": dict(watching[0].status) if watching else {},
        }

    with _SignalForwarder() as signals, PartialReport(report_dir / "report.json", known_so_far) as partial:
        with (
            _bus_for(options.bus, progress, config.firmware.hub_priority) as (spec, hub_pid),
            _bus_log(spec, report_dir / "bus.log", config) as watch,
        ):
            live["bus"] = spec
            watching.append(watch)
            processes["hub"] = hub_pid
            progress(f"bus {spec}, mode {options.mode}, {config.loop.rate_hz:g} Hz")
            plant = start_plant_process(
                spec,
                config_file,
                mode=options.mode,
                report_json=report_dir / "plant.json",
                dbc=options.dbc,
                faults=options.plant_faults,
                profile_clock=options.mode == "realtime",  # in lockstep its own clock is the profile's
            )
            processes["plant"] = plant.pid
            clock = _ProfileClock(plant) if options.mode == "realtime" else None
            try:
                if signals.name is None:
                    controller_report, controller_rc, tune, segments = _run_controller(
                        config, options, spec, gains, screen, progress, signals, processes, traces,
                        adaptation, clock,
                    )  # fmt: skip
                if controller_report is None and plant.poll() is None:
                    # no safe state from the controller: the drive's watchdog must bring 0 V
                    wait = (
                        3.0 / config.firmware.heartbeat_hz
                        + 3.0 * config.firmware.watchdog_periods * config.loop.ts
                    )
                    if not watch.wait_safe(max(1.0, wait)):
                        progress("the drive did not report 0 V (watchdog) before the plant was stopped")
            finally:
                plant_rc = stop_plant_process(plant, _STOP_TIMEOUT_S)
        traces.close()
        partial.stop()
        segments = samples_from_traces(traces.path, segments)  # the run held none in memory
        report = _build_report(
            config, options, spec, segments, controller_report, tune, signals.name, plant_rc, controller_rc
        )
        if adaptation:
            report.update(_adaptation_report(config, adaptation))
        report["processes"] = processes
        report["wall_s"] = time.monotonic() - started
        _write_outputs(report_dir, report, segments, config, plot=options.plot)
    if options.memory is not None and "memory" in adaptation:
        from rtforce.gain_memory import save_memory

        save_memory(adaptation["memory"], options.memory)
    return report


def _run_controller(
    config: Config,
    options: HilOptions,
    spec: str,
    gains: tuple[float, float, float],
    screen: Any,
    progress: Progress,
    signals: _SignalForwarder,
    processes: dict[str, int | None],
    traces: TraceStream,
    adaptation: dict[str, Any] | None = None,
    clock: _ProfileClock | None = None,
) -> tuple[ControllerReport | None, int | None, OnlineTuneResult | None, list[SegmentResult]]:
    """Spawn the controller, supervise it until done or stopped; its report and exit status.
    With ``options.adapt`` the adapter's windows and events go into ``adaptation``; ``clock``
    hears every result (the plant's profile clock)."""
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    dbc = str(options.dbc) if options.dbc else None
    ready = ctx.Event()
    controller = ctx.Process(
        target=controller_main,
        args=(config, spec, child),
        kwargs={
            "gains": gains,
            "mode": options.mode,
            "dbc": dbc,
            "faults": options.faults,
            "stream_every": max(1, round(_STREAM_S * config.loop.rate_hz)),
            "ready": ready,
            "parent_pid": os.getpid(),
        },
        name="rtforce-controller",
    )
    controller.start()
    child.close()
    processes["controller"] = controller.pid
    signals.forward_to(controller.pid, ready)
    on_result = traces.write if clock is None else clock.chained(traces.write)
    supervisor = Supervisor(config, parent, progress=progress, on_result=on_result, keep_samples=False)
    tune = None
    try:
        if options.tune:
            tune = supervisor.run_tune(options.seed, screen)
        elif options.adapt and adaptation is not None:
            _adapt(config, options, supervisor, adaptation)
        else:
            supervisor.run_fixed(gains, round(options.duration * config.loop.rate_hz))
    except ControllerGone as gone:
        progress(f"controller stopped: {gone}")
    if signals.name is not None:
        progress(f"{signals.name}: stopped")
    report = supervisor.stop()
    controller.join(_STOP_TIMEOUT_S)
    if controller.is_alive():
        controller.kill()
        controller.join()
    signals.forward_to(None)
    return report, controller.exitcode, tune, supervisor.collected.segments


def _adapt(config: Config, options: HilOptions, supervisor: Supervisor, outcome: dict[str, Any]) -> None:
    """The adapter on the live loop, windows back to back for ``options.duration`` (whole windows),
    starting from the gain memory in ``options.memory`` (if any); its windows, events and memory
    go into ``outcome`` (the memory, with what it learnt, even when the run stops early)."""
    from rtforce.adaptive_run import build_adapter
    from rtforce.gain_memory import GainMemory, load_memory

    seed = config.pso.seed if options.seed is None else options.seed
    memory = load_memory(options.memory) if options.memory is not None else GainMemory()
    adapter, events = build_adapter(config, memory, seed=seed)
    windows = max(int(options.duration / config.reference.window + 1e-9), 1)
    try:
        supervisor.run_adapt(adapter, windows)
    finally:
        outcome["memory"] = adapter.memory
        outcome["windows"] = supervisor.adapted["windows"]
        outcome["events"] = events + supervisor.adapted["events"]


def _adaptation_report(config: Config, adaptation: dict[str, Any]) -> dict[str, Any]:
    """report.json's ``windows`` (with the truth the plant emulator used at each start) and ``events``."""
    from rtforce.adaptive_run import json_ready, window_record
    from rtforce.simulate import k_env_samples
    from rtforce.system import build_system

    system = build_system(config)
    samples = system.window_samples
    windows = [
        window_record(record, float(k_env_samples(system, 1, index * samples)[0]))
        for index, record in enumerate(adaptation["windows"])
    ]
    return {"windows": windows, "events": json_ready(adaptation["events"])}


def _concatenate(segments: list[SegmentResult]) -> dict[str, np.ndarray]:
    fields = ("reference", "force", "position", "command", "mode", "fresh", "k_estimate", "k_estimate_std")
    if not segments:
        return {name: np.zeros(0) for name in fields}
    return {name: np.concatenate([getattr(s, name) for s in segments]) for name in fields}


def _build_report(
    config: Config,
    options: HilOptions,
    spec: str,
    segments: list[SegmentResult],
    controller: ControllerReport | None,
    tune: OnlineTuneResult | None,
    interrupted: str | None,
    plant_rc: int,
    controller_rc: int | None = None,
) -> dict:
    traces = _concatenate(segments)
    samples = len(traces["force"])
    tracked = _concatenate([s for s in segments if s.segment.kind in ("run", "evaluate")])
    report: dict[str, Any] = {
        "partial": False,
        "mode": options.mode,
        "bus": spec,
        "rate_hz": config.loop.rate_hz,
        "cycles": controller.cycles if controller else samples,
        "samples": samples,
    }
    if len(tracked["force"]):
        # tracking metrics over the reference-following segments; hold/settle cycles are in traces.csv
        metrics = tracking_metrics_of(
            tracked["force"], tracked["reference"], tracked["mode"], config.loop.ts, config
        )
        report.update(metrics_to_json({k: v[0] for k, v in metrics.items()}))
        report["tracked_samples"] = report.pop("samples")
        report["samples"] = samples
    report["frames"] = controller.frames if controller else {}
    report["faults"] = _faults(controller, interrupted, plant_rc, controller_rc)
    if tune is None:
        gains = options.gains or config.gains.initial
        report["gains"] = dict(zip(("mass", "spring", "damper"), gains, strict=True))
    if "fitness" in report:
        report["fitness_partial"] = bool(report["faults"])
        if report["faults"]:
            report["fitness_note"] = _partial_fitness_note(report["faults"][0], len(tracked["force"]), config)
    report["loop"] = controller.loop if controller else {}
    report["controller_stopped_ns"] = controller.stopped_ns if controller else 0
    report["controller_stalls"] = controller.stalls if controller else []
    report["rt_setup"] = controller.rt_setup if controller else {}
    report["injected"] = {"controller": controller.injected if controller else {}}
    report["missed_measurements"] = int(np.count_nonzero(~traces["fresh"].astype(bool))) if samples else 0
    if len(traces["k_estimate"]):
        report["k_env_estimate"] = float(traces["k_estimate"][-1])  # the controller's, at the end (N/rad)
    if tune is not None:
        report["tune"] = {
            "particles_evaluated": tune.evaluations,
            "windows": tune.windows,
            "rejected": tune.rejected,
            "best": dict(zip(("mass", "spring", "damper"), tune.best, strict=True)),
            "best_fitness": tune.best_fitness,
            "history": tune.history,
        }
    return report


def _partial_fitness_note(fault: dict, tracked_samples: int, config: Config) -> str:
    """Why the fitness covers only the samples before a stop."""
    seconds = tracked_samples * config.loop.ts
    return f"partial: stopped by {fault['source']} {fault['fault']} after {seconds:.3g} s of tracking"


def _faults(
    controller: ControllerReport | None, interrupted: str | None, plant_rc: int, controller_rc: int | None
) -> list[dict]:
    faults = []
    if controller is None and controller_rc is None and interrupted:
        pass  # stopped before the controller was started: nothing ran
    elif controller is None:
        status = "" if controller_rc is None else f" (it exited with status {controller_rc})"
        faults.append(
            {"source": "controller", "fault": "no_report", "reason": f"the controller sent no report{status}"}
        )
    elif controller.fault != "none":
        faults.append(
            {
                "source": "controller",
                "fault": controller.fault,
                "reason": controller.exit_reason,
                "last_cycles": controller.last_cycles,
            }
        )
    if interrupted:
        faults.append({"source": "user", "fault": "interrupted", "reason": interrupted})
    if plant_rc not in (0, -signal.SIGTERM):
        faults.append({"source": "plant", "fault": "exit", "reason": f"plant exited with status {plant_rc}"})
    return faults


def _write_outputs(
    report_dir: Path, report: dict, segments: list[SegmentResult], config: Config, *, plot: bool
) -> None:
    plant_json = report_dir / "plant.json"
    if plant_json.exists():
        with contextlib.suppress(ValueError, OSError):
            report["plant"] = json.loads(plant_json.read_text())
            report["injected"]["plant"] = report["plant"].get("injected", {})
    if note := host_stall(report, config):
        report["host_stall"] = note
    replace_atomically(report_dir / "report.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
    if segments and plot:
        _plot(report_dir / "force.png", segments, config, report)


def host_stall(report: dict, config: Config) -> str | None:
    """Why a real-time run stopped, when the cause was a node's own host and not the bus: just
    before the trip, the emulator's ticks (or the controller's wakes) stopped for at least half
    the limit that tripped. A shared VM stalls every process now and then (docs/timing.md).
    Both nodes stamp their stalls on CLOCK_MONOTONIC, which one host's processes share."""
    from rtforce.core.runtime import stall_near

    tripped = report["faults"][0]["fault"] if report["faults"] else None
    stop = report.get("controller_stopped_ns", 0)
    if report["mode"] != "realtime" or not stop:
        return None
    period_ns = round(1e9 * config.loop.ts)
    if tripped in ("force_timeout", "comm_quality"):
        who, stalls = "the plant emulator's own ticks", report.get("plant", {}).get("stalls", [])
        limit = config.runtime.force_timeout_periods * period_ns
        window = limit if tripped == "force_timeout" else config.safety.comm_quality_window * period_ns
    elif tripped == "plant_watchdog":
        # the drive trips on the controller's silence; its status reaches the controller later
        who, stalls = "the controller's own loop", report.get("controller_stalls", [])
        limit = config.firmware.watchdog_periods * period_ns
        window = limit + round(2e9 / config.firmware.heartbeat_hz)
    else:
        return None
    gap_ms = stall_near(stalls, stop, window, min_ms=limit / 2e6)
    if gap_ms is None:
        return None
    return (
        f"{who} stopped for {gap_ms:.1f} ms just before the trip (limit {limit / 1e6:g} ms): "
        "that host stalled, the bus did not fail"
    )


def _plot(path: Path, segments: list[SegmentResult], config: Config, report: dict) -> None:
    """The force as the controller received it, titled with the run, its stops marked."""
    from rtforce.plots import plot_response, response_title
    from rtforce.simulate import SwarmTraces

    traces = _concatenate(segments)
    if "tune" in report:
        gains = "tuned online, best " + ", ".join(f"{v:.4g}" for v in report["tune"]["best"].values())
    else:
        gains = ", ".join(f"{v:g}" for v in report["gains"].values())
    title = response_title(
        "hil (force as the controller received it)",
        gains,
        bus=report["bus"],
        mode=report["mode"],
        fitness=report.get("fitness"),
        note=report.get("fitness_note"),
    )
    stop_s = len(traces["force"]) * config.loop.ts
    events = [(stop_s, f"stopped: {fault['fault']}") for fault in report["faults"][:1]]
    plot_response(
        SwarmTraces(
            traces["force"][None, :],
            traces["command"][None, :],
            traces["mode"][None, :],
            traces["reference"],
            np.zeros(1, bool),
            config.loop.ts,
            traces["k_estimate"][None, :],
            traces["k_estimate_std"][None, :],
        ),
        path,
        title=title,
        band=config.hybrid.band,
        events=events,
        model=config.model,
    )
