"""Convex certificates for one closed loop: a decay-rate Lyapunov LMI and a bounded-real-lemma bound.

Both are posed in the balanced real-Schur basis of :func:`rtforce.stability.model.balance`, in one
cvxpy problem built once with Parameters (DPP) and re-solved per candidate:

- decay:  P >= I,  A'PA - rho^2 P <= -eps I                      (so every mode decays faster than rho^k)
- H-inf:  [A B]'Q[A B] - diag(Q, g) + [C D]'[C D] <= -delta I      (so ||S||_inf^2 <= g), minimize g

The quadratic terms A'PA and [A B]'Q[A B] enter *linearly in the variables* through the lifted
parameters kron(A', A') and kron(W', W') (vec(X'PX) = kron(X', X') vec(P)). This is the same LMI as
the Schur-complement form [[rho^2 P - eps I, A'P], [PA, P]] >= 0, with cones of size 7 and 8 instead
of 14 and 16, which makes a Clarabel solve about three times faster (docs/stability.md).

Nothing the solver returns is trusted as such: a status other than "optimal" is not a certificate,
and an "optimal" one is re-checked in float64 (:func:`verify_decay`, :func:`verify_hinf`). Only a
verified P proves the decay, and the H-infinity bound reported is the one the returned Q proves.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import scipy.linalg

from rtforce.stability.model import N_STATES, BalancedLoop

__all__ = ["Certificate", "CertificateProblem", "verify_decay", "verify_hinf"]

SOLVED = "optimal"
INFEASIBLE = (cp.INFEASIBLE,)

# relative inflation of the verified H-infinity bound, covering the rounding of the 8x8 algebra
_HINF_ROUNDING = 1e-7


@dataclass(frozen=True)
class Certificate:
    """What one solve proved. ``decay``: a verified P exists; ``gamma``: the proved bound (inf if none)."""

    decay: bool
    gamma: float
    status: str
    solver: str
    solve_ms: float
    detail: str = ""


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
    return math.sqrt(g) * (1.0 + _HINF_ROUNDING)


def _top_eig(m: np.ndarray) -> float:
    return float(np.linalg.eigvalsh((m + m.T) / 2.0)[-1])


class CertificateProblem:
    """The parametrized problem; :meth:`solve` sets the parameters from a balanced loop and solves.

    ``solvers`` is tried in order: the next one only when the previous gave no decisive answer
    (an error, an inaccurate status, or an "optimal" answer that fails the float64 check). An
    "infeasible" answer is decisive: the candidate is rejected without trying the next solver.
    """

    def __init__(self, *, lmi_margin: float, hinf_margin: float, solvers: tuple[str, ...]) -> None:
        n = N_STATES
        self.eps = lmi_margin
        self.last_solve_ms = math.nan
        self.solvers = solvers
        self.kron_a = cp.Parameter((n * n, n * n), name="kron_a")
        self.kron_w = cp.Parameter(((n + 1) ** 2, n * n), name="kron_w")
        self.cd = cp.Parameter((n + 1, n + 1), name="cd_outer")
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        self.p = cp.Variable((n, n), symmetric=True, name="P")
        self.q = cp.Variable((n, n), symmetric=True, name="Q")
        self.g = cp.Variable(name="gamma_sq")
        apa = cp.reshape(self.kron_a @ cp.vec(self.p, order="F"), (n, n), order="F")
        wqw = cp.reshape(self.kron_w @ cp.vec(self.q, order="F"), (n + 1, n + 1), order="F")
        e_last = np.zeros((n + 1, n + 1))
        e_last[n, n] = 1.0
        embed = np.zeros((n + 1, n))
        embed[:n, :n] = np.eye(n)
        decay = self.rho2 * self.p - apa - lmi_margin * np.eye(n)
        brl = embed @ self.q @ embed.T + self.g * e_last - wqw - self.cd - hinf_margin * np.eye(n + 1)
        self.problem = cp.Problem(
            cp.Minimize(self.g),
            [
                self.p >> np.eye(n),
                (decay + decay.T) / 2.0 >> 0,
                (brl + brl.T) / 2.0 >> 0,
            ],
        )
        if not self.problem.is_dpp():  # pragma: no cover - a programming error
            raise RuntimeError("the certificate problem is not DPP")
        self._compile()

    def _compile(self) -> None:
        """Canonicalize once now (cvxpy caches it), so that no verdict's solve time includes it."""
        n = N_STATES
        self.kron_a.value = np.zeros((n * n, n * n))
        self.kron_w.value = np.zeros(((n + 1) ** 2, n * n))
        self.cd.value = np.zeros((n + 1, n + 1))
        self.rho2.value = 1.0
        for solver in self.solvers:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.problem.get_problem_data(solver)

    def solve(self, loop: BalancedLoop, rho: float) -> Certificate:
        """Set the parameters from ``loop`` (in its balanced basis) and solve; never raises."""
        certificate = self._solve(loop, rho)
        self.last_solve_ms = certificate.solve_ms
        return certificate

    def _solve(self, loop: BalancedLoop, rho: float) -> Certificate:
        w = np.column_stack([loop.a, loop.b])
        self.kron_a.value = np.kron(loop.a.T, loop.a.T)
        self.kron_w.value = np.kron(w.T, w.T)
        cd = np.append(loop.c, loop.d)
        self.cd.value = np.outer(cd, cd)
        self.rho2.value = rho * rho
        start = time.perf_counter()
        notes = []
        for solver in self.solvers:
            status = self._run(solver)
            if status in INFEASIBLE:
                return Certificate(False, math.inf, status, solver, elapsed_ms(start), "LMI infeasible")
            if status != SOLVED:
                notes.append(f"{solver}: {status}")
                continue
            problem = verify_decay(loop.a, self.p.value, rho, self.eps)
            if problem is not None:
                notes.append(f"{solver}: decay certificate failed the float64 check ({problem})")
                continue
            gamma = verify_hinf(loop, self.q.value)
            if not math.isfinite(gamma):
                notes.append(f"{solver}: sensitivity bound failed the float64 check")
                continue
            return Certificate(True, gamma, status, solver, elapsed_ms(start))
        return Certificate(
            False, math.inf, "no certificate", "/".join(self.solvers), elapsed_ms(start), "; ".join(notes)
        )

    def _run(self, solver: str) -> str:
        return solve_status(self.problem, solver)


def solve_status(problem: cp.Problem, solver: str) -> str:
    """Solve ``problem`` with ``solver`` (its options here); cvxpy's status, or the solver's error."""
    options = _SOLVER_OPTIONS.get(solver, {})
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problem.solve(solver=solver, **options)
    except (cp.error.SolverError, ValueError, ArithmeticError) as err:
        return f"solver error ({type(err).__name__})"
    return str(problem.status)


def elapsed_ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


_SOLVER_OPTIONS: dict[str, dict] = {
    # one thread: the gate runs beside the swarm simulation; a 57-variable SDP gains nothing from two
    cp.CLARABEL: {"max_threads": 1},
    cp.SCS: {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iters": 20000},
}
