"""``rtforce hil``: hub (when needed), plant emulator, controller and supervisor, then a report.

Processes: the python-can-remote hub (unless SocketCAN is used), the plant emulator
(``python -m firmware_model``), the controller (a spawned process with its own interpreter and
GIL) and this one, which supervises (PSO, stability gate), logs the bus and writes the report.
Each child runs in its own session, so a terminal's Ctrl-C reaches only this process, which
then stops the others in order: controller (safe state), plant, logger, hub.
"""

from __future__ import annotations

import contextlib
import csv
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from bus.errors import BusError
from bus.logging import open_bus_log
from bus.transport import parse_bus_spec, resolve_auto
from rtforce.config import Config, render_config
from rtforce.errors import UsageError
from rtforce.laws import MODE_NAMES
from rtforce.metrics import metrics_to_json, tracking_metrics_of
from rtforce.protocol import ControllerReport, SegmentResult
from rtforce.supervisor import ControllerGone, OnlineTuneResult, Supervisor

__all__ = ["HilOptions", "run_hil"]

Progress = Callable[[str], None]
_PLANT_START_TIMEOUT_S = 30.0
_STOP_TIMEOUT_S = 15.0


@dataclass(frozen=True)
class HilOptions:
    bus: str = "auto"
    mode: str = "realtime"
    duration: float = 10.0
    tune: bool = False
    seed: int | None = None
    gains: tuple[float, float, float] | None = None
    report_dir: Path = Path("out")
    dbc: Path | None = None


class _Interrupted(Exception):
    pass


def _raise_interrupt(signum: int, _frame: object) -> None:
    raise _Interrupted(signal.Signals(signum).name)


def controller_main(
    config: Config,
    spec: str,
    mode: str,
    gains: tuple[float, float, float],
    link: Any,
    dbc: str | None,
) -> None:
    """Entry point of the controller process (spawned: a fresh interpreter, its own GIL)."""
    os.setpgrp()  # out of the terminal's process group: the supervisor decides when to stop
    from bus.codec import FrameCodec
    from bus.transport import open_bus
    from rtforce.control_node import ControllerNode

    try:
        codec = FrameCodec(dbc) if dbc else FrameCodec()
        bus = open_bus(spec)
    except BusError as err:
        link.send(ControllerReport("bus_error", "bus_error", 0, {}, {}))
        print(f"rtforce control: error: {err}", file=sys.stderr)
        return
    try:
        report = ControllerNode(config, bus, link, mode=mode, gains=gains, codec=codec).run()
        link.send(report)
    finally:
        bus.shutdown()


@contextlib.contextmanager
def _bus_for(spec: str, progress: Progress, hub_priority: int) -> Iterator[tuple[str, int | None]]:
    """The bus spec to give every node, and the pid of the hub this started (if any)."""
    if spec not in ("auto", "hub"):
        parse_bus_spec(spec)
        if spec.startswith("virtual:"):
            raise UsageError("--bus virtual:... is in-process only; hil needs auto, remote: or socketcan:")
        yield spec, None
        return
    if spec == "hub":
        from bus.hub import Hub

        hub = Hub(fifo_priority=hub_priority).start()
        resolved = hub.spec
    else:
        resolved, hub = resolve_auto(fifo_priority=hub_priority)
    if hub is None:
        yield resolved, None
        return
    progress(f"python-can-remote hub on 127.0.0.1:{hub.port} (pid {hub.pid})")
    try:
        yield resolved, hub.pid
    finally:
        hub.stop()


@contextlib.contextmanager
def _bus_log(spec: str, path: Path) -> Iterator[None]:
    from bus.transport import open_bus

    bus = open_bus(spec)
    writer = open_bus_log(path, channel=parse_bus_spec(spec).channel.rsplit("/", 1)[-1] or "can0")
    notifier = can.Notifier(bus, [writer], timeout=0.1)
    try:
        yield
    finally:
        time.sleep(0.2)  # let the last safe-state frames arrive
        notifier.stop()
        writer.stop()
        bus.shutdown()


def _start_plant(spec: str, options: HilOptions, config_file: Path, report_dir: Path) -> subprocess.Popen:
    command = [
        sys.executable, "-m", "firmware_model",
        "--bus", spec, "--mode", options.mode, "--config", str(config_file),
        "--report-json", str(report_dir / "plant.json"),
    ]  # fmt: skip
    if options.dbc:
        command += ["--dbc", str(options.dbc)]
    return subprocess.Popen(command, start_new_session=True, stdin=subprocess.DEVNULL)


