"""``rtforce gateway``: the controller as a long-running service on a configured CAN bus.

Processes: this one (the service: start-up checks, bus log, status file, the supervisor when
configured) and the controller (spawned: :func:`rtforce.controller_process.controller_main`, its
own interpreter and GIL, real-time set-up, never cvxpy). The service's states and the moves
between them are :mod:`rtforce.gateway.lifecycle`'s. No plant emulator: the drive is on the bus.

Start-up, in order, each check printing one line or refusing with one clear message (exit 2):
configuration, safety (no protection off, no limit beyond the drive's rating, unless
``--allow-unsafe``: :mod:`rtforce.gateway.unsafe`), certified gains file (intact, certified for
this configuration), bus present and up, bit rate, the stability gate re-run on the gains (in a
one-shot process, so cvxpy never stays in the service), log folder and status file writable,
real time (the controller reports what :func:`realtime_section` achieved; refused only under
``[gateway] require_rt``).

Running: the controller follows the reference profile with the certified gains and sends its
heartbeat (ControllerStatus) and telemetry at ``[runtime] heartbeat_hz``; this process logs every
frame of the bus (rotating) and rewrites the status file every ``status_interval``.

Stop: SIGTERM or SIGINT -> SIGTERM to the controller (repeated until it answers) -> it commands
0 V and sends ControllerStatus 'safe' (fault user_stop) -> final status, exit 0. A controller
fault (no force frames, the drive's watchdog, bus error) also ends in the safe state, exit 1, for
systemd to restart the service (docs/deployment.md).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import datetime as _dt
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from bus.errors import BusError
from bus.transport import BusSpec, open_listener, parse_bus_spec
from rtforce import __version__
from rtforce.certify import CertifiedGains, load_certified, recheck, recheck_stored
from rtforce.core.bus_auth import authenticated, node_codec, require_authentication
from rtforce.core.config import Config
from rtforce.core.errors import UsageError
from rtforce.gain_memory import GainMemory
from rtforce.gateway.buslog import RotatingBusLog
from rtforce.gateway.checks import check_bitrate, check_socketcan_up
from rtforce.gateway.lifecycle import Lifecycle, State
from rtforce.gateway.monitor import BusMonitor
from rtforce.gateway.status import write_status
from rtforce.gateway.unsafe import unsafe_settings
from rtforce.gateway.windows import WindowPlanner
from rtforce.protocol import ControllerReport, Go, NotStarted, Ready, RealtimeSetup, Refused, Stop

__all__ = ["Gateway", "GatewayPaths", "resolve_paths"]

Progress = Callable[[str], None]
_RT_TIMEOUT_S = 120.0  # spawn + imports + numba compile of the controller, on a slow gateway
_RESIGNAL_S = 0.5
_LAST_FRAMES_S = 10.0  # the most to wait for them (a loaded hub or a slow machine lags)
_CONNECT_RETRY_S = 0.5
EXIT_STOPPED, EXIT_FAULT = 0, 1


@dataclass(frozen=True)
class GatewayPaths:
    config: Path | None
    gains_file: Path
    log_dir: Path
    status_file: Path
    gain_memory: Path | None = None


def resolve_paths(config: Config, config_path: str | Path | None) -> GatewayPaths:
    """[gateway] paths; relative ones are relative to the configuration file's folder."""
    base = Path(config_path).resolve().parent if config_path else Path.cwd()
    gateway = config.gateway

    def where(text: str) -> Path:
        path = Path(text).expanduser()
        return path if path.is_absolute() else base / path

    return GatewayPaths(
        Path(config_path).resolve() if config_path else None,
        where(gateway.gains_file),
        where(gateway.log_dir),
        where(gateway.status_file),
        where(gateway.gain_memory) if gateway.gain_memory else None,
    )


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _normal_priority() -> None:
    """One-shot workers (the gate re-check) leave the service's real-time class, if any."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _in_fresh_process(function: Callable[..., Any], *args: Any) -> Any:
    context = multiprocessing.get_context("spawn")
    try:
        with concurrent.futures.ProcessPoolExecutor(
            1, mp_context=context, initializer=_normal_priority
        ) as pool:
            return pool.submit(function, *args).result()
    except concurrent.futures.process.BrokenProcessPool as err:
        # refusing beats a restart loop: without its answer nothing is certified
        raise UsageError(f"the one-shot {function.__name__} process died ({err}); not starting") from err


def probe_realtime(config: Config) -> dict[str, Any]:
    """What realtime_section achieves with the loop's settings in a process like the controller."""
    from rtforce.controller_process import rt_config_of
    from rtforce.core.runtime import realtime_section

    with realtime_section(rt_config_of(config)) as setup:
        pass
    return setup.to_dict()


