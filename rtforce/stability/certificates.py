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
and an "optimal" one is re-checked in float64 (:func:`verify_decay`, :func:`verify_hinf`, in the
cvxpy-free :mod:`rtforce.stability.lmi`). Only a verified P proves the decay, and the H-infinity
bound reported is the one the returned Q proves; the certificate carries both matrices.
"""

from __future__ import annotations

import math
import time
import warnings

import cvxpy as cp
import numpy as np

from rtforce.stability.lmi import SOLVED, Certificate, check_certificate, verify_decay, verify_hinf
from rtforce.stability.model import N_STATES, BalancedLoop

__all__ = ["Certificate", "CertificateProblem", "verify_decay", "verify_hinf"]

INFEASIBLE = (cp.INFEASIBLE,)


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
            p, q = _copy(self.p.value), _copy(self.q.value)
            gamma, failure = check_certificate(loop, p, q, rho, self.eps)
            if failure:
                notes.append(f"{solver}: {failure}")
                continue
            return Certificate(True, gamma, status, solver, elapsed_ms(start), p=p, q=q)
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


def _copy(value: np.ndarray | None) -> np.ndarray | None:
    """A variable's value as an array of its own (cvxpy writes the next solve's into its variables)."""
    return None if value is None else np.array(value, dtype=float)


def elapsed_ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


_SOLVER_OPTIONS: dict[str, dict] = {
    # one thread: the gate runs beside the swarm simulation; a 57-variable SDP gains nothing from two
    cp.CLARABEL: {"max_threads": 1},
    cp.SCS: {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iters": 20000},
}
