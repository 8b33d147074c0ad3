"""Screening a whole swarm at once: exact discrete-time checks in a few batched numpy calls.

For every candidate (M, K, B) and every stiffness the gate certifies, the 7-state closed loop of
:mod:`rtforce.stability.model` is built for the whole swarm as one stacked array (n, 7, 7), and one
batched ``np.linalg.eig`` gives

- the spectral radius, and
- the sensitivity ``S(z) = 1 + sum_i r_i / (z - lambda_i)`` (residues from the eigenvectors) on a
  frequency grid: a log grid up to Nyquist plus, per candidate, each pole's angle and that angle
  +- the pole's distance to the unit circle, where a resonance peaks.

The screen only refuses. Its thresholds are stricter than the certificate's, so that what it lets
through is certified too (tests/test_stability_screen.py checks that on thousands of candidates):

- spectral radius < ``rho_screen = exp(-sigma_s ts)`` with ``sigma_s`` halfway between the gate's
  decay rate and the PI zero Ki/Kp (the certificate asks for ``rho = exp(-sigma ts)``);
- ``max |S|`` on the grid <= ``GAMMA_FACTOR / min_modulus_margin`` (the certificate: ``||S||inf``
  proved <= ``1 / min_modulus_margin``).

Gains reach a loop only with a certificate: :class:`CertifiedGate` solves it (cvxpy/Clarabel,
imported on first need) for the gains about to be applied, and keeps every verdict, keyed on the
exact gains and the stiffness interval, in memory and in the certificate store on disk
(:mod:`rtforce.stability.store`): a later process asking the same question re-checks the stored
matrices in float64 instead of solving, and imports no cvxpy. This module itself needs numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from rtforce.core.config import Config
from rtforce.core.physics import batched_expm, configured_plant
from rtforce.stability.model import N_STATES
from rtforce.stability.store import (
    CertificateStore,
    gate_context,
    interval_key,
    interval_matrices,
    point_key,
    point_matrices,
    stored_interval,
    stored_point,
)

if TYPE_CHECKING:
    from rtforce.stability.gate import StabilityGate, Verdict
    from rtforce.stability.interval_gate import IntervalVerdict

__all__ = ["GAMMA_FACTOR", "GRID_POINTS", "CertifiedGate", "SwarmScreen", "make_swarm_gate"]

GAMMA_FACTOR = 0.9  # the screen passes max|S| on its grid <= 0.9 of the certificate's bound
GRID_POINTS = 48  # log-spaced frequencies from 1e-2 rad/s to Nyquist, besides the poles' own


def gate_stiffnesses(config: Config) -> tuple[float, ...]:
    """The stiffnesses (N/rad) :class:`~rtforce.stability.gate.StabilityGate` certifies: the
    controller's prior ``[model] k_env``."""
    return (config.model.k_env,)