def _stop_plant(plant: subprocess.Popen) -> int:
    if plant.poll() is None:
        plant.send_signal(signal.SIGTERM)
        try:
            plant.wait(_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            plant.kill()
            plant.wait()
    return plant.returncode


def run_hil(config: Config, options: HilOptions, *, screen: Any = None, progress: Progress = print) -> dict:
    """Run the system, write DIR/report.json, DIR/bus.log, DIR/traces.csv; return the report."""
    report_dir = Path(options.report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    config_file = report_dir / "config.toml"
    config_file.write_text(render_config(config, "effective configuration of this run"), encoding="utf-8")
    gains = options.gains or config.gains.initial
    previous = {sig: signal.signal(sig, _raise_interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}
    tune: OnlineTuneResult | None = None
    interrupted = None
    started = time.monotonic()
    try:
        with (
            _bus_for(options.bus, progress, config.firmware.hub_priority) as (spec, hub_pid),
            _bus_log(spec, report_dir / "bus.log"),
        ):
            progress(f"bus {spec}, mode {options.mode}, {config.loop.rate_hz:g} Hz")
            plant = _start_plant(spec, options, config_file, report_dir)
            ctx = multiprocessing.get_context("spawn")
            parent, child = ctx.Pipe()
            controller = ctx.Process(
                target=controller_main,
                args=(config, spec, options.mode, gains, child, str(options.dbc) if options.dbc else None),
                name="rtforce-controller",
            )
            controller.start()
            child.close()
            processes = {
                "supervisor": os.getpid(),
                "controller": controller.pid,
                "plant": plant.pid,
                "hub": hub_pid,
            }
            supervisor = Supervisor(config, parent, progress=progress)
            try:
                if options.tune:
                    tune = supervisor.run_tune(options.seed, screen)
                else:
                    supervisor.run_fixed(gains, round(options.duration * config.loop.rate_hz))
            except ControllerGone as gone:
                progress(f"controller stopped: {gone}")
            except _Interrupted as sig:
                interrupted = str(sig)
                progress(f"{interrupted}: stopping")
            with _ignore_signals():
                controller_report = supervisor.stop()
                controller.join(_STOP_TIMEOUT_S)
                if controller.is_alive():
                    controller.kill()
                plant_rc = _stop_plant(plant)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    report = _build_report(
        config, options, spec, supervisor.collected.segments, controller_report, tune, interrupted, plant_rc
    )
    report["processes"] = processes
    report["wall_s"] = time.monotonic() - started
    _write_outputs(report_dir, report, supervisor.collected.segments, config)
    return report


@contextlib.contextmanager
def _ignore_signals() -> Iterator[None]:
    """Shutting down in order must not be cut short by a second Ctrl-C."""
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _concatenate(segments: list[SegmentResult]) -> dict[str, np.ndarray]:
    fields = ("reference", "force", "position", "command", "mode", "fresh")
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
) -> dict:
    traces = _concatenate(segments)
    samples = len(traces["force"])
    tracked = _concatenate([s for s in segments if s.segment.kind in ("run", "evaluate")])
    report: dict[str, Any] = {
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
    report["faults"] = _faults(controller, interrupted, plant_rc)
    report["loop"] = controller.loop if controller else {}
    report["rt_setup"] = controller.rt_setup if controller else {}
    report["missed_measurements"] = int(np.count_nonzero(~traces["fresh"].astype(bool))) if samples else 0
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


def _faults(controller: ControllerReport | None, interrupted: str | None, plant_rc: int) -> list[dict]:
    faults = []
    if controller is None:
        faults.append(
            {"source": "controller", "fault": "no_report", "reason": "the controller sent no report"}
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


def _write_outputs(report_dir: Path, report: dict, segments: list[SegmentResult], config: Config) -> None:
    plant_json = report_dir / "plant.json"
    if plant_json.exists():
        with contextlib.suppress(ValueError, OSError):
            report["plant"] = json.loads(plant_json.read_text())
    (report_dir / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    _write_traces(report_dir / "traces.csv", segments, config.loop.ts)
    if segments:
        _plot(report_dir / "force.png", segments, config)


_TRACE_VALUES = ("reference", "force", "position", "command")


def _write_traces(path: Path, segments: list[SegmentResult], ts: float) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            [
                "sample",
                "time_s",
                "segment",
                "tag",
                "reference",
                "force",
                "position",
                "command",
                "mode",
                "fresh",
            ]
        )
        for seg in segments:
            for i in range(len(seg.force)):
                k = seg.start_sample + i
                writer.writerow(
                    [k, f"{k * ts:.6f}", seg.segment.kind, seg.segment.tag]
                    + [repr(float(getattr(seg, name)[i])) for name in _TRACE_VALUES]
                    + [MODE_NAMES[int(seg.mode[i])], int(bool(seg.fresh[i]))]
                )


def _plot(path: Path, segments: list[SegmentResult], config: Config) -> None:
    from rtforce.plots import plot_response
    from rtforce.simulate import SwarmTraces

    traces = _concatenate(segments)
    plot_response(
        SwarmTraces(
            traces["force"][None, :],
            traces["command"][None, :],
            traces["mode"][None, :],
            traces["reference"],
            np.zeros(1, bool),
            config.loop.ts,
        ),
        path,
        title="HIL run: force as the controller received it",
        band=config.hybrid.band,
    )