class _StoppedEarly(Exception):
    """SIGTERM/SIGINT before the controller started: stop, nothing was sent."""


class Gateway:
    """One service run: ``check()`` then ``run()``; both raise UsageError to refuse (exit 2)."""

    def __init__(
        self,
        config: Config,
        config_path: str | Path | None = None,
        *,
        dbc: str | None = None,
        progress: Progress | None = None,
        allow_unsafe: bool = False,
    ) -> None:
        """``allow_unsafe``: run a configuration :func:`unsafe_settings` objects to (listed in the
        status file as ``unsafe``) instead of refusing it."""
        self.config = config
        self.allow_unsafe = allow_unsafe
        self.unsafe = unsafe_settings(config)
        self.paths = resolve_paths(config, config_path)
        self.dbc = dbc
        self.progress = progress or (lambda line: print(f"rtforce gateway: {line}", flush=True))
        self.checks: list[dict[str, str]] = []
        self.spec: BusSpec | None = None
        self.cert: CertifiedGains | None = None
        self.memory: GainMemory | None = None  # [gateway] gain_memory, read by the start-up check
        self.bus: can.BusABC | None = None
        self.lifecycle = Lifecycle()
        self._started = time.monotonic()
        self._rt: dict[str, Any] | None = None
        self._report: Any = None
        self._faults: list[dict[str, Any]] = []
        self._signal = 0
        self._windows: dict[str, Any] = {"windows": 0}
        self._controller_pid: int | None = None
        self._gate_passed = False
        self._ready = False  # the controller said its loop starts
        self._log_complete: bool | None = None  # at the end: the log holds every frame it sent

    # ------------------------------------------------------------------ checks
    def _passed(self, name: str, detail: str) -> None:
        self.checks.append({"check": name, "result": detail})
        self.progress(f"{name}: {detail}")

    def check(self, *, probe_rt: bool = False) -> None:
        """Every start-up check that needs no controller; ``probe_rt`` adds the real-time probe."""
        self._static_checks()
        self._gate_check()
        self._check_outputs()
        if probe_rt:
            setup = _in_fresh_process(probe_realtime, self.config)
            self._passed("real time", setup["describe"])

    def _static_checks(self) -> None:
        """The quick ones: configuration, gains file, bus; opens the service's bus connection."""
        self.spec = self._check_config()
        self._check_safety()
        self.cert = load_certified(self.paths.gains_file)
        self.cert.check_for(self.config)
        mass, spring, damper = self.cert.gains
        self._passed(
            "gains",
            f"M={mass:g} K={spring:g} B={damper:g} from {self.paths.gains_file}: certificate intact "
            f"({self.cert.hash[:19]}), certified for this configuration",
        )
        if self.paths.gain_memory is not None:
            self._check_gain_memory(self.paths.gain_memory)
        self.bus = self._check_bus(self.spec)

    def _check_gain_memory(self, path: Path) -> None:
        """Every entry of the gain memory certified for its own interval (UsageError otherwise)."""
        from rtforce.gain_memory import load_memory

        memory = self.memory = load_memory(path)
        intervals = ", ".join(f"[{e.k_lo:g}, {e.k_hi:g}]" for e in memory.entries) or "none"
        prior = memory.recall(self.config.model.k_env)
        at_prior = "none" if prior is None else "M={:g} K={:g} B={:g}".format(*prior.gains)
        self._passed(
            "gain memory",
            f"{path}: {len(memory.entries)} entries certified over {intervals} N/rad; "
            f"at the prior k_env {self.config.model.k_env:g}: {at_prior}",
        )

    def _gate_check(self) -> None:
        """The stability gate re-run on the gains: the certificate store's matrices for them proved
        again here (:func:`recheck_stored`; no cvxpy, no second interpreter: a restart re-checks in
        milliseconds), or, when none prove them, solved in a one-shot process (:func:`recheck`), so
        that cvxpy never stays in the service."""
        gains = self.cert.gains
        verdict = recheck_stored(self.config, gains) or _in_fresh_process(recheck, self.config, gains)
        if not verdict["accepted"]:
            raise UsageError(
                f"gains {self.paths.gains_file}: the stability gate rejects them now: {verdict['reason']}"
            )
        self._passed(
            "gate re-check",
            f"certified (||S||inf <= {verdict['gamma']:.4f}, "
            f"modulus margin >= {verdict['modulus_margin']:.4f}; {verdict['certificate_source']}, "
            f"{verdict['check_ms']:.0f} ms)",
        )
        self._gate_passed = True

    def _check_config(self) -> BusSpec:
        where = self.paths.config or "defaults"
        try:
            spec = parse_bus_spec(self.config.gateway.bus)
        except BusError as err:
            raise UsageError(f"[gateway] bus: {err}") from err
        if spec.interface == "auto":
            raise UsageError("[gateway] bus: name the bus (socketcan:can0, socketcan:vcan0, ...), not auto")
        if spec.interface == "virtual":
            raise UsageError(
                "[gateway] bus: virtual: is in-process only; the gateway needs a bus the drive shares "
                "(socketcan:can0, ...)"
            )
        self._passed("config", f"{where}: valid; bus {spec}, {self.config.loop.rate_hz:g} Hz")
        self._passed("authentication", self._check_authentication())
        return spec

    def _check_authentication(self) -> str:
        """``[gateway] require_authentication`` met, and the key file private and readable."""
        require_authentication(self.config)
        if not authenticated(self.config):
            return "none (E2E only)"
        node_codec(self.config)  # loads the key: ConfigError when missing or not 0600
        return f"secoc (AES-CMAC, 64-bit freshness, CAN FD), key {self.config.bus.key_file}"

    def _check_safety(self) -> None:
        """Protections on and limits within the drive's rating, unless --allow-unsafe."""
        if not self.unsafe:
            self._passed("safety", "hybrid layer on, limits within the drive's rating, every safety stop on")
        elif not self.allow_unsafe:
            raise UsageError(
                f"unsafe configuration: {'; '.join(self.unsafe)} (--allow-unsafe runs it anyway, "
                "and the status file lists it)"
            )
        else:
            self._passed("safety", f"UNSAFE, allowed by --allow-unsafe: {'; '.join(self.unsafe)}")

    def _check_bus(self, spec: BusSpec) -> can.BusABC:
        gateway = self.config.gateway
        if spec.interface == "socketcan":
            name, bitrate = spec.channel, gateway.bitrate
            self._passed("bus", self._retry(gateway.bus_wait, lambda: check_socketcan_up(name, bitrate)))
            self._passed("bit rate", check_bitrate(spec.channel, gateway.bitrate))
            return self._open(spec)
        bus = self._retry(gateway.bus_wait, lambda: self._open(spec))
        self._passed("bus", f"{spec} opened")
        self._passed("bit rate", f"not reported by the {spec.interface} interface (not checked)")
        return bus

    def _retry(self, wait_s: float, attempt: Callable[[], Any]) -> Any:
        """``attempt()`` until it passes, for up to ``wait_s`` ([gateway] bus_wait); a signal ends
        the wait (a stop, not a refusal)."""
        deadline = time.monotonic() + wait_s
        while True:
            try:
                return attempt()
            except UsageError as err:
                if self._signal:
                    raise _StoppedEarly from None
                if time.monotonic() >= deadline:
                    raise UsageError(
                        f"{err} (after waiting {wait_s:g} s)" if wait_s > 0 else str(err)
                    ) from None
            time.sleep(_CONNECT_RETRY_S)

    def _open(self, spec: BusSpec) -> can.BusABC:
        try:
            return open_listener(spec)  # the service only listens: its controller sends
        except BusError as err:
            raise UsageError(f"bus {spec}: {err}") from err

    def _check_outputs(self) -> None:
        """Both folders writable (a probe file each; a running service's status file is left alone)."""
        paths = self.paths
        for key, folder in (("log_dir", paths.log_dir), ("status_file", paths.status_file.parent)):
            try:
                folder.mkdir(parents=True, exist_ok=True)
                probe = folder / f".rtforce-write-test-{os.getpid()}"
                probe.write_text("")
                probe.unlink()
            except OSError as err:
                raise UsageError(f"[gateway] {key}: {folder} is not writable: {err.strerror}") from None
        self._passed(
            "outputs", f"bus log {paths.log_dir / self.config.gateway.log_name}, status {paths.status_file}"
        )

    # ------------------------------------------------------------------ status
    def _status(
        self, monitor: BusMonitor | None = None, buslog: RotatingBusLog | None = None
    ) -> dict[str, Any]:
        seen = monitor.snapshot() if monitor else {}
        heartbeat = seen.get("controller")
        cert = self.cert
        payload: dict[str, Any] = {
            "service": "rtforce gateway",
            "version": __version__,
            "state": self.lifecycle.state.value,
            "updated_utc": _utc_now(),
            "uptime_s": round(time.monotonic() - self._started, 3),
            "pid": os.getpid(),
            "controller_pid": self._controller_pid,
            "config": str(self.paths.config) if self.paths.config else None,
            "bus": str(self.spec) if self.spec else self.config.gateway.bus,
            "rate_hz": self.config.loop.rate_hz,
            "unsafe": self.unsafe if self.allow_unsafe else [],
            "cycles": heartbeat["cycle_count"] if heartbeat else 0,
            "gains": None
            if cert is None
            else {
                **dict(zip(("mass", "spring", "damper"), cert.gains, strict=True)),
                "file": str(cert.path),
                "hash": cert.hash,
                "certified_for": {k: cert.certified_for.get(k) for k in ("rate_hz", "k_env", "plant_model")},
            },
            "heartbeat": heartbeat,
            "telemetry": seen.get("telemetry"),
            "estimate": seen.get("estimate"),
            "drive": seen.get("drive"),
            "last_command": seen.get("last_command"),
            "frames": seen.get("frames"),
            "faults": self._current_faults(seen),
            "rt_setup": self._rt,
            "checks": self.checks,
        }
        if buslog is not None:
            payload["logs"] = {
                "dir": str(buslog.folder),
                "current": str(buslog.current),
                "rotations": buslog.rotations,
                "deleted": buslog.deleted,
                "files": buslog.kept,
                "has_every_controller_frame": self._log_complete,
            }
        if self.config.gateway.supervisor:
            payload["supervisor"] = self._windows
        if self._report is not None:
            report = self._report
            payload["cycles"] = report.cycles
            payload["exit"] = {
                "fault": report.fault,
                "reason": report.exit_reason,
                "cycles": report.cycles,
                "frames": report.frames,
                "loop": report.loop,
                "rt_setup": report.rt_setup,
                "last_cycles": report.last_cycles,
            }
        return payload

    def _current_faults(self, seen: dict[str, Any]) -> list[dict[str, Any]]:
        faults = list(self._faults)
        heartbeat, drive = seen.get("controller"), seen.get("drive")
        if heartbeat and heartbeat["fault_code"] != "none":
            faults.append({"source": "controller", "fault": heartbeat["fault_code"], "reason": "heartbeat"})
        if drive and drive["watchdog_tripped"]:
            faults.append({"source": "drive", "fault": "watchdog_tripped", "reason": "PlantStatus"})
        stale_s = max(1.0, 3.0 / self.config.runtime.heartbeat_hz)  # three heartbeats missed
        if heartbeat and self.lifecycle.state is State.RUNNING and heartbeat["age_s"] > stale_s:
            faults.append(
                {"source": "controller", "fault": "heartbeat_stale", "reason": f"{heartbeat['age_s']:.1f} s"}
            )
        return faults

    def _write_status(self, monitor: BusMonitor | None = None, buslog: RotatingBusLog | None = None) -> None:
        write_status(self.paths.status_file, self._status(monitor, buslog))

    # --------------------------------------------------------------------- run
    def _on_signal(self, signum: int, _frame: object) -> None:
        self._signal = signum

    def run(self) -> int:
        """Run until SIGTERM/SIGINT or a controller fault; 0 stopped, 1 fault; UsageError to refuse.

        The controller is spawned once the quick checks passed and compiles its law while the gate
        re-check runs; it starts its loop only when told to (`Go`), after every check passed.
        """
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            try:
                if self.bus is None:
                    self._static_checks()
                if self._signal:
                    raise _StoppedEarly
            except _StoppedEarly:
                self.lifecycle.transition(State.STOPPED)
                self.progress("stopped before the controller started")
                if self.bus is not None:
                    self.bus.shutdown()
                return EXIT_STOPPED
            return self._run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _run(self) -> int:
        gateway = self.config.gateway
        context = multiprocessing.get_context("spawn")
        link, child = context.Pipe()
        from rtforce.controller_process import controller_main

        process = context.Process(
            target=controller_main,
            args=(self.config, str(self.spec), child),
            kwargs={
                "gains": self.cert.gains,
                "dbc": self.dbc,
                "plan_from_link": gateway.supervisor,
                "handshake": True,
                "parent_pid": os.getpid(),
            },
            name="rtforce-controller",
        )
        self.lifecycle.transition(State.STARTING)
        outputs: tuple[Any, ...] = (None, None, None)
        refused = None
        try:
            process.start()
            child.close()
            self._controller_pid = process.pid
            try:
                if not self._gate_passed:
                    self._gate_check()
                self._check_outputs()
                self._write_status()
            except UsageError as err:
                refused = str(err)
            if refused is not None or self._signal:
                with contextlib.suppress(BrokenPipeError, OSError):
                    link.send(Stop("aborted before the start"))
                process.join(1.0)
                if process.is_alive():  # still compiling: it has not sent a single frame
                    process.kill()
                if refused is None:
                    self.lifecycle.transition(State.STOPPED)
                    self.progress("stopped before the controller started")
            else:
                outputs = self._start_logging()
                link.send(Go())
                refused = self._serve(process, link, outputs[1], outputs[0])
        finally:
            self._shut_down(process, *outputs)
        if refused is not None:
            raise UsageError(refused)
        return self._exit_code()

    def _start_logging(self) -> tuple[RotatingBusLog, BusMonitor, can.Notifier]:
        gateway = self.config.gateway
        buslog = RotatingBusLog(
            self.paths.log_dir,
            gateway.log_name,
            max_bytes=gateway.log_max_bytes,
            count=gateway.log_count,
            channel=self.spec.channel.rsplit("/", 1)[-1] or "can0",
        )
        monitor = BusMonitor(node_codec(self.config))
        return buslog, monitor, can.Notifier(self.bus, [buslog, monitor], timeout=0.1)

    def _serve(self, process, link, monitor: BusMonitor, buslog: RotatingBusLog) -> str | None:
        """The service loop; returns a refusal message, or None once the controller has ended."""
        interval = self.config.gateway.status_interval
        next_status = time.monotonic()
        rt_deadline = time.monotonic() + _RT_TIMEOUT_S
        stop_since = last_signal = None
        supervisor = (
            WindowPlanner(self.config, self.cert.gains, link, self.memory)
            if self.config.gateway.supervisor
            else None
        )
        if supervisor is not None:
            supervisor.fill()
        while True:
            now = time.monotonic()
            if link.poll(max(0.0, min(next_status - now, 0.05))):
                try:
                    message = link.recv()
                except (EOFError, OSError):  # the controller is gone without a report
                    process.join(2.0)
                    self._controller_gone(process)
                    return None
                outcome = self._handle(message, supervisor)
                if outcome is not None:
                    return outcome if outcome != "done" else None
            now = time.monotonic()
            if self._rt is None and now > rt_deadline:
                self._faults.append(
                    {
                        "source": "controller",
                        "fault": "no_start",
                        "reason": f"not started in {_RT_TIMEOUT_S:g} s",
                    }
                )
                return None
            if self._signal and stop_since is None:
                stop_since = now
                if not self.lifecycle.ended:
                    self.lifecycle.transition(State.STOPPING)
                self.progress(
                    f"{signal.Signals(self._signal).name}: stopping the controller into the safe state"
                )
            if stop_since is not None:
                if last_signal is None or now - last_signal >= _RESIGNAL_S:
                    with contextlib.suppress(ProcessLookupError):
                        if process.pid:
                            os.kill(process.pid, signal.SIGTERM)
                    last_signal = now
                if now - stop_since > self.config.gateway.stop_timeout:
                    self._faults.append(
                        {
                            "source": "gateway",
                            "fault": "stop_timeout",
                            "reason": "no safe-state report in time",
                        }
                    )
                    return None
            if not process.is_alive() and not link.poll(0):
                self._controller_gone(process)
                return None
            if now >= next_status:
                self._write_status_while_running(monitor, buslog)
                next_status = max(next_status + interval, now)

    def _write_status_while_running(self, monitor: BusMonitor, buslog: RotatingBusLog) -> None:
        """A status file that cannot be written is a fault to report, not a reason to stop."""
        try:
            self._write_status(monitor, buslog)
        except OSError as err:
            if not any(fault["fault"] == "status_file" for fault in self._faults):
                self._faults.append({"source": "gateway", "fault": "status_file", "reason": str(err)})
                print(f"rtforce gateway: cannot write the status file: {err}", file=sys.stderr, flush=True)

    def _controller_gone(self, process) -> None:
        if self._signal and process.exitcode == -signal.SIGTERM and not self._ready:
            # SIGTERM came while it was still starting: it never sent a command
            if not self.lifecycle.ended:
                self.lifecycle.transition(State.STOPPED)
            return
        self._faults.append(
            {"source": "controller", "fault": "died", "reason": f"exit code {process.exitcode}"}
        )

    def _handle(self, message: Any, supervisor: WindowPlanner | None) -> str | None:
        """One message from the controller; 'done' at its end, a refusal message, or None."""
        if isinstance(message, RealtimeSetup):
            self._rt = message.setup
            self._passed("real time", self._rt["describe"])
        elif isinstance(message, Refused):
            self.lifecycle.transition(State.REFUSED)
            return message.reason
        elif isinstance(message, NotStarted):
            self.lifecycle.transition(State.STOPPED)
            self.progress(message.reason)
            return "done"
        elif isinstance(message, Ready):
            if self.lifecycle.state is not State.STOPPING:  # a stop asked for meanwhile still holds
                self.lifecycle.transition(State.RUNNING)
            self._ready = True
            self.progress(
                f"running: controller pid {message.pid}, {self.config.loop.rate_hz:g} Hz on {self.spec}; "
                f"status {self.paths.status_file}"
            )
        elif isinstance(message, ControllerReport):
            self._report = message
            return "done"
        elif supervisor is not None:
            self._windows = supervisor.scored(message)
        return None

    def _shut_down(self, process, buslog, monitor, notifier) -> None:
        if notifier is not None and self._report is not None:
            # log up to the controller's last frame (its final heartbeat), not the plant's frames
            # while the controller process exits; the bus connection may lag behind the bus, and
            # on a slow machine its socket may even drop frames (then the final heartbeat ends it)
            sent = int(self._report.frames.get("sent", 0))
            deadline = time.monotonic() + _LAST_FRAMES_S
            while monitor.controller_frames < sent and time.monotonic() < deadline:
                if monitor.final_status.wait(0.02):
                    break
            self._log_complete = monitor.controller_frames >= sent
            self._stop_logging(notifier, buslog)
        if process.pid is not None:
            if self._report is None and process.is_alive() and not self._signal:
                # we are leaving without its report (an error here): it stops into the safe state
                with contextlib.suppress(ProcessLookupError):
                    os.kill(process.pid, signal.SIGTERM)
            timed_out = any(fault["fault"] == "stop_timeout" for fault in self._faults)
            process.join(0.0 if timed_out else self.config.gateway.stop_timeout)
            if process.is_alive() and not timed_out:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(process.pid, signal.SIGTERM)
                process.join(self.config.gateway.stop_timeout)
            if process.is_alive():
                process.kill()
                process.join(5.0)
        if notifier is not None and self._report is None:
            time.sleep(0.3)  # whatever the controller still sent
            self._stop_logging(notifier, buslog)
        self.bus.shutdown()
        report = self._report
        if report is not None:
            self.lifecycle.transition(State.STOPPED if report.fault in ("none", "user_stop") else State.SAFE)
        elif not self.lifecycle.ended:
            self.lifecycle.transition(State.FAILED)
        if report is not None:
            self.progress(
                f"{self.lifecycle.state.value}: {report.cycles} cycles, {report.fault}: "
                f"{report.exit_reason}; 0 V commanded"
            )
        with contextlib.suppress(OSError):
            self._write_status(monitor, buslog)

    @staticmethod
    def _stop_logging(notifier: can.Notifier, buslog: RotatingBusLog) -> None:
        time.sleep(0.05)
        notifier.stop()
        buslog.stop()

    def _exit_code(self) -> int:
        report = self._report
        if report is None:
            if self.lifecycle.state is State.STOPPED and not self._faults:
                return EXIT_STOPPED
            for fault in self._faults:
                print(
                    f"rtforce gateway: {fault['source']}: {fault['fault']}: {fault['reason']}",
                    file=sys.stderr,
                )
            return EXIT_FAULT
        if report.fault == "user_stop" or (report.fault == "none" and self._signal):
            return EXIT_STOPPED
        print(
            f"rtforce gateway: safe state after {report.cycles} cycles: {report.fault}: {report.exit_reason}",
            file=sys.stderr,
        )
        return EXIT_FAULT