class SwarmScreen:
    """``screen(positions) -> bool mask``: which rows (M, K, B) may go on to the certificate."""

    def __init__(self, config: Config, stiffnesses: tuple[float, ...] | None = None) -> None:
        gate = config.gate
        self.ts = config.loop.ts
        self.kp, self.ki = config.pi.kp, config.pi.ki
        sigma = (gate.decay_rate + self.ki / self.kp) / 2.0
        self.rho = math.exp(-sigma * self.ts)
        self.max_gamma = (
            math.inf if gate.min_modulus_margin == 0.0 else GAMMA_FACTOR / gate.min_modulus_margin
        )
        self.plant = configured_plant(config)
        self.stiffnesses = gate_stiffnesses(config) if stiffnesses is None else tuple(stiffnesses)
        self.grid = np.logspace(-2.0, math.log10(math.pi / self.ts), GRID_POINTS) * self.ts  # rad/sample

    def __call__(self, positions: np.ndarray) -> np.ndarray:
        return self.screen(positions)

    def screen(self, positions: np.ndarray) -> np.ndarray:
        """True where every checked stiffness passes both thresholds; False for invalid gains."""
        radius, peak = self.measure(positions)
        return (radius < self.rho) & (peak <= self.max_gamma)

    def measure(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(spectral radius, max |S| on the grid), each the worst over the stiffnesses; inf where
        the gains are invalid or the loop is unstable (|S| is then not computed)."""
        positions = np.atleast_2d(np.asarray(positions, dtype=float))
        radius = np.full(len(positions), np.inf)
        peak = np.full(len(positions), np.inf)
        valid = np.all(np.isfinite(positions) & (positions > 0), axis=1)
        if not valid.any():
            return radius, peak
        a0, b = self.open_loops(positions[valid])
        finite = np.all(np.isfinite(a0), axis=(1, 2))
        worst_radius = np.where(finite, 0.0, np.inf)
        worst_peak = np.where(finite, 0.0, np.inf)
        for k_env in self.stiffnesses:
            r, s = self._measure_at(a0[finite], b[finite], k_env)
            worst_radius[finite] = np.maximum(worst_radius[finite], r)
            worst_peak[finite] = np.maximum(worst_peak[finite], s)
        radius[valid], peak[valid] = worst_radius, worst_peak
        return radius, peak

    def open_loops(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(a_open (n, 7, 7), b (n, 7)) of :func:`~rtforce.stability.model.closed_loop`, stacked."""
        mass, spring, damper = positions.T
        n = len(positions)
        aug = np.zeros((n, 3, 3))
        aug[:, 0, 1] = 1.0
        aug[:, 1, 0] = -spring / mass
        aug[:, 1, 1] = -damper / mass
        aug[:, 1, 2] = 1.0 / mass
        with np.errstate(all="ignore"):
            phi = batched_expm(aug * self.ts)
        a11, a12, a21, a22 = phi[:, 0, 0], phi[:, 0, 1], phi[:, 1, 0], phi[:, 1, 1]
        b1, b2 = phi[:, 0, 2], phi[:, 1, 2]
        a_open = np.zeros((n, N_STATES, N_STATES))
        a_open[:, :3, :3] = self.plant.ad
        a_open[:, :3, 6] = self.plant.bd
        a_open[:, 3, 3], a_open[:, 3, 4], a_open[:, 4, 3], a_open[:, 4, 4] = a11, a12, a21, a22
        ep = np.zeros((n, N_STATES))
        ep[:, 0], ep[:, 3], ep[:, 4] = -1.0, a11, a12
        a_open[:, 5] = self.ki * self.ts * ep
        a_open[:, 5, 5] += 1.0
        a_open[:, 6] = self.kp * ep
        a_open[:, 6, 5] += 1.0
        b = np.zeros((n, N_STATES))
        b[:, 3], b[:, 4], b[:, 5], b[:, 6] = b1, b2, self.ki * self.ts * b1, self.kp * b1
        return a_open, b

    def _measure_at(self, a0: np.ndarray, b: np.ndarray, k_env: float) -> tuple[np.ndarray, np.ndarray]:
        """Spectral radius and max |S| on the grid of ``A = a0 - k b e0'`` for each stacked loop."""
        a = a0.copy()
        a[:, :, 0] -= k_env * b
        poles, vectors = np.linalg.eig(a)
        radius = np.max(np.abs(poles), axis=1)
        peak = np.full(len(a), np.inf)
        stable = radius < 1.0
        if stable.any():
            peak[stable] = self._sensitivity_peak(poles[stable], vectors[stable], b[stable], k_env)
        return radius, peak

    def _sensitivity_peak(self, poles, vectors, b, k_env: float) -> np.ndarray:
        """max |S(e^{j w})| over the grid and each pole's neighbourhood, S = 1 - k e0'(zI - A)^-1 b."""
        try:
            right = np.linalg.solve(vectors, b[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            return np.full(len(poles), np.inf)  # a defective eigenbasis: refuse, the screen may
        residues = -k_env * vectors[:, 0, :] * right
        angle = np.abs(np.angle(poles))
        width = 1.0 - np.abs(poles)
        own = np.concatenate([angle, angle + width, np.clip(angle - width, 0.0, None)], axis=1)
        omega = np.concatenate([np.broadcast_to(self.grid, (len(poles), len(self.grid))), own], axis=1)
        z = np.exp(1j * np.clip(omega, 0.0, math.pi))
        response = 1.0 + np.sum(residues[:, None, :] / (z[:, :, None] - poles[:, None, :]), axis=2)
        peak = np.max(np.abs(response), axis=1)
        return np.where(np.isfinite(peak), peak, np.inf)


class CertifiedGate:
    """The swarm screen plus the certificate, solved only for gains about to reach a loop.

    ``screen`` answers for a whole swarm (:class:`SwarmScreen`); :meth:`certify` and
    :meth:`certify_interval` return the gate's verdict, solved once per (exact gains, stiffness
    interval) and kept: in memory, and in ``store`` (default: :meth:`CertificateStore.default`,
    the compile cache's folder; ``CertificateStore(None)`` for none). A verdict read back from the
    store counts only as :mod:`rtforce.stability.store` says (an accepted one re-checked in
    float64 against the LMIs, else solved); its ``certificate_source`` says which it was. cvxpy is
    imported on the first certificate that must be solved.
    """

    def __init__(self, config: Config, store: CertificateStore | None = None) -> None:
        self.config = config
        self.screen = SwarmScreen(config)
        self.stiffnesses = self.screen.stiffnesses
        self._gate: StabilityGate | None = None
        self._verdicts: dict[tuple, Any] = {}
        self.store = CertificateStore.default() if store is None else store
        self._context: dict | None = None
        self.solved = 0  # certificates actually solved (misses in memory and in the store)
        self.reverified = 0  # accepted verdicts read from the store and re-checked
        self.stored_rejections = 0  # rejections read from the store

    @property
    def gate(self) -> StabilityGate:
        if self._gate is None:
            from rtforce.stability.gate import StabilityGate

            self._gate = StabilityGate(self.config)
        return self._gate

    @property
    def context(self) -> dict | None:
        """What every store key of this gate shares (:func:`~rtforce.stability.store.gate_context`)."""
        if self._context is None and self.store.enabled:
            from rtforce.stability.gate import HINF_MARGIN

            self._context = gate_context(self.config, self.screen.plant, HINF_MARGIN)
        return self._context

    def certify(self, gains: tuple[float, float, float]) -> Verdict:
        """The point verdict of :meth:`StabilityGate.check` at the gate's stiffnesses (cached)."""
        key = (*(float(g) for g in gains), self.stiffnesses)
        if key not in self._verdicts:
            self._verdicts[key] = self._certify(key[:3])
        return self._verdicts[key]

    def stored_verdict(self, gains: tuple[float, float, float]) -> Verdict | None:
        """The accepted point verdict the store holds for ``gains``, its matrices proved again in
        float64; None when a solve must decide (nothing stored, a stored rejection, matrices that
        no longer prove it). Never solves, so never imports cvxpy."""
        verdict = self._read_stored((float(gains[0]), float(gains[1]), float(gains[2])))
        if verdict is None or not verdict.accepted:
            return None
        return self._count(verdict)

    def certify_interval(
        self, gains: tuple[float, float, float], k_lo: float, k_hi: float
    ) -> IntervalVerdict:
        """The verdict of :meth:`StabilityGate.check_interval` over [k_lo, k_hi] N/rad (cached)."""
        key = (*(float(g) for g in gains), ("interval", float(k_lo), float(k_hi)))
        if key not in self._verdicts:
            self._verdicts[key] = self._certify_interval(key[:3], float(k_lo), float(k_hi))
        return self._verdicts[key]

    def _read_stored(self, gains: tuple[float, float, float]) -> Verdict | None:
        """What the store holds for ``gains`` (:func:`stored_point`); None: nothing usable."""
        if self.context is None:
            return None
        entry = self.store.read(point_key(self.context, gains, self.stiffnesses))
        return None if entry is None else stored_point(entry, self.gate, gains)

    def _certify(self, gains: tuple[float, float, float]) -> Verdict:
        verdict = self._read_stored(gains)
        if verdict is not None:
            return self._count(verdict)
        self.solved += 1
        verdict, certificates = self.gate.check_with_certificates(*gains, cross_check=False)
        if self.context is not None:
            key = point_key(self.context, gains, self.stiffnesses)
            self.store.write(key, verdict, point_matrices(certificates))
        return verdict

    def _certify_interval(
        self, gains: tuple[float, float, float], k_lo: float, k_hi: float
    ) -> IntervalVerdict:
        from rtforce.stability.interval_gate import MAX_PIECES

        context = self.context
        store_key = None if context is None else interval_key(context, gains, k_lo, k_hi, MAX_PIECES)
        if store_key is not None and (entry := self.store.read(store_key)) is not None:
            verdict = stored_interval(entry, self.gate, gains, k_lo, k_hi, MAX_PIECES)
            if verdict is not None:
                return self._count(verdict)
        self.solved += 1
        verdict, pieces = self.gate.check_interval_with_certificates(
            *gains, k_lo, k_hi, max_pieces=MAX_PIECES
        )
        if store_key is not None:
            self.store.write(store_key, verdict, interval_matrices(pieces))
        return verdict

    def _count(self, verdict: Any) -> Any:
        if verdict.accepted:
            self.reverified += 1
        else:
            self.stored_rejections += 1
        return verdict


def make_swarm_gate(config: Config) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[..., Any]]:
    """(screen, certify) for :func:`rtforce.tune.tune_offline`, gating with ``config``."""
    gate = CertifiedGate(config)
    return gate.screen, gate.certify
