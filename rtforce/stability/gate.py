"""The stability gate: no (M, K, B) is applied unless a convex certificate proves it stable, with margin.

A candidate is accepted only if, for the stiffness the controller assumes (``[model] k_env``; the
gate never reads ``[plant]``, the emulator's truth), one solve of
:class:`~rtforce.stability.certificates.CertificateProblem` returned

1. a Lyapunov matrix P, checked in float64, proving that every mode decays faster than
   ``rho = exp(-decay_rate * ts)`` per sample, and
2. a matrix Q, checked likewise, proving ``||S||_inf <= gamma`` with ``gamma <= 1 / min_modulus_margin``,
   where S = e / r is the sensitivity at the force measurement.

A cheap pre-filter rejects at once a candidate whose spectral radius is >= rho (no certificate can
exist); it never accepts. The eigenvalues and python-control's margins are reported beside the
certificate as cross-checks; they do not decide.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from rtforce.core.config import Config
from rtforce.core.errors import ConfigError
from rtforce.core.physics import DiscretePlant, configured_plant
from rtforce.stability.lmi import SOLVED, Certificate, check_certificate
from rtforce.stability.margins import certified_margins, classical_margins
from rtforce.stability.model import BalancedLoop, balance, closed_loop
from rtforce.stability.verdicts import SOLVED_SOURCE, VERDICT_KEYS, verdict_json

if TYPE_CHECKING:
    from rtforce.stability.certificates import CertificateProblem
    from rtforce.stability.interval_gate import IntervalVerdict, StoredPiece

__all__ = ["StabilityGate", "StoredMatrices", "Verdict", "certify_interval", "make_gate_screen"]

# (P, Q, solver) of a past solve at one stiffness, as :meth:`StabilityGate.recheck` takes them
StoredMatrices = tuple[np.ndarray, np.ndarray, str]
# how the decay and H-infinity certificates are found at one stiffness: (balanced loop, k_env) -> proof
_Prover = Callable[[BalancedLoop, float], Certificate]

HINF_MARGIN = 1e-6  # strictness of the bounded-real LMI (its Q is not normalised)


@dataclass(frozen=True)
class Verdict:
    """The gate's answer for one gain set; worst case over the stiffnesses checked.

    ``gamma`` is the certified bound on ||S||_inf (inf when none was proved) and the three margins
    follow from it: modulus 1/gamma, gain gamma/(gamma-1), phase 2 asin(1/(2 gamma)). ``solve_ms``
    is the time in cvxpy and the solver (0 when the pre-filter answered), ``check_ms`` the whole
    check. The ``pc_`` fields are python-control's margins of the same loop, with its sign (NaN when
    not computed, and when the closed loop is unstable: spectral radius >= 1).
    ``certificate_source`` says where the matrices came from ("solved" now, or read back from the
    certificate store and checked again, :mod:`rtforce.stability.store`); it is not in ``to_json()``.
    """

    accepted: bool
    reason: str
    mass: float
    spring: float
    damper: float
    spectral_radius: float
    rho: float
    gamma: float
    modulus_margin: float
    gain_margin: float
    phase_margin_deg: float
    solve_ms: float
    solver: str
    k_env: float
    check_ms: float = math.nan
    pc_gain_margin: float = math.nan
    pc_phase_margin_deg: float = math.nan
    pc_modulus_margin: float = math.nan
    certificate_source: str = field(default=SOLVED_SOURCE, compare=False)

    def to_json(self) -> dict:
        """Strict-JSON-ready: the CLI's keys first; non-finite numbers become None."""
        return verdict_json(self, VERDICT_KEYS)


