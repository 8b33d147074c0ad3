"""The gate over a stiffness interval: (M, K, B) certified for every k_env in [k_lo, k_hi].

Accepted only if one solve returned a Lyapunov matrix P and a matrix Q common to both ends of the
interval, both checked in float64 there, proving for every k in the interval that every mode decays
faster than ``rho`` and that ``||S||_inf <= gamma <= 1 / min_modulus_margin`` (the same thresholds
as the gate at one stiffness; docs/stability.md, section 11). A pre-filter rejects at once a
candidate with spectral radius >= rho at one of a few stiffnesses across the interval (no
certificate can exist then); it never accepts.

The interval must lie in the product's envelope, ``[model] k_env_range``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from rtforce.core.config import Config
from rtforce.core.errors import UsageError
from rtforce.stability.lmi import SOLVED, IntervalCertificate, check_common_certificate, matrix_digest
from rtforce.stability.margins import certified_margins
from rtforce.stability.model import AffineLoop, BalancedLoop, affine_loop, balance, in_basis
from rtforce.stability.verdicts import INTERVAL_VERDICT_KEYS, SOLVED_SOURCE, verdict_json

if TYPE_CHECKING:
    from rtforce.stability.gate import StabilityGate
    from rtforce.stability.interval import DirectIntervalProblem, IntervalProblem

__all__ = [
    "IntervalGate",
    "IntervalVerdict",
    "StoredPiece",
    "check_interval_bounds",
    "k_env_envelope",
    "parse_k_env_range",
]

# (k_a, k_b, P, Q, solver): one certified piece of a past solve, as IntervalGate.recheck takes it
StoredPiece = tuple[float, float, np.ndarray, np.ndarray, str]
# certifies [lo, hi] in pieces: (loop, lo, hi, max_pieces) -> (pieces, the piece that failed or None)
_PieceProver = Callable[[AffineLoop, float, float, int], tuple[list, tuple | None]]

PREFILTER_POINTS = 17  # stiffnesses, geometrically spaced over the interval, whose eigenvalues are checked
# A common P over a wide interval does not exist for lightly damped loops (their modes turn with k):
# the interval is then halved, each piece with its own P, up to this many pieces
MAX_PIECES = 8
GRID_POINTS = 240  # frequencies of the sensitivity pre-filter, log-spaced from 0.01 rad/s to Nyquist


# statuses, one word each for scripts: why a verdict is what it is
CERTIFIED = "certified"
UNSTABLE = "unstable"  # a spectral radius >= 1 at one of the pre-filter's stiffnesses
TOO_SLOW = "too_slow"  # a spectral radius in [rho, 1) there
MARGIN = "modulus_margin"  # |S| above gamma_max on the frequency grid at an end: a fact, not a bound
NO_CERTIFICATE = "no_certificate"  # no common P and Q found (or none verified) on some piece
MARGIN_NOT_CERTIFIED = "margin_not_certified"  # decay proved, the proved bound on ||S|| too high
INVALID = "invalid_gains"


@dataclass(frozen=True)
class IntervalVerdict:
    """The gate's answer for one gain set over ``[k_lo, k_hi]`` (N/rad).

    ``gamma`` bounds ||S||_inf at every stiffness of the interval (inf when none was proved), the
    margins follow from it as in :class:`~rtforce.stability.gate.Verdict`. ``spectral_radius`` is the
    largest over the pre-filter's stiffnesses. ``pieces`` are the sub-intervals certified, each with
    its own Lyapunov matrix (one piece: one P for the whole interval); ``p_digest`` names those
    matrices (their float64 bytes stacked, each in the basis of its piece's loop at the piece's
    geometric midpoint); empty unless accepted.
    ``solve_ms`` is the time in the solver(s), ``check_ms`` the whole check. ``certificate_source``
    as in :class:`~rtforce.stability.gate.Verdict` (not in ``to_json()``).
    """

    accepted: bool
    status: str
    reason: str
    k_lo: float
    k_hi: float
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
    p_digest: str
    solver: str = ""
    pieces: tuple[tuple[float, float], ...] = ()
    check_ms: float = math.nan
    certificate_source: str = field(default=SOLVED_SOURCE, compare=False)

    def to_json(self) -> dict:
        """Strict-JSON-ready: the CLI's keys first; non-finite numbers become None."""
        return verdict_json(self, INTERVAL_VERDICT_KEYS)


def k_env_envelope(config: Config) -> tuple[float, float]:
    """The stiffness envelope the product promises (N/rad): ``[model] k_env_range``."""
    lo, hi = config.model.k_env_range
    return float(lo), float(hi)


