"""The linear closed loop at the sample time, exactly as the code runs it (no saturation, no bang-bang).

Sample k, with the force reference r_k as input::

    F_k   = k_env * theta_k                    e_k = r_k - F_k
    s_k   = Aimp s_{k-1} + Bimp e_k            s = [x_ref, v_ref] (impedance, ZOH, direct feedthrough b1)
    ep_k  = x_ref_k - theta_k                  u_k = Kp ep_k + I_k        I_{k+1} = I_k + Ki ts ep_k
    p_{k+1} = Ad p_k + Bd w_k                  w_{k+1} = u_k              (one-sample bus delay)

State (7): ``[theta, omega, current, x_ref_{k-1}, v_ref_{k-1}, I_k, w_k]`` where ``w_k`` is the voltage
applied over [k, k+1] (computed at k-1).

The loop is broken at the force measurement (see docs/stability.md): the sensitivity is
``S(z) = e / r``, which is also minus the transfer from a disturbance added to the measured force to
the force error. Its loop transfer function ``L_F`` is the force path opened with the inner position
loop closed, so a gain margin of ``L_F`` is the factor by which the environment stiffness (or the
force sensor's gain) may grow before the loop goes unstable.

This module needs numpy and scipy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from rtforce.core.physics import DiscretePlant
from rtforce.laws import impedance_coefficients

__all__ = [
    "STATE_NAMES",
    "AffineLoop",
    "BalancedLoop",
    "ClosedLoop",
    "affine_loop",
    "balance",
    "closed_loop",
    "in_basis",
]

STATE_NAMES = ("theta", "omega", "current", "x_ref", "v_ref", "integral", "applied_voltage")
N_STATES = len(STATE_NAMES)


@dataclass(frozen=True)
class ClosedLoop:
    """x+ = a x + b r;  e = c x + d r (force error);  F = k_env x[0].

    ``a_open``, ``b``, ``c_open`` give the loop transfer function at the force measurement,
    ``L_F(z) = c_open (zI - a_open)^-1 b``, with ``a = a_open - b c_open`` (unity negative feedback).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    a_open: np.ndarray
    c_open: np.ndarray
    k_env: float
    ts: float

    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.a))))

    def sensitivity(self, omega: np.ndarray) -> np.ndarray:
        """S(e^{j omega ts}) at the angular frequencies ``omega`` (rad/s), through the eigenbasis."""
        return _frequency_response(self.a, self.b, self.c, self.d, np.exp(1j * np.asarray(omega) * self.ts))

    def loop_gain(self, omega: np.ndarray) -> np.ndarray:
        """L_F(e^{j omega ts}): the force loop opened at the measurement, the position loop closed."""
        z = np.exp(1j * np.asarray(omega) * self.ts)
        return _frequency_response(self.a_open, self.b, self.c_open, 0.0, z)


def _frequency_response(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: float, z: np.ndarray) -> np.ndarray:
    return np.array([c @ np.linalg.solve(zi * np.eye(len(a)) - a, b) + d for zi in np.ravel(z)])


def closed_loop(
    plant: DiscretePlant, *, kp: float, ki: float, k_env: float, mass: float, spring: float, damper: float
) -> ClosedLoop:
    """The 7-state closed loop for one gain set (``plant`` discretized at the loop's sample time)."""
    ts = plant.ts
    a11, a12, a21, a22, b1, b2 = impedance_coefficients(mass, spring, damper, ts)
    a_open = np.zeros((N_STATES, N_STATES))
    b = np.zeros(N_STATES)
    # plant, driven by the voltage in flight
    a_open[:3, :3] = plant.ad
    a_open[:3, 6] = plant.bd
    # impedance filter driven by the force error e (here the open-loop input)
    a_open[3, 3:5] = a11, a12
    a_open[4, 3:5] = a21, a22
    b[3], b[4] = b1, b2
    # position error ep = x_ref_k - theta = a11 x + a12 v + b1 e - theta (the encoder path stays closed)
    ep = np.zeros(N_STATES)
    ep[0], ep[3], ep[4] = -1.0, a11, a12
    a_open[5] = ki * ts * ep
    a_open[5, 5] += 1.0
    b[5] = ki * ts * b1
    a_open[6] = kp * ep
    a_open[6, 5] += 1.0
    b[6] = kp * b1
    # the force feedback: e = r - k_env theta
    c_open = np.zeros(N_STATES)
    c_open[0] = k_env
    a = a_open - np.outer(b, c_open)
    return ClosedLoop(a=a, b=b, c=-c_open, d=1.0, a_open=a_open, c_open=c_open, k_env=k_env, ts=ts)


