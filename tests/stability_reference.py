"""An independent model of the 1 kHz closed loop for checking interval certificates by a dense sweep.

Built by python-control from transfer functions, not from ``rtforce.stability.model``: the plant is
eq. (8) of the paper as NOTES.md prints it (theta / V = 31.4e-3 / (3.944e-10 s^3 + 8.6448e-6 s^2 +
0.0433 s)), the impedance 1/(M s^2 + B s + K) and the PI are discretized by python-control (ZOH),
the bus delay is 1/z. With the loop broken at the force measurement, the map from a measured force
F to the angle theta (reference 0) is ``H = -imp G / (1 + G)`` with ``G = plant * delay * PI``;
closing it with the spring, F = k theta, gives the closed loop ``A_H + k B_H C_H`` for every k.
"""

from __future__ import annotations

import control
import numpy as np

__all__ = ["EQ8_THETA_PER_VOLT", "PSO_BOX", "draw_candidates", "independent_loop", "sweep_radius"]

PSO_BOX = np.array([[0.01, 20.0], [0.01, 20.0], [1.0, 700.0]])  # (M, K, B) ranges of the PSO
EQ8_THETA_PER_VOLT = ([31.4e-3], [3.944e-10, 8.6448e-6, 0.0433, 0.0])  # rad/V (eq. 8 divided by k_env)


def independent_loop(
    mass: float, spring: float, damper: float, *, kp: float = 28.5, ki: float = 7.0, ts: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """(A_H, B_H C_H): the closed loop at stiffness k is ``A_H + k B_H C_H`` (k in N/rad)."""
    plant = control.sample_system(control.ss(control.tf(*EQ8_THETA_PER_VOLT)), ts, "zoh")
    z = control.tf([1, 0], [1], ts)
    impedance = control.sample_system(control.tf([1], [mass, damper, spring]), ts, "zoh") * z
    pi = control.tf([kp, ki * ts - kp], [1, -1], ts)  # Kp + Ki ts / (z - 1)
    delay = control.tf([1], [1, 0], ts)
    forward = control.ss(pi * delay) * plant  # ep -> theta
    inner = control.feedback(forward, 1)  # the encoder loop: ep = x_ref - theta
    h = inner * control.ss(-impedance)  # F -> theta
    if np.any(np.abs(np.asarray(h.D)) > 0):  # pragma: no cover - the delay makes H strictly proper
        raise AssertionError("H must be strictly proper")
    return np.asarray(h.A), np.asarray(h.B) @ np.asarray(h.C)


def sweep_radius(loop: tuple[np.ndarray, np.ndarray], stiffnesses: np.ndarray) -> np.ndarray:
    """The spectral radius of the closed loop at each stiffness (N/rad)."""
    a, bc = loop
    return np.array([np.max(np.abs(np.linalg.eigvals(a + k * bc))) for k in np.ravel(stiffnesses)])


def draw_candidates(n: int, seed: int, envelope: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(gains (n, 3), intervals (n, 2)): uniform in the PSO box; two log-uniform stiffnesses in
    ``envelope`` (N/rad), sorted, per candidate."""
    rng = np.random.default_rng(seed)
    gains = rng.uniform(PSO_BOX[:, 0], PSO_BOX[:, 1], size=(n, 3))
    logs = rng.uniform(np.log(envelope[0]), np.log(envelope[1]), size=(n, 2))
    return gains, np.sort(np.exp(logs), axis=1)
