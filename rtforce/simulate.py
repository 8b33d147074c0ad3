"""Offline simulation: the control laws against the exact discrete plant, many particles at once.

The plant side reads ``[plant]`` (the true spring and its schedule); the controller side reads
only what :func:`rtforce.system.build_system` packed from ``[model]``.

The inner loop is compiled with numba and calls the same ``controller_step`` the real-time loop
calls, and the same drive arithmetic the plant emulator uses. Timing follows the system's model:
the command computed at sample k is applied by the drive over [k+1, k+2].

:func:`simulate` (one particle, ``rtforce simulate``) runs the live loop's
:class:`~rtforce.safety_monitor.SafetyMonitor` over the trace, as a lockstep run feeds it (every
reading fresh, every command latched from the second cycle on), and stops where the live loop
would: the trace ends at the tripping cycle (recorded with 0 V, mode safe, when the reading is
finite) and the metrics cover the samples up to it. Until a trip the monitor does not change the
loop, so the trace up to it is the untripped one, sample for sample. :func:`simulate_swarm` and
:func:`swarm_fitness` (the tuner's many particles) stay untripped for speed: there an unsafe
candidate keeps its whole window, scored (or penalised when it diverges) as before.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from rtforce.core.drive import drive_voltage, quantize
from rtforce.core.jit import njit
from rtforce.core.physics import plant_step
from rtforce.laws import MODE_SAFE, STATE_SIZE, controller_step, rebase_state, state_estimate
from rtforce.metrics import tracking_metrics
from rtforce.reference import reference_samples
from rtforce.safety_monitor import Fault, SafetyMonitor
from rtforce.system import ControlSystem

__all__ = [
    "LoopState",
    "SafetyStop",
    "SwarmTraces",
    "first_safety_stop",
    "k_env_samples",
    "simulate",
    "simulate_swarm",
    "swarm_fitness",
]


@dataclass(frozen=True)
class SwarmTraces:
    """Per-particle traces, shape (particles, samples); force is what the controller measured,
    ``k_estimate`` its stiffness estimate after each sample (N/rad), ``k_estimate_std`` that
    estimate's standard deviation (N/rad, inf while it is not confirmed; None: not recorded)."""

    force: np.ndarray
    command: np.ndarray
    mode: np.ndarray
    reference: np.ndarray
    diverged: np.ndarray
    ts: float
    k_estimate: np.ndarray
    k_estimate_std: np.ndarray | None = None


@dataclass
class LoopState:
    """Where a run stands between windows: plant [theta, omega, current, applied V], controller state."""

    plant: np.ndarray = field(default_factory=lambda: np.zeros(4))
    controller: np.ndarray = field(default_factory=lambda: np.zeros(STATE_SIZE))

    def copy(self) -> LoopState:
        return LoopState(self.plant.copy(), self.controller.copy())


@njit
def _simulate_batch(
    imp: np.ndarray,
    loop: np.ndarray,
    ad: np.ndarray,
    bd: np.ndarray,
    k_env: np.ndarray,
    ref: np.ndarray,
    noise: np.ndarray,
    sensor: np.ndarray,
    drive: np.ndarray,
    divergence: float,
    chained: bool,
    plant_state: np.ndarray,
    state: np.ndarray,
    force_out: np.ndarray,
    command_out: np.ndarray,
    mode_out: np.ndarray,
    k_out: np.ndarray,
    k_std_out: np.ndarray,
    diverged: np.ndarray,
) -> None:
    """Particles one after another; ``chained`` carries plant and controller state across them.

    ``plant_state`` = [theta, omega, current, applied voltage] and the controller ``state`` are
    the start and, on return, the end state. A diverged particle leaves the loop at rest.
    """
    n_particles, n_samples = force_out.shape
    start_plant, start_state = plant_state.copy(), state.copy()
    for p in range(n_particles):
        if not chained:
            plant_state[:] = start_plant
            state[:] = start_state
        x = plant_state[:3].copy()
        applied = plant_state[3]
        if chained:
            rebase_state(state, quantize(x[0], sensor[1]))
        for k in range(n_samples):
            force_true = k_env[p, k] * x[0]
            if not (abs(force_true) <= divergence):  # also catches NaN
                diverged[p] = True
                force_out[p, k:] = np.nan
                command_out[p, k:] = np.nan
                mode_out[p, k:] = -1
                k_out[p, k:] = np.nan
                k_std_out[p, k:] = np.nan
                x[:] = 0.0
                applied = 0.0
                state[:] = 0.0
                break
            force = quantize(force_true + noise[p, k], sensor[0])
            theta = quantize(x[0], sensor[1])
            u, mode = controller_step(state, imp[p], loop, force, theta, ref[k], ref[k + 2])
            force_out[p, k] = force
            command_out[p, k] = u
            mode_out[p, k] = mode
            k_estimate, variance, _ = state_estimate(state, loop)
            k_out[p, k] = k_estimate
            k_std_out[p, k] = math.sqrt(variance)
            plant_step(ad, bd, x, applied)
            applied = drive_voltage(quantize(u, drive[2]), applied, drive[0], drive[1])
        plant_state[:3] = x
        plant_state[3] = applied


def k_env_samples(system: ControlSystem, n: int, start: int = 0) -> np.ndarray:
    """Environment stiffness at samples start..start+n-1: a change at t applies from sample round(t/ts)."""
    plant = system.config.plant
    k = np.full(n, plant.k_env)
    samples = start + np.arange(n)
    for at, value in plant.k_env_schedule:
        k[samples >= round(at / system.ts)] = value
    return k


def _noise(system: ControlSystem, n: int, start: int = 0) -> np.ndarray:
    sensor = system.config.sensor
    if sensor.force_noise_std == 0.0:
        return np.zeros(n)
    rng = np.random.default_rng(sensor.seed)
    return rng.normal(0.0, sensor.force_noise_std, start + n)[start:]