def check_interval_bounds(k_lo: float, k_hi: float, envelope: tuple[float, float]) -> tuple[float, float]:
    """(k_lo, k_hi) as floats, or UsageError naming the problem (non-finite, empty, outside ``envelope``)."""
    try:
        lo, hi = float(k_lo), float(k_hi)
    except (TypeError, ValueError):
        raise UsageError(f"k_env interval: expected two numbers, got {k_lo!r}, {k_hi!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise UsageError(f"k_env interval: LO and HI must be finite numbers, got {lo!r}, {hi!r}")
    if not lo < hi:
        raise UsageError(f"k_env interval: LO must be < HI, got {lo:g} >= {hi:g}")
    env_lo, env_hi = envelope
    if lo < env_lo or hi > env_hi:
        raise UsageError(
            f"k_env interval [{lo:g}, {hi:g}] is outside the envelope [{env_lo:g}, {env_hi:g}] N/rad "
            "([model] k_env_range)"
        )
    return lo, hi


def parse_k_env_range(text: str, config: Config, option: str = "--k-env-range") -> tuple[float, float]:
    """'LO,HI' (N/rad) -> an interval inside ``config``'s envelope, or UsageError naming ``option``."""
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 2:
        raise UsageError(f"{option}: expected LO,HI as two numbers, got {text!r}")
    try:
        return check_interval_bounds(values[0], values[1], k_env_envelope(config))
    except UsageError as err:
        raise UsageError(f"{option}: {err}") from None


class IntervalGate:
    """Interval verdicts with one :class:`~rtforce.stability.gate.StabilityGate`'s model and thresholds.

    With ``[gate] solver = "clarabel"`` each piece goes to Clarabel directly; a piece without a
    verified answer (infeasible or indecisive) is halved, which both lowers the conservatism of one
    common P and improves the conditioning, instead of a slow fallback solver. With another solver
    configured, the cvxpy problem with the gate's solvers (and fallback) decides. Either answer is
    re-checked in float64 before it counts. The solvers (and cvxpy) are loaded on the first check
    (:meth:`check`); :meth:`recheck` needs none.
    """

    def __init__(self, gate: StabilityGate, *, hinf_margin: float) -> None:
        self.gate = gate
        self.envelope = k_env_envelope(gate.config)
        self.lmi_margin = gate.config.gate.lmi_margin
        self._use_direct = gate.solvers[0] == "CLARABEL"
        self.direct: DirectIntervalProblem | None = None
        self._hinf_margin = hinf_margin
        self._fallback: IntervalProblem | None = None

    def _load_solvers(self) -> None:
        """The direct Clarabel problem, made once (it imports rtforce.stability.interval, so cvxpy)."""
        if self._use_direct and self.direct is None:
            from rtforce.stability.interval import DirectIntervalProblem

            self.direct = DirectIntervalProblem(lmi_margin=self.lmi_margin, hinf_margin=self._hinf_margin)

    def _cvxpy_problem(self) -> IntervalProblem:
        if self._fallback is None:  # compiled on first need: most verdicts never get here
            from rtforce.stability.interval import IntervalProblem

            self._fallback = IntervalProblem(
                lmi_margin=self.lmi_margin, hinf_margin=self._hinf_margin, solvers=self.gate.solvers
            )
        return self._fallback

    def check(
        self,
        mass: float,
        spring: float,
        damper: float,
        k_lo: float,
        k_hi: float,
        *,
        max_pieces: int = MAX_PIECES,
    ) -> IntervalVerdict:
        """The verdict for (M, K, B) over [k_lo, k_hi] N/rad; UsageError for an invalid interval.

        ``max_pieces`` bounds the split of the interval (1: one common P for all of it)."""
        return self.check_with_certificates(mass, spring, damper, k_lo, k_hi, max_pieces=max_pieces)[0]

    def check_with_certificates(
        self,
        mass: float,
        spring: float,
        damper: float,
        k_lo: float,
        k_hi: float,
        *,
        max_pieces: int = MAX_PIECES,
    ) -> tuple[IntervalVerdict, tuple[tuple[float, float, IntervalCertificate], ...]]:
        """:meth:`check`'s verdict and the pieces certified, (k_a, k_b, certificate) each, in order."""
        self._load_solvers()  # before the clock starts, as a constructed gate had them
        return self._check(mass, spring, damper, k_lo, k_hi, max_pieces, self._certify_pieces)

    def recheck(
        self,
        mass: float,
        spring: float,
        damper: float,
        k_lo: float,
        k_hi: float,
        pieces: tuple[StoredPiece, ...],
        *,
        max_pieces: int = MAX_PIECES,
    ) -> IntervalVerdict | None:
        """The verdict :meth:`check` gives when the stored ``pieces`` of a past solve stand in for
        the solves: they must tile [k_lo, k_hi] in at most ``max_pieces`` pieces, and each piece's
        P and Q go through the float64 check every solver's answer goes through
        (:func:`~rtforce.stability.lmi.check_common_certificate`, same margins, same basis: the
        loop at the piece's geometric midpoint, built again). The pre-filters run as in
        :meth:`check`. None unless that verdict accepts: then a solve must decide. Needs no cvxpy."""

        def stored(loop: AffineLoop, lo: float, hi: float, limit: int):
            ordered = sorted(pieces, key=lambda piece: piece[0])
            starts, ends = [a for a, *_ in ordered], [b for _, b, *_ in ordered]
            tiled = (
                starts == [lo, *ends[:-1]]
                and ends[-1:] == [hi]
                and all(a < b for a, b in zip(starts, ends, strict=True))
            )
            if not (tiled and len(ordered) <= limit):
                failed = IntervalCertificate(False, math.inf, "not stored", "", 0.0, detail="not a tiling")
                return [], (lo, hi, failed)
            done = []
            for a, b, p, q, solver in ordered:
                both = self._ends(loop, a, b)
                gamma, failure, p_sym = check_common_certificate(both, p, q, self.gate.rho, self.lmi_margin)
                certificate = (
                    IntervalCertificate(False, math.inf, "unverified", solver, 0.0, detail=failure)
                    if failure
                    else IntervalCertificate(True, gamma, SOLVED, solver, 0.0, p_sym, q=q)
                )
                if not (certificate.decay and certificate.gamma <= self.gate.max_gamma):
                    return done, (a, b, certificate)
                done.append((a, b, certificate))
            return done, None

        verdict, _ = self._check(mass, spring, damper, k_lo, k_hi, max_pieces, stored)
        return verdict if verdict.accepted else None

    def _check(
        self,
        mass: float,
        spring: float,
        damper: float,
        k_lo: float,
        k_hi: float,
        max_pieces: int,
        certify_pieces: _PieceProver,
    ) -> tuple[IntervalVerdict, tuple[tuple[float, float, IntervalCertificate], ...]]:
        start = time.perf_counter()
        lo, hi = check_interval_bounds(k_lo, k_hi, self.envelope)
        gains = (float(mass), float(spring), float(damper))
        if not all(math.isfinite(g) and g > 0 for g in gains):
            verdict = self._verdict(gains, lo, hi, INVALID, "gains must be finite and > 0", math.nan)
            return replace(verdict, check_ms=_ms(start)), ()
        config = self.gate.config
        loop = affine_loop(
            self.gate.plant, kp=config.pi.kp, ki=config.pi.ki, mass=gains[0], spring=gains[1], damper=gains[2]
        )
        if not np.all(np.isfinite(loop.a0)):  # e.g. M = 1e-300: no impedance filter at this rate
            verdict = self._verdict(gains, lo, hi, INVALID, "gains give no finite impedance filter", math.nan)
            return replace(verdict, check_ms=_ms(start)), ()
        stiffnesses = np.geomspace(lo, hi, PREFILTER_POINTS)
        radii = [np.max(np.abs(np.linalg.eigvals(loop.at(k).a))) for k in stiffnesses]
        radius = float(max(radii))
        rho = self.gate.rho
        if not radius < rho:
            worst = float(stiffnesses[int(np.argmax(radii))])
            status = UNSTABLE if not radius < 1.0 else TOO_SLOW
            what = status.replace("_", " ")
            reason = f"{what}: spectral radius {radius:.7f} >= rho {rho:.7f} at k_env {worst:g}"
            return replace(self._verdict(gains, lo, hi, status, reason, radius), check_ms=_ms(start)), ()
        peak = self._sensitivity_peak(loop, (lo, hi))
        if peak is not None:
            k_env, value, omega = peak
            reason = (
                f"modulus margin {1.0 / value:.4f} < {1.0 / self.gate.max_gamma:.4f} at k_env {k_env:g} "
                f"(|S| = {value:.4f} at {omega:.4g} rad/s)"
            )
            verdict = self._verdict(gains, lo, hi, MARGIN, reason, radius)
            return replace(verdict, check_ms=_ms(start)), ()
        pieces, failed = certify_pieces(loop, lo, hi, max_pieces)
        solve_ms = sum(c.solve_ms for _, _, c in pieces) + (failed[2].solve_ms if failed else 0.0)
        if failed is not None:
            verdict = self._refusal(gains, lo, hi, radius, failed, len(pieces) + 1)
        else:
            gamma = max(c.gamma for _, _, c in pieces)
            reason = f"certified over k_env [{lo:g}, {hi:g}]"
            if len(pieces) > 1:
                reason += f" in {len(pieces)} pieces"
            verdict = replace(
                self._verdict(gains, lo, hi, CERTIFIED, reason, radius, gamma),
                pieces=tuple((a, b) for a, b, _ in pieces),
                p_digest=matrix_digest(np.vstack([c.p for _, _, c in pieces])),
                solver="/".join(sorted({c.solver for _, _, c in pieces})),
            )
        return replace(verdict, solve_ms=solve_ms, check_ms=_ms(start)), tuple(pieces)

    def _sensitivity_peak(self, loop: AffineLoop, stiffnesses) -> tuple[float, float, float] | None:
        """(k_env, |S|, omega) where |S| on a frequency grid already exceeds the allowed gamma, or None.

        |S| on a grid is a lower bound on ||S||_inf, so a value above gamma_max proves that no
        certificate can meet the modulus margin: a sound, cheap reason to refuse (never to accept).
        """
        if not math.isfinite(self.gate.max_gamma):
            return None
        grid = np.logspace(-2.0, math.log10(math.pi / loop.ts), GRID_POINTS)
        z = np.exp(1j * grid * loop.ts)
        for k_env in stiffnesses:
            closed = loop.at(k_env)
            shifted = z[:, None, None] * np.eye(len(closed.a)) - closed.a
            response = np.abs(closed.c @ np.linalg.solve(shifted, closed.b[:, None]).squeeze(-1).T + closed.d)
            index = int(np.argmax(response))
            if response[index] > self.gate.max_gamma:
                return float(k_env), float(response[index]), float(grid[index])
        return None

    def _certify_pieces(self, loop: AffineLoop, lo: float, hi: float, max_pieces: int):
        """Certify [lo, hi], halving (geometrically) a piece whose common certificate fails.

        Returns (the certified pieces, sorted, each (k_a, k_b, certificate); None) or
        (what was certified so far; the (k_a, k_b, certificate) that failed with no piece left to
        split it into). At most ``2 max_pieces - 1`` solves.
        """
        pending, done = [(lo, hi)], []
        while pending:
            a, b = pending.pop()
            certificate = self._solve(self._ends(loop, a, b), self.gate.rho)
            if certificate.decay and certificate.gamma <= self.gate.max_gamma:
                done.append((a, b, certificate))
            elif len(done) + len(pending) + 2 <= max_pieces:
                middle = math.sqrt(a * b)
                pending += [(middle, b), (a, middle)]
            else:
                return sorted(done, key=lambda piece: piece[0]), (a, b, certificate)
        return sorted(done, key=lambda piece: piece[0]), None

    @staticmethod
    def _ends(loop: AffineLoop, a: float, b: float) -> tuple[BalancedLoop, BalancedLoop]:
        """The loop at k_env a and b, in one basis: the balanced loop at the geometric midpoint."""
        basis = balance(loop.at(math.sqrt(a * b)))  # one transform for both ends of the piece
        return in_basis(loop.at(a), basis), in_basis(loop.at(b), basis)

    def _solve(self, ends, rho: float) -> IntervalCertificate:
        self._load_solvers()
        if self.direct is not None:
            return self.direct.solve(ends, rho)
        return self._cvxpy_problem().solve(ends, rho)

    def _refusal(self, gains, lo, hi, radius, failed, pieces: int) -> IntervalVerdict:
        a, b, certificate = failed
        where = f"on k_env [{a:.6g}, {b:.6g}]" + (
            f" (of [{lo:g}, {hi:g}], {pieces} pieces)" if pieces > 1 else ""
        )
        if not certificate.decay:
            detail = f": {certificate.detail}" if certificate.detail else ""
            reason = (
                f"no common certificate at rho {self.gate.rho:.7f} {where} ({certificate.status}{detail})"
            )
            return replace(
                self._verdict(gains, lo, hi, NO_CERTIFICATE, reason, radius), solver=certificate.solver
            )
        reason = (
            f"modulus margin not certified: proved >= {1.0 / certificate.gamma:.4f} only, "
            f"{1.0 / self.gate.max_gamma:.4f} needed (||S||inf <= {certificate.gamma:.4f}) {where}"
        )
        verdict = self._verdict(gains, lo, hi, MARGIN_NOT_CERTIFIED, reason, radius, certificate.gamma)
        return replace(verdict, solver=certificate.solver)

    def _verdict(self, gains, lo, hi, status, reason, radius, gamma=math.inf) -> IntervalVerdict:
        modulus, gain, phase = certified_margins(gamma)
        return IntervalVerdict(
            accepted=status == CERTIFIED,
            status=status,
            reason=reason,
            k_lo=lo,
            k_hi=hi,
            mass=gains[0],
            spring=gains[1],
            damper=gains[2],
            spectral_radius=float(radius),
            rho=self.gate.rho,
            gamma=float(gamma),
            modulus_margin=modulus,
            gain_margin=gain,
            phase_margin_deg=phase,
            solve_ms=0.0,
            p_digest="",
        )


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3
