"""The float64 checks of a certificate's matrices, and what a solve proved: numpy and scipy only.

A solver's answer is never trusted as such: the Lyapunov matrix P and the bounded-real matrix Q it
returns are checked here in float64 (:func:`verify_decay`, :func:`verify_hinf`, and for a
stiffness interval :func:`verify_common_hinf` at both ends), and only what these checks prove
counts. :func:`check_certificate` and :func:`check_common_certificate` are the whole check the
gate makes after a solve, so the same code re-checks the matrices of a past solve read back from
the certificate store (:mod:`rtforce.stability.store`) without cvxpy.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from rtforce.stability.model import BalancedLoop

__all__ = [
    "HINF_ROUNDING",
    "SOLVED",
    "Certificate",
    "IntervalCertificate",
    "check_certificate",
    "check_common_certificate",
    "matrix_digest",
    "verify_common_hinf",
    "verify_decay",
    "verify_hinf",
]

SOLVED = "optimal"  # the status of a verified answer (cvxpy's word)

# relative inflation of the verified H-infinity bound, covering the rounding of the 8x8 algebra
HINF_ROUNDING = 1e-7


@dataclass(frozen=True)
class Certificate:
    """What one solve proved. ``decay``: a verified P exists; ``gamma``: the proved bound (inf if none)."""

    decay: bool
    gamma: float
    status: str
    solver: str
    solve_ms: float
    detail: str = ""
    p: np.ndarray | None = field(default=None, compare=False, repr=False)  # the verified P (as solved)
    q: np.ndarray | None = field(default=None, compare=False, repr=False)  # the Q that proves gamma


def verify_decay(a: np.ndarray, p: np.ndarray, rho: float, eps: float) -> str | None:
    """None if P > 0 and A'PA - rho^2 P <= -(eps/2) I hold in float64, else what fails.

    Half the requested margin is kept for the solver's tolerance; what is left is still a strict
    Lyapunov inequality, many orders of magnitude above the rounding of a 7x7 product.
    """
    if p is None or not np.all(np.isfinite(p)):
        return "no P"
    p = (p + p.T) / 2.0
    if np.linalg.eigvalsh(p)[0] <= 0.5:
        return f"P not >= I/2 (min eig {np.linalg.eigvalsh(p)[0]:.3g})"
    worst = np.linalg.eigvalsh(a.T @ p @ a - rho**2 * p)[-1]
    if not worst <= -eps / 2.0:
        return f"A'PA - rho^2 P has eigenvalue {worst:.3g} > -eps/2"
    return None


def verify_hinf(loop: BalancedLoop, q: np.ndarray) -> float:
    """The H-infinity bound that Q proves for (A, B, C, D), or inf.

    With Q > 0 and N11 = A'QA - Q + C'C < 0 (so A is stable), the dissipation inequality
    ``[A B]'Q[A B] - diag(Q, g) + [C D]'[C D] <= 0`` holds for every g >= g* = n22 + n12' (-N11)^-1 n12
    (the Schur complement of the 8x8 matrix), hence ||S||_inf <= sqrt(g*).

    A solver's Q can miss N11 < 0 by its tolerance (1e-8 relative, against modes at 0.9998); it is
    then repaired once as Q + mu X with A'XA - X = -I (X > 0), which lowers every eigenvalue of
    N11 by mu and changes g* by O(mu). The bound is always the one the matrix finally used proves.
    """
    if q is None or not np.all(np.isfinite(q)):
        return math.inf
    a, b, c, d = loop.a, loop.b, loop.c, loop.d
    q = (q + q.T) / 2.0
    top = _top_eig(a.T @ q @ a - q + np.outer(c, c))
    scale = max(1.0, float(np.max(np.abs(q))))
    if not top < -1e-12 * scale:
        try:
            x = scipy.linalg.solve_discrete_lyapunov(a.T, np.eye(len(a)))
        except (ValueError, np.linalg.LinAlgError):
            return math.inf
        mu = 2.0 * max(top, 0.0) + 1e-10 * scale
        q = q + mu * (x + x.T) / 2.0
        top = _top_eig(a.T @ q @ a - q + np.outer(c, c))
        if not top < -1e-12 * scale:
            return math.inf
    if np.linalg.eigvalsh(q)[0] <= 0.0:
        return math.inf
    n11 = a.T @ q @ a - q + np.outer(c, c)
    n11 = (n11 + n11.T) / 2.0
    n12 = a.T @ q @ b + c * d
    n22 = float(b @ q @ b + d * d)
    g = n22 + float(n12 @ np.linalg.solve(-n11, n12))
    if not (math.isfinite(g) and g > 0):
        return math.inf
    return math.sqrt(g) * (1.0 + HINF_ROUNDING)


def _top_eig(m: np.ndarray) -> float:
    return float(np.linalg.eigvalsh((m + m.T) / 2.0)[-1])


@dataclass(frozen=True)
class IntervalCertificate:
    """What one interval solve proved: ``decay`` (``p``, a verified common P), ``gamma`` (inf if none)."""

    decay: bool
    gamma: float
    status: str
    solver: str
    solve_ms: float
    p: np.ndarray | None = None
    detail: str = ""
    q: np.ndarray | None = field(default=None, compare=False, repr=False)  # the Q that proves gamma


def matrix_digest(p: np.ndarray) -> str:
    """'sha256:...' of a matrix's float64 bytes (C order): names the Lyapunov matrix that was checked."""
    return "sha256:" + hashlib.sha256(np.ascontiguousarray(p, dtype=np.float64).tobytes()).hexdigest()


