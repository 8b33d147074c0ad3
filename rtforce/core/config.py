"""Configuration: one TOML file, sections of frozen dataclasses, every value validated.

Defaults are documented in ``rtforce/default.toml`` (the file ``rtforce config --defaults``
prints). Loading is strict: an unknown section or key, a wrong type or a value out of range
raises :class:`ConfigError` naming the field, e.g. ``[pso] particles: must be >= 2, got 1``.
"""

from __future__ import annotations

import math
import os
import stat
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from rtforce.core.dbc_facts import SignalFacts, signal_facts
from rtforce.core.errors import ConfigError

__all__ = [
    "GAIN_BOUNDS",
    "MAX_CONFIG_BYTES",
    "Config",
    "ConfigError",
    "gains_problem",
    "load_config",
    "parse_config",
]

Check = Callable[[Any], str | None]

# what the frames of bus/rtforce.dbc carry: the wire quantization defaults and range limits
_FORCE_FRAME = signal_facts("ForceMeasurement", "force")
_POSITION_FRAME = signal_facts("ForceMeasurement", "position")
_COMMAND_FRAME = signal_facts("VoltageCommand", "voltage_cmd")
_GAIN_FRAMES = tuple(signal_facts("ControllerTelemetry", name) for name in ("mass", "spring", "damper"))

#: Hard bounds of the impedance gains (M kg, K N/m, B N s/m): the ranges the ControllerTelemetry
#: frame carries, so every gain the controller runs can be reported on the wire.
GAIN_BOUNDS: tuple[tuple[float, float], ...] = tuple((f.minimum, f.maximum) for f in _GAIN_FRAMES)
_GAIN_NAMES = ("M", "K", "B")

#: Largest configuration file read (bytes).
MAX_CONFIG_BYTES = 2**20


def _range(lo: float | None = None, hi: float | None = None, *, open_lo: bool = False) -> Check:
    def check(value: Any) -> str | None:
        if isinstance(value, float) and not math.isfinite(value):
            return "must be finite"
        if lo is not None and (value <= lo if open_lo else value < lo):
            return f"must be {'>' if open_lo else '>='} {lo}"
        if hi is not None and value > hi:
            return f"must be <= {hi}"
        return None

    return check


def _wire(facts: SignalFacts, frame: str, lo: float | None = None, *, open_lo: bool = False) -> Check:
    """A range check whose upper bound is the largest magnitude ``frame`` carries both ways (the
    values it bounds are +- limits or steps); the problem names the frame's range."""
    reach = min(facts.maximum, -facts.minimum) if facts.minimum < 0 else facts.maximum
    in_range = _range(lo, reach, open_lo=open_lo)

    def check(value: Any) -> str | None:
        problem = in_range(value)
        if problem and isinstance(value, float) and math.isfinite(value) and value > reach:
            return f"{problem} (the {frame} frame carries {facts.minimum:g}..{facts.maximum:g} {facts.unit})"
        return problem

    return check


def gains_problem(gains: tuple[float, ...]) -> str | None:
    """Why ``(M, K, B)`` are no gains the controller may run (finite, > 0, within GAIN_BOUNDS), or None."""
    if len(gains) != 3 or not all(isinstance(g, float | int) and math.isfinite(g) and g > 0 for g in gains):
        return "M, K, B must be finite and > 0"
    for name, value, (lo, hi) in zip(_GAIN_NAMES, gains, GAIN_BOUNDS, strict=True):
        if not lo <= value <= hi:
            return f"{name} = {value:g} is outside [{lo:g}, {hi:g}] (the ControllerTelemetry frame's range)"
    return None


def _gain_range(index: int) -> Check:
    lo, hi = GAIN_BOUNDS[index]

    def check(value: tuple[float, float]) -> str | None:
        problem = _interval(value)
        if problem:
            return problem
        if value[0] < lo or value[1] > hi:
            return f"must lie within [{lo:g}, {hi:g}] (the ControllerTelemetry frame's range)"
        return None

    return check


def _choice(*options: str) -> Check:
    return lambda value: None if value in options else f"must be one of {list(options)}"


def _spec(default: Any, check: Check | None = None, doc: str = "") -> Any:
    return field(default=default, metadata={"check": check, "doc": doc})


def _interval(value: tuple[float, float]) -> str | None:
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        return "must be [low, high] with 0 < low < high"
    return None