def simulate_swarm(
    system: ControlSystem,
    gains: np.ndarray,
    duration: float | None = None,
    *,
    chained: LoopState | None = None,
    start_sample: int = 0,
) -> SwarmTraces:
    """Simulate every row (M, K, B) of ``gains`` over ``duration`` (default: one window).

    By default each particle starts from rest. With ``chained``, the particles run one after
    another from that state, as the online learning period does (the state is updated in
    place); ``start_sample`` is then the absolute sample index of the first one, for the
    stiffness schedule and the sensor noise.
    """
    gains = np.atleast_2d(np.asarray(gains, dtype=float))
    config = system.config
    n = round((duration if duration is not None else config.reference.window) / system.ts)
    ref = reference_samples(config.reference, system.ts, n + 2)
    imp = np.array([system.impedance(*row) for row in gains])
    drive_limits = np.array(
        [config.drive.voltage_limit, config.drive.slew_rate * system.ts, config.drive.command_resolution]
    )
    sensor = np.array([config.sensor.force_resolution, config.sensor.position_resolution])
    count = len(gains)
    if chained is None:
        state = LoopState()
        k_env = np.tile(k_env_samples(system, n), (count, 1))
        noise = np.tile(_noise(system, n), (count, 1))
    else:
        state = chained
        k_env = k_env_samples(system, n * count, start_sample).reshape(count, n)
        noise = _noise(system, n * count, start_sample).reshape(count, n)
    force, command = np.empty((count, n)), np.empty((count, n))
    mode = np.empty((count, n), dtype=np.int8)
    k_estimate, k_estimate_std = np.empty((count, n)), np.empty((count, n))
    diverged = np.zeros(count, dtype=np.bool_)
    _simulate_batch(
        imp,
        system.loop,
        system.plant.ad,
        system.plant.bd,
        k_env,
        ref,
        noise,
        sensor,
        drive_limits,
        config.fitness.divergence_force,
        chained is not None,
        state.plant,
        state.controller,
        force,
        command,
        mode,
        k_estimate,
        k_estimate_std,
        diverged,
    )
    return SwarmTraces(force, command, mode, ref[:n], diverged, system.ts, k_estimate, k_estimate_std)


def swarm_fitness(
    system: ControlSystem, gains: np.ndarray, *, chained: LoopState | None = None, start_sample: int = 0
) -> np.ndarray:
    """Fitness w1*ISE + w2*SD of each particle over one evaluation window."""
    traces = simulate_swarm(system, gains, chained=chained, start_sample=start_sample)
    return tracking_metrics(traces, system.config)["fitness"]


@dataclass(frozen=True)
class SafetyStop:
    """Where the safety monitor stopped a simulated run: the fault at ``sample`` (``time_s``)."""

    fault: Fault
    sample: int
    time_s: float


@functools.cache
def _wire_command_step() -> float:
    from rtforce.core.dbc_facts import signal_facts

    return signal_facts("VoltageCommand", "voltage_cmd").scale


def first_safety_stop(system: ControlSystem, traces: SwarmTraces, row: int = 0) -> SafetyStop | None:
    """The first cycle of ``traces[row]`` at which the live loop's safety monitor trips, fed as
    a lockstep run feeds it; None if it never does. (The simulator's angle is finite wherever
    its force is, so the force alone stands for the reading's finiteness.) A diverged particle is
    checked up to its divergence only: past it the simulator records no reading, just its marker."""
    monitor = SafetyMonitor(
        system.config, force_per_volt=system.softest_force_per_volt, command_step=_wire_command_step()
    )
    force, command, reference = traces.force[row], traces.command[row], traces.reference
    simulated = len(force)
    if traces.diverged[row]:
        simulated = int(np.argmax(~np.isfinite(force)))
    for k in range(simulated):
        fault = monitor.check(True, float(force[k]), 0.0, float(reference[k]), k > 0)
        if fault is not None:
            return SafetyStop(fault, k, k * traces.ts)
        monitor.commanded(float(command[k]))
    return None


def _stopped_at(traces: SwarmTraces, stop: SafetyStop) -> SwarmTraces:
    """The trace as the live loop records it when ``stop`` ends the run."""
    n = max(stop.sample + 1 if stop.fault.holds_reading else stop.sample, 1)
    command, mode = traces.command[:, :n].copy(), traces.mode[:, :n].copy()
    if stop.fault.holds_reading:  # that cycle: its reading, 0 V, mode safe
        command[:, stop.sample], mode[:, stop.sample] = 0.0, MODE_SAFE
    return dataclasses.replace(
        traces,
        force=traces.force[:, :n],
        command=command,
        mode=mode,
        reference=traces.reference[:n],
        k_estimate=traces.k_estimate[:, :n],
        k_estimate_std=None if traces.k_estimate_std is None else traces.k_estimate_std[:, :n],
    )


def simulate(
    system: ControlSystem,
    gains: tuple[float, float, float],
    duration: float | None = None,
    *,
    safety: bool = True,
) -> dict:
    """One particle: metrics (JSON-ready), its traces, and ``stop``: the :class:`SafetyStop` that
    ended it early (None if none; then the metrics cover the whole run). ``safety=False``: run
    the whole duration whatever the monitor says."""
    traces = simulate_swarm(system, np.array([gains]), duration)
    stop = first_safety_stop(system, traces) if safety else None
    if stop is not None:
        traces = _stopped_at(traces, stop)
    metrics = {key: value[0] for key, value in tracking_metrics(traces, system.config).items()}
    metrics["k_env_estimate"] = traces.k_estimate[0, -1]
    return {"metrics": metrics, "traces": traces, "stop": stop}