def verify_common_hinf(ends: tuple[BalancedLoop, BalancedLoop], q: np.ndarray, p: np.ndarray) -> float:
    """The bound on ||S||_inf that one Q proves at both ends (hence on the whole interval), or inf.

    At each end, with ``N11 = A'QA - Q + C'C < 0``, the 8x8 inequality holds for every
    ``g >= n22 + n12' (-N11)^-1 n12``; the largest of the two values is the common g. If Q misses
    N11 < 0 by the solver's tolerance, it is repaired once as ``Q + mu P``, with the verified
    common decay matrix P (``A'PA - P <= -(eps/2) I`` at both ends), so the repaired Q is still one
    matrix for both ends. The bound is always the one the matrix finally used proves.
    """
    if q is None or not np.all(np.isfinite(q)):
        return math.inf
    q = (q + q.T) / 2.0
    scale = max(1.0, float(np.max(np.abs(q))))
    tops = [_top_eig(_n11(loop, q)) for loop in ends]
    if not max(tops) < -1e-12 * scale:
        decrease = min(-_top_eig(loop.a.T @ p @ loop.a - p) for loop in ends)
        if not decrease > 0:
            return math.inf
        mu = (2.0 * max(max(tops), 0.0) + 1e-10 * scale) / decrease
        q = q + mu * (p + p.T) / 2.0
        if not max(_top_eig(_n11(loop, q)) for loop in ends) < -1e-12 * scale:
            return math.inf
    if np.linalg.eigvalsh(q)[0] <= 0.0:
        return math.inf
    g = max(_schur_bound(loop, q) for loop in ends)
    if not (math.isfinite(g) and g > 0):
        return math.inf
    return math.sqrt(g) * (1.0 + HINF_ROUNDING)


def _n11(loop: BalancedLoop, q: np.ndarray) -> np.ndarray:
    return loop.a.T @ q @ loop.a - q + np.outer(loop.c, loop.c)


def _schur_bound(loop: BalancedLoop, q: np.ndarray) -> float:
    n11 = _n11(loop, q)
    n11 = (n11 + n11.T) / 2.0
    n12 = loop.a.T @ q @ loop.b + loop.c * loop.d
    n22 = float(loop.b @ q @ loop.b + loop.d * loop.d)
    try:
        return n22 + float(n12 @ scipy.linalg.solve(-n11, n12, assume_a="pos"))
    except (np.linalg.LinAlgError, ValueError):
        return math.inf


def check_certificate(
    loop: BalancedLoop, p: np.ndarray | None, q: np.ndarray | None, rho: float, eps: float
) -> tuple[float, str]:
    """(gamma, "") when P proves the decay faster than ``rho`` (:func:`verify_decay`, margin
    ``eps``) and Q the bound gamma on ||S||_inf (:func:`verify_hinf`); (inf, what fails) otherwise."""
    problem = verify_decay(loop.a, p, rho, eps)
    if problem is not None:
        return math.inf, f"decay certificate failed the float64 check ({problem})"
    gamma = verify_hinf(loop, q)
    if not math.isfinite(gamma):
        return math.inf, "sensitivity bound failed the float64 check"
    return gamma, ""


def check_common_certificate(
    ends: tuple[BalancedLoop, BalancedLoop],
    p: np.ndarray | None,
    q: np.ndarray | None,
    rho: float,
    eps: float,
) -> tuple[float, str, np.ndarray | None]:
    """(gamma, "", P symmetrised) when one P proves the decay at both ends of an interval and one Q
    the bound gamma there (:func:`verify_common_hinf`); (inf, what fails, None) otherwise."""
    failed = [f for f in (verify_decay(loop.a, p, rho, eps) for loop in ends) if f]
    if failed:
        return math.inf, f"common decay certificate failed the float64 check ({failed[0]})", None
    p = (p + p.T) / 2.0
    gamma = verify_common_hinf(ends, q, p)
    if not math.isfinite(gamma):
        return math.inf, "common sensitivity bound failed the float64 check", None
    return gamma, "", p