def _schedule(value: tuple[tuple[float, float], ...]) -> str | None:
    times = [t for t, _ in value]
    if any(not math.isfinite(t) or t < 0 for t in times) or times != sorted(times):
        return "times must be finite, >= 0 and increasing"
    if any(not (math.isfinite(k) and k > 0) for _, k in value):
        return "stiffness values must be finite and > 0"
    return None


def _steps(value: tuple[tuple[float, float], ...]) -> str | None:
    if not value:
        return "needs at least one [time, force] step"
    times = [t for t, _ in value]
    if times[0] != 0.0 or times != sorted(set(times)):
        return "times must start at 0 and strictly increase"
    if any(not math.isfinite(f) for _, f in value):
        return "forces must be finite"
    return None


def _auto_or_command(value: Any) -> str | None:
    if value == "auto":
        return None
    if not (isinstance(value, float) and math.isfinite(value) and value > 0):
        return 'must be "auto" or a number > 0'
    return _wire(_COMMAND_FRAME, "VoltageCommand")(value)


def _nonempty(value: str) -> str | None:
    return None if value.strip() else "must not be empty"


_LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".txt")  # those can.SizedRotatingLogger rotates


def _log_name(value: str) -> str | None:
    if not value or "/" in value or value.startswith("."):
        return "must be a plain file name such as bus.log"
    if not value.lower().endswith(_LOG_SUFFIXES):
        return f"must end in one of {list(_LOG_SUFFIXES)} (the suffix picks the format)"
    return None


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = _spec(1000.0, _range(10.0, 20000.0), "controller sample rate (Hz)")

    @property
    def ts(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class PlantConfig:
    model: str = _spec("eq8", _choice("eq8", "table1"), "eq8 = paper's eq. (8); table1 = Table 1")
    k_env: float = _spec(1000.0, _range(1e-3, 1e9), "true spring stiffness, emulator only (N/rad)")
    k_env_schedule: tuple[tuple[float, float], ...] = _spec(
        (), _schedule, "[[t_s, k_env], ...] true stiffness changes during a run, emulator only"
    )


@dataclass(frozen=True)
class ModelConfig:
    """What the controller believes about the environment; ``[plant]`` is the emulator's truth."""

    k_env: float = _spec(1000.0, _range(1e-3, 1e9), "prior spring stiffness the controller assumes (N/rad)")
    k_env_range: tuple[float, float] = _spec(
        (200.0, 5000.0), _interval, "[low, high] stiffness the product promises to handle (N/rad)"
    )
    estimator_memory: float = _spec(
        0.1, _range(0.0, 60.0, open_lo=True), "forgetting time constant of the stiffness estimate (s)"
    )
    trust_rel_std: float = _spec(
        0.01, _range(0.0, 1.0, open_lo=True), "estimate trusted once its std / estimate is below this"
    )


@dataclass(frozen=True)
class AdaptConfig:
    """How the adapter refines re-tuned gains on the live loop (docs/adaptation.md)."""

    refine_windows: int = _spec(
        4, _range(0, 1000), "windows of online PSO after a re-tune, one certified particle each (0: off)"
    )
    refine_spread: float = _spec(
        0.25, _range(0.0, 1.0, open_lo=True), "refining box: each re-tuned gain x (1 -/+ this)"
    )
    refine_after_recall: bool = _spec(False, None, "refine recalled gains on the loop too")
    drift: float = _spec(
        0.3, _range(0.0, 100.0, open_lo=True), "a window's fitness this share above the gains' best: a change"
    )


@dataclass(frozen=True)
class SensorConfig:
    force_noise_std: float = _spec(
        0.0,
        _wire(_FORCE_FRAME, "ForceMeasurement", 0.0),
        "force sensor noise, standard deviation (N); at most the ForceMeasurement frame's range",
    )
    force_resolution: float = _spec(
        _FORCE_FRAME.scale,
        _wire(_FORCE_FRAME, "ForceMeasurement", 0.0),
        "force quantization step (N); 0 = none; default: the ForceMeasurement frame's step",
    )
    position_resolution: float = _spec(
        _POSITION_FRAME.scale,
        _wire(_POSITION_FRAME, "ForceMeasurement", 0.0),
        "encoder quantization step (rad); default: the ForceMeasurement frame's step",
    )
    seed: int = _spec(0, _range(0), "seed of the sensor noise")


@dataclass(frozen=True)
class DriveConfig:
    voltage_limit: float = _spec(
        12.0,
        _wire(_COMMAND_FRAME, "VoltageCommand", 0.0, open_lo=True),
        "+-V at the drive (V); at most the VoltageCommand frame's range",
    )
    rated_voltage: float = _spec(
        12.0,
        _wire(_COMMAND_FRAME, "VoltageCommand", 0.0, open_lo=True),
        "the drive's rated voltage (V); rtforce gateway calls a voltage_limit above it unsafe",
    )
    slew_rate: float = _spec(0.0, _range(0.0), "max voltage change (V/s); 0 = unlimited")
    command_resolution: float = _spec(
        _COMMAND_FRAME.scale,
        _wire(_COMMAND_FRAME, "VoltageCommand", 0.0),
        "voltage command quantization (V); 0 = none; default: the VoltageCommand frame's step",
    )


@dataclass(frozen=True)
class PiConfig:
    kp: float = _spec(28.5, _range(0.0, open_lo=True), "proportional gain (V/rad)")
    ki: float = _spec(7.0, _range(0.0), "integral gain (V/(rad s))")
    tracking_time: float = _spec(0.005, _range(0.0, open_lo=True), "anti-windup time constant (s)")


@dataclass(frozen=True)
class HybridConfig:
    enabled: bool = _spec(True, None, "bang-bang safety layer on/off")
    band: float = _spec(2.0, _range(0.0, open_lo=True), "force error band +-band (N)")
    margin: float = _spec(0.25, _range(0.0), "predicted error must stay inside band - margin (N)")
    bang_bang_voltage: float | str = _spec(
        "auto", _auto_or_command, 'V of the bang-bang; "auto" = moves the force band/2 per sample'
    )
    handover: str = _spec(
        "hold",
        _choice("hold", "track"),
        'while bang-bang acts: "hold" the adaptive law at the plant (bumpless hand-back); "track" = '
        "it runs on, its integrator tracking the applied command (the paper's pseudo-code)",
    )


@dataclass(frozen=True)
class ReferenceConfig:
    window: float = _spec(2.0, _range(0.0, open_lo=True), "evaluation window / profile period (s)")
    steps: tuple[tuple[float, float], ...] = _spec(
        ((0.0, 0.0), (0.1, 10.0), (1.0, 5.0), (1.6, 0.0)),
        _steps,
        "[[t_s, force_N], ...] piecewise-constant force reference within one window",
    )


@dataclass(frozen=True)
class FitnessConfig:
    w1: float = _spec(1.0, _range(0.0), "weight of ISE = sum e^2 (N^2)")
    w2: float = _spec(1000.0, _range(0.0), "weight of SD of e (N)")
    divergence_force: float = _spec(
        200.0, _wire(_FORCE_FRAME, "ForceMeasurement", 0.0, open_lo=True), "|F| above this = diverged (N)"
    )
    penalty: float = _spec(1e9, _range(0.0, open_lo=True), "fitness of a diverged or rejected particle")


@dataclass(frozen=True)
class PsoConfig:
    particles: int = _spec(24, _range(2, 10000), "swarm size")
    iterations: int = _spec(20, _range(1, 10000), "iterations")
    c1: float = _spec(2.1, _range(0.0), "cognitive acceleration")
    c2: float = _spec(2.1, _range(0.0), "social acceleration")
    inertia_start: float = _spec(0.9, _range(0.0, 2.0), "inertia weight at the first iteration")
    inertia_end: float = _spec(0.6, _range(0.0, 2.0), "inertia weight at the last iteration")
    velocity_divisor: float = _spec(2.0, _range(0.0, open_lo=True), "v_max = range / divisor")
    mass: tuple[float, float] = _spec((0.01, 20.0), _gain_range(0), "range of M (kg)")
    spring: tuple[float, float] = _spec((0.01, 20.0), _gain_range(1), "range of K (N/m)")
    damper: tuple[float, float] = _spec((1.0, 700.0), _gain_range(2), "range of B (N s/m)")
    seed: int = _spec(1, _range(0), "random seed")
    evaluation: str = _spec(
        "chained",
        _choice("chained", "from_rest"),
        "chained: windows back to back, as the paper's online learning; from_rest: each from rest",
    )
    settle: float = _spec(0.5, _range(0.0), "online from_rest: seconds at 0 N under the incumbent gains")


@dataclass(frozen=True)
class GainsConfig:
    initial: tuple[float, float, float] = _spec(
        (0.01, 0.1, 9.263), None, "[M, K, B] used before tuning (the paper's optimum)"
    )


@dataclass(frozen=True)
class GateConfig:
    decay_rate: float = _spec(
        0.1, _range(0.0), "certified decay rate sigma (1/s): rho = exp(-sigma ts); must be < Ki/Kp"
    )
    min_modulus_margin: float = _spec(
        0.25, _range(0.0, 1.0), "min |1 + L_F| = 1/||S||inf at the force measurement (0.25: GM >= 1.33)"
    )
    lmi_margin: float = _spec(1e-3, _range(0.0, open_lo=True), "eps in A'PA - rho^2 P <= -eps I, P >= I")
    solver: str = _spec("clarabel", _choice("clarabel", "scs"), "cvxpy solver of the certificates")
    fallback_solver: str = _spec(
        "scs", _choice("scs", "clarabel", "none"), "tried when the first gives no decisive answer"
    )


@dataclass(frozen=True)
class RuntimeConfig:
    force_timeout_periods: int = _spec(
        10, _range(1, 1000), "consecutive cycles without a new force frame -> safe state (each sends 0 V)"
    )
    lockstep_timeout: float = _spec(
        2.0, _range(0.0, 60.0, open_lo=True), "lockstep: max wait for a frame (s)"
    )
    lockstep_retry: float = _spec(
        0.01, _range(0.0, 60.0, open_lo=True), "lockstep: re-send the same command frame after this (s)"
    )
    phase_offset: float = _spec(0.1, _range(0.0, 0.9), "wake this fraction of a period after force arrives")
    frame_grace: float = _spec(
        0.5, _range(0.0, 0.9), "no new force frame at the wake: wait this share of a period"
    )
    spin_us: float = _spec(200.0, _range(0.0, 5000.0), "busy-wait before each deadline (us)")
    heartbeat_hz: float = _spec(10.0, _range(0.1, 1000.0), "status and telemetry frame rate (Hz)")
    sched_fifo: bool = _spec(True, None, "try SCHED_FIFO for the loop (reported when not allowed)")
    priority: int = _spec(80, _range(1, 99), "SCHED_FIFO priority")
    cpus: tuple[int, ...] = _spec((), None, "CPU affinity of the loop; [] = leave as is")
    lock_memory: bool = _spec(True, None, "mlockall the loop's memory")


@dataclass(frozen=True)
class SafetyConfig:
    """The controller's checks on what it receives (docs/safety.md); each trip -> safe state."""

    force_limit: float = _spec(
        100.0,
        _wire(_FORCE_FRAME, "ForceMeasurement", 0.0, open_lo=True),
        "|force reading| above this (N) -> sensor_fault; at most the ForceMeasurement frame's range",
    )
    stuck_cycles: int = _spec(
        3, _range(1, 100000), "force reading unchanged for this many fresh cycles while the commands..."
    )
    stuck_motion: float = _spec(
        0.1,
        _range(0.0, open_lo=True),
        "...should have moved it this much (N, at the envelope's softest spring) -> sensor_fault",
    )
    band_excursion: float = _spec(
        0.25,
        _range(0.0),
        "once in the band for a reference value, |error| beyond band + this (N) -> stop; 0 off",
    )
    comm_quality_window: int = _spec(100, _range(1, 100000), "cycles over which comm_quality_min counts")
    comm_quality_min: float = _spec(
        0.6, _range(0.0, 1.0), "share of cycles with a fresh valid force frame below which -> comm_quality"
    )


@dataclass(frozen=True)
class FirmwareConfig:
    watchdog_periods: int = _spec(
        10, _range(1, 1000), "drive periods without a valid command -> 0 V, latched fault"
    )
    missing_command: str = _spec(
        "zero",
        _choice("zero", "hold"),
        "a tick without a new valid command: zero = 0 V for it (holds the force); hold = the last again",
    )
    heartbeat_hz: float = _spec(10.0, _range(0.1, 1000.0), "PlantStatus frame rate (Hz)")
    priority: int = _spec(75, _range(1, 99), "SCHED_FIFO priority of the emulator in real time")
    hub_priority: int = _spec(85, _range(1, 99), "SCHED_FIFO priority of the local hub (it never spins)")
    force_limit: float = _spec(
        120.0,
        _wire(_FORCE_FRAME, "ForceMeasurement", 0.0, open_lo=True),
        "the drive's own limit: |force| above this (N) -> 0 V, latched until the controller arms again",
    )


@dataclass(frozen=True)
class BusConfig:
    """Frame authentication on the bus (docs/frames.md, "Authenticated frames")."""

    authentication: str = _spec(
        "none", _choice("none", "secoc"), "none = E2E only; secoc = AES-CMAC and 64-bit freshness on CAN FD"
    )
    key_file: str = _spec("", None, "secoc: file with the hex AES key, mode 0600; relative: from the cwd")
    freshness_window: float = _spec(
        5.0, _range(0.0, 3600.0, open_lo=True), "secoc: max age of a message's first frame (s)"
    )


@dataclass(frozen=True)
class GatewayConfig:
    """``rtforce gateway``: the controller as a service on a real bus (docs/deployment.md)."""

    bus: str = _spec(
        "socketcan:can0", _nonempty, "bus spec: socketcan:can0, socketcan:vcan0, INTERFACE:CHANNEL"
    )
    bitrate: int = _spec(500000, _range(0, 8_000_000), "bit rate the interface must report (bit/s); 0 = any")
    bus_wait: float = _spec(0.0, _range(0.0, 600.0), "start-up: wait this long for the bus to be up (s)")
    gains_file: str = _spec(
        "gains.json", _nonempty, "certified gains (rtforce certify); relative paths: from the config file"
    )
    gain_memory: str = _spec(
        "",
        None,
        'gain memory (docs/adaptation.md), checked at start; "" = none; relative: from the config file',
    )
    log_dir: str = _spec("/var/log/rtforce", _nonempty, "folder of the rotating bus log")
    log_name: str = _spec("bus.log", _log_name, "bus log name; suffix = format (.log = candump -L)")
    log_max_bytes: int = _spec(16 * 2**20, _range(1024), "rotate the bus log at this size (bytes)")
    log_count: int = _spec(8, _range(1, 10000), "bus log files kept, the one being written included")
    status_file: str = _spec("/run/rtforce/status.json", _nonempty, "JSON status, rewritten atomically")
    status_interval: float = _spec(1.0, _range(0.05, 60.0), "status file period (s)")
    supervisor: bool = _spec(False, None, "also supervise: the profile in windows, each scored in the status")
    require_rt: bool = _spec(False, None, "refuse to start unless SCHED_FIFO and mlockall are granted")
    stop_timeout: float = _spec(5.0, _range(0.5, 60.0), "after SIGTERM: max wait for the safe state (s)")
    require_authentication: bool = _spec(False, None, 'refuse to start unless [bus] authentication = "secoc"')


@dataclass(frozen=True)
class Config:
    loop: LoopConfig = field(default_factory=LoopConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    pi: PiConfig = field(default_factory=PiConfig)
    hybrid: HybridConfig = field(default_factory=HybridConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    fitness: FitnessConfig = field(default_factory=FitnessConfig)
    pso: PsoConfig = field(default_factory=PsoConfig)
    gains: GainsConfig = field(default_factory=GainsConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    gateway: GatewayConfig = field(default_factory=GatewayConfig)
    bus: BusConfig = field(default_factory=BusConfig)

    def with_values(self, section: str, **values: Any) -> Config:
        """A copy with some values of one section replaced, validated like a file."""
        current = getattr(self, section)
        merged = {f.name: getattr(current, f.name) for f in fields(current)} | values
        return replace(self, **{section: _build_section(section, type(current), merged)})


def _convert(path: str, value: Any, hint: Any) -> Any:
    """Convert a TOML value to the annotated type, or raise ConfigError naming ``path``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            try:
                return _convert(path, value, option)
            except ConfigError:
                continue
        raise ConfigError(f"{path}: expected {hint}, got {value!r}")
    if hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif hint is str:
        if isinstance(value, str):
            return value
    elif origin is tuple:
        return _convert_tuple(path, value, typing.get_args(hint))
    else:  # pragma: no cover - a programming error in a section definition
        raise TypeError(f"unsupported config type {hint!r} at {path}")
    raise ConfigError(f"{path}: expected {getattr(hint, '__name__', hint)}, got {value!r}")


def _convert_tuple(path: str, value: Any, args: tuple[Any, ...]) -> tuple[Any, ...]:
    if not isinstance(value, list | tuple):
        raise ConfigError(f"{path}: expected a list, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_convert(f"{path}[{i}]", item, args[0]) for i, item in enumerate(value))
    if len(value) != len(args):
        raise ConfigError(f"{path}: expected a list of {len(args)} values, got {value!r}")
    return tuple(
        _convert(f"{path}[{i}]", item, hint) for i, (item, hint) in enumerate(zip(value, args, strict=True))
    )


def _build_section(name: str, cls: type, raw: Mapping[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ConfigError(f"[{name}] unknown key {unknown[0]!r}; valid keys: {sorted(known)}")
    values = {}
    for key, value in raw.items():
        path = f"[{name}] {key}"
        converted = _convert(path, value, hints[key])
        check = known[key].metadata.get("check")
        problem = check(converted) if check else None
        if problem:
            raise ConfigError(f"{path}: {problem}, got {value!r}")
        values[key] = converted
    return cls(**values)


def parse_config(data: Mapping[str, Any], source: str = "config") -> Config:
    """Build a validated Config from a parsed TOML mapping."""
    sections = {f.name: f for f in fields(Config)}
    built = {}
    for name, raw in data.items():
        if name not in sections:
            raise ConfigError(f"{source}: unknown section [{name}]; valid sections: {sorted(sections)}")
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{source}: [{name}] must be a table")
        section_cls = typing.get_type_hints(Config)[name]
        try:
            built[name] = _build_section(name, section_cls, raw)
        except ConfigError as err:
            raise ConfigError(f"{source}: {err}") from None
    config = Config(**built)
    _check_cross_fields(config, source)
    return config


_MAX_WINDOW_SAMPLES = 10_000_000  # one window's profile and recording are held in memory


def _check_cross_fields(config: Config, source: str) -> None:
    steps = config.reference.steps
    if steps[-1][0] >= config.reference.window:
        raise ConfigError(f"{source}: [reference] steps: last step time must be < window")
    problem = gains_problem(config.gains.initial)
    if problem:
        raise ConfigError(f"{source}: [gains] initial: {problem}")
    if config.hybrid.margin >= config.hybrid.band:
        raise ConfigError(f"{source}: [hybrid] margin: must be < band ({config.hybrid.band})")
    peak = max(abs(f) for _, f in steps) + config.hybrid.band
    if config.safety.force_limit <= peak:
        raise ConfigError(
            f"{source}: [safety] force_limit: must exceed the largest reference force "
            f"plus the band ({peak:g} N)"
        )
    if config.reference.window * config.loop.rate_hz > _MAX_WINDOW_SAMPLES:
        raise ConfigError(
            f"{source}: [reference] window: at most {_MAX_WINDOW_SAMPLES:,} samples at [loop] rate_hz "
            f"({_MAX_WINDOW_SAMPLES / config.loop.rate_hz:g} s)"
        )
    lo, hi = config.model.k_env_range
    if not lo <= config.model.k_env <= hi:
        raise ConfigError(f"{source}: [model] k_env: must lie in k_env_range [{lo:g}, {hi:g}]")
    if config.runtime.lockstep_retry >= config.runtime.lockstep_timeout:
        raise ConfigError(f"{source}: [runtime] lockstep_retry: must be < lockstep_timeout")


def _read_at_most(fd: int, limit: int) -> bytes:
    chunks, total = [], 0
    while total < limit and (chunk := os.read(fd, min(65536, limit - total))):
        chunks.append(chunk)
        total += len(chunk)
    return b"".join(chunks)


def _read_config_text(path: Path) -> str:
    """The file's text: a regular file of at most MAX_CONFIG_BYTES, UTF-8 with or without a BOM.

    Opened without blocking and checked on the open descriptor, so a FIFO, a device such as
    /dev/zero or a folder is refused at once instead of hanging or filling the memory."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{path}: cannot read: not a regular file (a configuration is a TOML file)")
        data = _read_at_most(fd, MAX_CONFIG_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: cannot read: larger than {MAX_CONFIG_BYTES:,} bytes")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: cannot read: not UTF-8 text (byte {err.start})") from None


def load_config(path: str | Path | None) -> Config:
    """Load and validate a TOML file; ``None`` gives the defaults."""
    if path is None:
        return Config()
    path = Path(path)
    text = _read_config_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from None
    return parse_config(data, source=str(path))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def render_config(config: Config, header: str = "rtforce configuration") -> str:
    """A configuration as a commented TOML document that ``load_config`` reads back equal."""
    lines = [f"# {header}: every key with its value and meaning.", ""]
    for section in fields(Config):
        lines.append(f"[{section.name}]")
        values = getattr(config, section.name)
        for item in fields(values):
            doc = item.metadata.get("doc", "")
            line = f"{item.name} = {_toml_value(getattr(values, item.name))}"
            lines.append(line + (f"  # {doc}" if doc else ""))
        lines.append("")
    return "\n".join(lines)


def render_defaults() -> str:
    """The default configuration (``rtforce/default.toml``)."""
    return render_config(Config(), "rtforce default configuration")