@dataclass(frozen=True)
class AffineLoop:
    """The closed loop as a function of the stiffness: ``A(k) = a0 + k a1``, ``C(k) = k c1``.

    The spring enters only through the force measurement ``F = k theta`` (the motor's model, eq. 8,
    does not see it), so ``a0`` is the loop opened there, ``a1 = -b e_theta'`` and ``c1 = -e_theta'``;
    ``b`` and ``d`` do not depend on k.
    """

    a0: np.ndarray
    a1: np.ndarray
    b: np.ndarray
    c1: np.ndarray
    d: float
    ts: float

    def at(self, k_env: float) -> ClosedLoop:
        """The :class:`ClosedLoop` at one stiffness (N/rad)."""
        c_open = -k_env * self.c1
        return ClosedLoop(
            a=self.a0 + k_env * self.a1,
            b=self.b,
            c=k_env * self.c1,
            d=self.d,
            a_open=self.a0,
            c_open=c_open,
            k_env=k_env,
            ts=self.ts,
        )


def affine_loop(
    plant: DiscretePlant, *, kp: float, ki: float, mass: float, spring: float, damper: float
) -> AffineLoop:
    """The 7-state closed loop of one gain set, affine in k_env (see :class:`AffineLoop`)."""
    unit = closed_loop(plant, kp=kp, ki=ki, k_env=1.0, mass=mass, spring=spring, damper=damper)
    return AffineLoop(a0=unit.a_open, a1=unit.a - unit.a_open, b=unit.b, c1=unit.c, d=unit.d, ts=unit.ts)


@dataclass(frozen=True)
class BalancedLoop:
    """The same loop in a well-conditioned basis: x = t @ xt, at = t^-1 a t (real Schur form).

    ``t_inv`` is t's inverse, kept from its factors (diagonal scalings and an orthogonal matrix),
    so that another loop can be written in the same basis without inverting t (:func:`in_basis`).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    t: np.ndarray
    t_inv: np.ndarray

    def spectral_radius(self) -> float:
        """From the quasi-triangular Schur form: the eigenvalues of its 1x1 and 2x2 diagonal blocks."""
        return float(np.max(np.abs(np.linalg.eigvals(self.a))))


def balance(loop: ClosedLoop) -> BalancedLoop:
    """A well-conditioned basis for the LMIs: balance A, go to the real Schur basis, balance again.

    1. ``matrix_balance(A)``: diagonal scaling by powers of 2 (exact); the raw matrix has a condition
       number up to ~1e17 (radians next to volts, a current pole at 1e-4 next to modes at 0.9998).
    2. Real Schur form ``U = Z' A_bal Z`` (Z orthogonal, backward stable): quasi-triangular.
    3. The system matrix [[U, B], [C, D]] balanced as a whole by a diagonal scaling, which keeps U
       quasi-triangular. Scaling the single input by s and the output by 1/s leaves the transfer
       function unchanged; it brings B (~1e-5) and C (~1e2) to the same size, which the
       bounded-real LMI needs.

    Without step 3 Clarabel returns "optimal_inaccurate" for most high-damper candidates; with it,
    the status is decisive on every candidate of the PSO box tried (docs/stability.md).
    """
    n = len(loop.a)
    a_bal, (first, _) = scipy.linalg.matrix_balance(loop.a, permute=False, separate=True)
    u, z = scipy.linalg.schur(a_bal, output="real")
    b = z.T @ (loop.b / first)
    c = (loop.c * first) @ z
    system = np.zeros((n + 1, n + 1))
    system[:n, :n], system[:n, n], system[n, :n], system[n, n] = u, b, c, loop.d
    _, (second, _) = scipy.linalg.matrix_balance(system, permute=False, separate=True)
    second = second[:n] / second[n]  # the state scaling relative to the input/output one
    return BalancedLoop(
        a=u * (second[None, :] / second[:, None]),
        b=b / second,
        c=c * second,
        d=loop.d,
        t=(first[:, None] * z) * second[None, :],
        t_inv=(z.T / first[None, :]) / second[:, None],
    )


def in_basis(loop: ClosedLoop, basis: BalancedLoop) -> BalancedLoop:
    """``loop`` written in the basis of another loop's :func:`balance` (same t; not triangular).

    Used for the interval certificate, whose one Lyapunov matrix must live in one basis for all
    the stiffnesses it covers.
    """
    return BalancedLoop(
        a=basis.t_inv @ loop.a @ basis.t,
        b=basis.t_inv @ loop.b,
        c=loop.c @ basis.t,
        d=loop.d,
        t=basis.t,
        t_inv=basis.t_inv,
    )