class StabilityGate:
    """Built once per configuration; cvxpy is imported and its problem compiled on the first solve
    (:attr:`problem`), so a gate that only re-checks stored matrices (:meth:`recheck`) needs none."""

    def __init__(self, config: Config) -> None:
        gate = config.gate
        self.config = config
        self.ts = config.loop.ts
        self.rho = math.exp(-gate.decay_rate * self.ts)
        self.max_gamma = math.inf if gate.min_modulus_margin == 0.0 else 1.0 / gate.min_modulus_margin
        floor = config.pi.ki / config.pi.kp
        if gate.decay_rate >= floor:
            raise ConfigError(
                f"[gate] decay_rate: must be < Ki/Kp = {floor:.4g} 1/s (every loop of this structure keeps "
                f"a mode near the PI zero, so nothing could be accepted), got {gate.decay_rate!r}"
            )
        self.plant: DiscretePlant = configured_plant(config)
        self.stiffnesses = (config.model.k_env,)
        solvers = [gate.solver.upper()]
        if gate.fallback_solver != "none" and gate.fallback_solver != gate.solver:
            solvers.append(gate.fallback_solver.upper())
        self.solvers = tuple(solvers)
        self.lmi_margin = gate.lmi_margin
        self._problem: CertificateProblem | None = None
        self._interval_gate = None

    @property
    def problem(self) -> CertificateProblem:
        """The cvxpy problem of the certificates, compiled on first use (cvxpy imported then)."""
        if self._problem is None:
            from rtforce.stability.certificates import CertificateProblem

            self._problem = CertificateProblem(
                lmi_margin=self.lmi_margin, hinf_margin=HINF_MARGIN, solvers=self.solvers
            )
        return self._problem

    def loop(self, mass: float, spring: float, damper: float, k_env: float | None = None):
        """The closed loop (:class:`~rtforce.stability.model.ClosedLoop`) of one gain set."""
        return closed_loop(
            self.plant,
            kp=self.config.pi.kp,
            ki=self.config.pi.ki,
            k_env=self.config.model.k_env if k_env is None else k_env,
            mass=mass,
            spring=spring,
            damper=damper,
        )

    def check(self, mass: float, spring: float, damper: float, *, cross_check: bool = True) -> Verdict:
        """The verdict for (M, K, B); ``cross_check`` adds python-control's margins (about 10 ms)."""
        return self.check_with_certificates(mass, spring, damper, cross_check=cross_check)[0]

    def check_with_certificates(
        self, mass: float, spring: float, damper: float, *, cross_check: bool = True
    ) -> tuple[Verdict, tuple[tuple[float, Certificate], ...]]:
        """:meth:`check`'s verdict and the certificates solved for it, (k_env, certificate) for
        each stiffness that got a solve: an accepted verdict's hold the P and Q that prove it."""
        self.problem  # noqa: B018 - compiled before the clock starts, as a constructed gate had it
        return self._check(mass, spring, damper, cross_check, self._solve)

    def recheck(
        self, mass: float, spring: float, damper: float, matrices: Mapping[float, StoredMatrices]
    ) -> Verdict | None:
        """The verdict :meth:`check` (without cross-check) gives when, at each stiffness, the
        matrices ``matrices[k_env]`` of a past solve stand in for a new solve: the loop is built
        again and they go through the float64 check that every solver's answer goes through
        (:func:`~rtforce.stability.lmi.check_certificate`, same margins). None unless that verdict
        accepts: then a solve must decide. Needs no cvxpy."""

        def stored(balanced: BalancedLoop, k_env: float) -> Certificate:
            if k_env not in matrices:
                return Certificate(False, math.inf, "not stored", "", 0.0, f"no matrices for k_env {k_env:g}")
            p, q, solver = matrices[k_env]
            gamma, failure = check_certificate(balanced, p, q, self.rho, self.lmi_margin)
            if failure:
                return Certificate(False, math.inf, "unverified", solver, 0.0, failure)
            return Certificate(True, gamma, SOLVED, solver, 0.0, p=p, q=q)

        verdict, _ = self._check(mass, spring, damper, False, stored)
        return verdict if verdict.accepted else None

    def _solve(self, balanced: BalancedLoop, k_env: float) -> Certificate:
        return self.problem.solve(balanced, self.rho)

    def _check(
        self, mass: float, spring: float, damper: float, cross_check: bool, prove: _Prover
    ) -> tuple[Verdict, tuple[tuple[float, Certificate], ...]]:
        start = time.perf_counter()
        gains = (float(mass), float(spring), float(damper))
        if not all(math.isfinite(g) and g > 0 for g in gains):
            verdict = self._verdict(gains, False, "gains must be finite and > 0", math.nan, math.inf)
            return _replace(verdict, check_ms=(time.perf_counter() - start) * 1e3), ()
        verdicts, certificates = [], []
        for k_env in self.stiffnesses:
            verdict, certificate = self._check_one(gains, k_env, cross_check, prove)
            verdicts.append(verdict)
            if certificate is not None:
                certificates.append((k_env, certificate))
            if not verdict.accepted:
                break  # one stiffness without a certificate is enough
        rejected = [v for v in verdicts if not v.accepted]
        worst = rejected[0] if rejected else max(verdicts, key=lambda v: v.gamma)
        extra = "" if len(self.stiffnesses) == 1 or not rejected else f" (of k_env {list(self.stiffnesses)})"
        verdict = _replace(
            worst,
            reason=worst.reason + extra,
            spectral_radius=max(v.spectral_radius for v in verdicts),
            solve_ms=sum(v.solve_ms for v in verdicts),
            check_ms=(time.perf_counter() - start) * 1e3,
        )
        return verdict, tuple(certificates)

    def check_interval(
        self,
        mass: float,
        spring: float,
        damper: float,
        k_lo: float,
        k_hi: float,
        *,
        max_pieces: int | None = None,
    ) -> IntervalVerdict:
        """The :class:`~rtforce.stability.interval_gate.IntervalVerdict` for (M, K, B) over every
        k_env in [k_lo, k_hi] N/rad; UsageError when the interval is empty, not finite or outside
        the envelope (``[model] k_env_range``). ``max_pieces`` bounds the split of the interval
        (1: one Lyapunov matrix for all of it; default ``interval_gate.MAX_PIECES``)."""
        verdict, _ = self.check_interval_with_certificates(
            mass, spring, damper, k_lo, k_hi, max_pieces=max_pieces
        )
        return verdict

    def check_interval_with_certificates(
        self,
        mass: float,
        spring: float,
        damper: float,
        k_lo: float,
        k_hi: float,
        *,
        max_pieces: int | None = None,
    ):
        """:meth:`check_interval`'s verdict and the certified pieces, (k_a, k_b, certificate) each
        (those of an accepted verdict hold the common P and Q of their piece)."""
        from rtforce.stability.interval_gate import MAX_PIECES

        pieces = MAX_PIECES if max_pieces is None else max_pieces
        return self.interval_gate.check_with_certificates(mass, spring, damper, k_lo, k_hi, max_pieces=pieces)

    def recheck_interval(
        self,
        mass: float,
        spring: float,
        damper: float,
        k_lo: float,
        k_hi: float,
        pieces: tuple[StoredPiece, ...],
        *,
        max_pieces: int | None = None,
    ) -> IntervalVerdict | None:
        """The verdict :meth:`check_interval` gives with the stored ``pieces`` of a past solve
        checked again in float64 in place of the solves
        (:meth:`~rtforce.stability.interval_gate.IntervalGate.recheck`); None unless it accepts."""
        from rtforce.stability.interval_gate import MAX_PIECES

        limit = MAX_PIECES if max_pieces is None else max_pieces
        return self.interval_gate.recheck(mass, spring, damper, k_lo, k_hi, pieces, max_pieces=limit)

    @property
    def interval_gate(self):
        """The :class:`~rtforce.stability.interval_gate.IntervalGate` of this gate (made on first use)."""
        if self._interval_gate is None:
            from rtforce.stability.interval_gate import IntervalGate

            self._interval_gate = IntervalGate(self, hinf_margin=HINF_MARGIN)
        return self._interval_gate

    def _check_one(
        self, gains, k_env: float, cross_check: bool, prove: _Prover
    ) -> tuple[Verdict, Certificate | None]:
        loop = self.loop(*gains, k_env=k_env)
        balanced = balance(loop)
        radius = balanced.spectral_radius()
        # margins of an unstable closed loop mislead (python-control may call them positive): null
        pc = classical_margins(loop) if cross_check and radius < 1.0 else None
        if not radius < self.rho:
            what = "unstable" if not radius < 1.0 else "too slow"
            reason = f"{what}: spectral radius {radius:.7f} >= rho {self.rho:.7f} (at k_env {k_env:g})"
            return self._verdict(gains, False, reason, radius, math.inf, k_env=k_env, pc=pc), None
        cert = prove(balanced, k_env)
        if not cert.decay:
            reason = f"no certificate at rho {self.rho:.7f} ({cert.status}: {cert.detail}) at k_env {k_env:g}"
            verdict = self._verdict(gains, False, reason, radius, math.inf, k_env=k_env, pc=pc)
            return _replace(verdict, solver=cert.solver, solve_ms=cert.solve_ms), cert
        if cert.gamma > self.max_gamma:
            reason = (
                f"modulus margin {1.0 / cert.gamma:.4f} < {1.0 / self.max_gamma:.4f} "
                f"(||S||inf <= {cert.gamma:.4f}) at k_env {k_env:g}"
            )
            accepted = False
        else:
            reason, accepted = "certified", True
        verdict = self._verdict(gains, accepted, reason, radius, cert.gamma, k_env=k_env, pc=pc)
        return _replace(verdict, solver=cert.solver, solve_ms=cert.solve_ms), cert

    def _verdict(self, gains, accepted, reason, radius, gamma, *, k_env=None, pc=None) -> Verdict:
        modulus, gain, phase = certified_margins(gamma)
        return Verdict(
            accepted=accepted,
            reason=reason,
            mass=gains[0],
            spring=gains[1],
            damper=gains[2],
            spectral_radius=float(radius),
            rho=self.rho,
            gamma=float(gamma),
            modulus_margin=modulus,
            gain_margin=gain,
            phase_margin_deg=phase,
            solve_ms=0.0,
            solver="",
            k_env=self.config.model.k_env if k_env is None else k_env,
            pc_gain_margin=pc.gain_margin if pc else math.nan,
            pc_phase_margin_deg=pc.phase_margin_deg if pc else math.nan,
            pc_modulus_margin=pc.modulus_margin if pc else math.nan,
        )

    def screen(self, positions: np.ndarray) -> np.ndarray:
        """Which rows (M, K, B) of ``positions`` may be applied: tune_offline's ``screen``."""
        positions = np.atleast_2d(np.asarray(positions, dtype=float))
        return np.array([self.check(*row, cross_check=False).accepted for row in positions], dtype=bool)


def _replace(verdict: Verdict, **changes) -> Verdict:
    return replace(verdict, **changes)


def certify_interval(
    gains: tuple[float, float, float],
    k_lo: float,
    k_hi: float,
    config: Config,
    *,
    gate: StabilityGate | None = None,
):
    """The gate's :class:`~rtforce.stability.interval_gate.IntervalVerdict` for ``gains`` (M, K, B)
    over every k_env in [k_lo, k_hi] N/rad. Pass ``gate`` (built for ``config``) to reuse its
    compiled problems across calls; UsageError for an invalid interval."""
    gate = StabilityGate(config) if gate is None else gate
    return gate.check_interval(*gains, k_lo, k_hi)


def make_gate_screen(config: Config) -> Callable[[np.ndarray], np.ndarray]:
    """A ``screen(positions) -> bool mask`` for :func:`rtforce.tune.tune_offline`, gating with ``config``."""
    return StabilityGate(config).screen
