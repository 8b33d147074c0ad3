"""Offline simulation: the control laws against the exact discrete plant, many particles at once.

The inner loop is compiled with numba and calls the same ``controller_step`` the real-time loop
calls, and the same drive arithmetic the plant emulator uses. Timing follows the system's model:
the command computed at sample k is applied by the drive over [k+1, k+2].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from firmware_model.drive import drive_voltage, quantize
from rtforce.laws import STATE_SIZE, controller_step
from rtforce.metrics import tracking_metrics
from rtforce.reference import reference_samples
from rtforce.system import ControlSystem

__all__ = ["SwarmTraces", "k_env_samples", "simulate", "simulate_swarm", "swarm_fitness"]


@dataclass(frozen=True)
class SwarmTraces:
    """Per-particle traces, shape (particles, samples); force is what the controller measured."""

    force: np.ndarray
    command: np.ndarray
    mode: np.ndarray
    reference: np.ndarray
    diverged: np.ndarray
    ts: float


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
    force_out: np.ndarray,
    command_out: np.ndarray,
    mode_out: np.ndarray,
    diverged: np.ndarray,
) -> None:
    n_particles, n_samples = force_out.shape
    state = np.zeros(STATE_SIZE)
    for p in range(n_particles):
        state[:] = 0.0
        x0, x1, x2 = 0.0, 0.0, 0.0
        applied = 0.0
        for k in range(n_samples):
            force_true = k_env[k] * x0
            if not (abs(force_true) <= divergence):  # also catches NaN
                diverged[p] = True
                force_out[p, k:] = np.nan
                command_out[p, k:] = np.nan
                mode_out[p, k:] = -1
                break
            force = quantize(force_true + noise[k], sensor[0])
            theta = quantize(x0, sensor[1])
            u, mode = controller_step(state, imp[p], loop, force, theta, ref[k], ref[k + 2])
            force_out[p, k] = force
            command_out[p, k] = u
            mode_out[p, k] = mode
            x0, x1, x2 = (
                ad[0, 0] * x0 + ad[0, 1] * x1 + ad[0, 2] * x2 + bd[0] * applied,
                ad[1, 0] * x0 + ad[1, 1] * x1 + ad[1, 2] * x2 + bd[1] * applied,
                ad[2, 0] * x0 + ad[2, 1] * x1 + ad[2, 2] * x2 + bd[2] * applied,
            )
            applied = drive_voltage(u, applied, drive[0], drive[1])


def k_env_samples(system: ControlSystem, n: int) -> np.ndarray:
    """Environment stiffness per sample: the base value, changed by the schedule."""
    plant = system.config.plant
    k = np.full(n, plant.k_env)
    t = np.arange(n) * system.ts
    for start, value in plant.k_env_schedule:
        k[t >= start - 1e-12] = value
    return k


def _noise(system: ControlSystem, n: int) -> np.ndarray:
    sensor = system.config.sensor
    if sensor.force_noise_std == 0.0:
        return np.zeros(n)
    return np.random.default_rng(sensor.seed).normal(0.0, sensor.force_noise_std, n)


def simulate_swarm(system: ControlSystem, gains: np.ndarray, duration: float | None = None) -> SwarmTraces:
    """Simulate every row (M, K, B) of ``gains`` from rest over ``duration`` (default: one window)."""
    gains = np.atleast_2d(np.asarray(gains, dtype=float))
    config = system.config
    n = round((duration if duration is not None else config.reference.window) / system.ts)
    ref = reference_samples(config.reference, system.ts, n + 2)
    imp = np.array([system.impedance(*row) for row in gains])
    drive_limits = np.array([config.drive.voltage_limit, config.drive.slew_rate * system.ts])
    sensor = np.array([config.sensor.force_resolution, config.sensor.position_resolution])
    shape = (len(gains), n)
    force, command = np.empty(shape), np.empty(shape)
    mode = np.empty(shape, dtype=np.int8)
    diverged = np.zeros(len(gains), dtype=np.bool_)
    _simulate_batch(
        imp,
        system.loop,
        system.plant.ad,
        system.plant.bd,
        k_env_samples(system, n),
        ref,
        _noise(system, n),
        sensor,
        drive_limits,
        config.fitness.divergence_force,
        force,
        command,
        mode,
        diverged,
    )
    return SwarmTraces(force, command, mode, ref[:n], diverged, system.ts)


def swarm_fitness(system: ControlSystem, gains: np.ndarray) -> np.ndarray:
    """Fitness w1*ISE + w2*SD of each particle over one evaluation window."""
    traces = simulate_swarm(system, gains)
    return tracking_metrics(traces, system.config)["fitness"]


def simulate(system: ControlSystem, gains: tuple[float, float, float], duration: float | None = None) -> dict:
    """One particle: metrics (JSON-ready) plus its traces."""
    traces = simulate_swarm(system, np.array([gains]), duration)
    metrics = {key: value[0] for key, value in tracking_metrics(traces, system.config).items()}
    return {"metrics": metrics, "traces": traces}
