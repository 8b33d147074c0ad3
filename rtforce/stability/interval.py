"""Certificates over a stiffness interval: one Lyapunov matrix for every k_env in [k_lo, k_hi].

The closed loop is affine in the stiffness, ``A(k) = A0 + k A1`` and ``C(k) = k C1``
(:class:`~rtforce.stability.model.AffineLoop`). With one basis for the whole interval (the
balanced Schur basis of the loop at the interval's geometric midpoint), one cvxpy problem asks for
matrices common to both ends:

- decay:  P >= I,  A(k)'PA(k) - rho^2 P <= -eps I        at k = k_lo and k = k_hi
- H-inf:  [A B]'Q[A B] - diag(Q, g) + [C D]'[C D] <= -delta I   at both ends, minimise g

Because ``X -> X'PX`` is matrix-convex (the Schur-complement form of each inequality is affine in
the loop matrices), the two vertex inequalities hold at every k in between, with the same margin
(docs/stability.md, section 11). The returned P and Q are re-checked in float64 at both ends, as
for one stiffness; only then is the interval certified.
"""

from __future__ import annotations

import math
import time
import warnings

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse

from rtforce.stability.certificates import INFEASIBLE, elapsed_ms, solve_status
from rtforce.stability.lmi import (
    SOLVED,
    IntervalCertificate,
    check_common_certificate,
    matrix_digest,
    verify_common_hinf,
)
from rtforce.stability.model import N_STATES, BalancedLoop

__all__ = [
    "DirectIntervalProblem",
    "IntervalCertificate",
    "IntervalProblem",
    "matrix_digest",
    "verify_common_hinf",
]


class IntervalProblem:
    """The parametrized two-vertex problem; :meth:`solve` sets both ends and solves (never raises).

    Solvers are tried in order as in :class:`~rtforce.stability.certificates.CertificateProblem`:
    "infeasible" is decisive, anything else that is not a verified "optimal" moves on to the next.
    """

    def __init__(self, *, lmi_margin: float, hinf_margin: float, solvers: tuple[str, ...]) -> None:
        n = N_STATES
        self.eps = lmi_margin
        self.solvers = solvers
        self.p = cp.Variable((n, n), symmetric=True, name="P")
        self.q = cp.Variable((n, n), symmetric=True, name="Q")
        self.g = cp.Variable(name="gamma_sq")
        self.rho2 = cp.Parameter(nonneg=True, name="rho2")
        self.kron_a = [cp.Parameter((n * n, n * n), name=f"kron_a{i}") for i in range(2)]
        self.kron_w = [cp.Parameter(((n + 1) ** 2, n * n), name=f"kron_w{i}") for i in range(2)]
        self.cd = [cp.Parameter((n + 1, n + 1), name=f"cd_outer{i}") for i in range(2)]
        e_last = np.zeros((n + 1, n + 1))
        e_last[n, n] = 1.0
        embed = np.zeros((n + 1, n))
        embed[:n, :n] = np.eye(n)
        constraints = [self.p >> np.eye(n)]
        for kron_a, kron_w, cd in zip(self.kron_a, self.kron_w, self.cd, strict=True):
            # vec(X'PX) = kron(X', X') vec(P): the same LMI as [[rho^2 P - eps I, A'P], [PA, P]] >= 0
            apa = cp.reshape(kron_a @ cp.vec(self.p, order="F"), (n, n), order="F")
            wqw = cp.reshape(kron_w @ cp.vec(self.q, order="F"), (n + 1, n + 1), order="F")
            decay = self.rho2 * self.p - apa - lmi_margin * np.eye(n)
            brl = embed @ self.q @ embed.T + self.g * e_last - wqw - cd - hinf_margin * np.eye(n + 1)
            constraints += [(decay + decay.T) / 2.0 >> 0, (brl + brl.T) / 2.0 >> 0]
        self.problem = cp.Problem(cp.Minimize(self.g), constraints)
        if not self.problem.is_dpp():  # pragma: no cover - a programming error
            raise RuntimeError("the interval certificate problem is not DPP")
        self._compile()

    def _compile(self) -> None:
        """Canonicalize once now, so that no verdict's solve time includes it."""
        n = N_STATES
        for i in range(2):
            self.kron_a[i].value = np.zeros((n * n, n * n))
            self.kron_w[i].value = np.zeros(((n + 1) ** 2, n * n))
            self.cd[i].value = np.zeros((n + 1, n + 1))
        self.rho2.value = 1.0
        for solver in self.solvers:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.problem.get_problem_data(solver)

    def solve(self, ends: tuple[BalancedLoop, BalancedLoop], rho: float) -> IntervalCertificate:
        """Both ends in one common basis (:func:`~rtforce.stability.model.in_basis`); never raises."""
        for i, loop in enumerate(ends):
            w = np.column_stack([loop.a, loop.b])
            self.kron_a[i].value = np.kron(loop.a.T, loop.a.T)
            self.kron_w[i].value = np.kron(w.T, w.T)
            cd = np.append(loop.c, loop.d)
            self.cd[i].value = np.outer(cd, cd)
        self.rho2.value = rho * rho
        start = time.perf_counter()
        notes = []
        for solver in self.solvers:
            status = self._run(solver)
            if status in INFEASIBLE:
                return IntervalCertificate(
                    False, math.inf, status, solver, elapsed_ms(start), detail="LMI infeasible"
                )
            if status != SOLVED:
                notes.append(f"{solver}: {status}")
                continue
            q = None if self.q.value is None else np.array(self.q.value, dtype=float)
            gamma, failure, p = check_common_certificate(ends, self.p.value, q, rho, self.eps)
            if failure:
                notes.append(f"{solver}: {failure}")
                continue
            return IntervalCertificate(True, gamma, status, solver, elapsed_ms(start), p, q=q)
        return IntervalCertificate(
            False,
            math.inf,
            "no certificate",
            "/".join(self.solvers),
            elapsed_ms(start),
            detail="; ".join(notes),
        )

    def _run(self, solver: str) -> str:
        return solve_status(self.problem, solver)


class DirectIntervalProblem:
    """The same problem as :class:`IntervalProblem`, handed to Clarabel without cvxpy.

    cvxpy's parameter handling costs about as much as the solve itself on this 57-variable
    problem; here the conic data are assembled with numpy (variables: the lower triangles of P and
    Q, and g; five PSD cones of size 7, 7, 7, 8, 8). :meth:`solve` answers like
    :meth:`IntervalProblem.solve`; an indecisive answer is the caller's cue to try the cvxpy problem.
    """

    def __init__(self, *, lmi_margin: float, hinf_margin: float) -> None:
        n = N_STATES
        self.eps = lmi_margin
        self.delta = hinf_margin
        self.rows, self.cols = np.tril_indices(n)
        self.n_sym = len(self.rows)
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.max_threads = 1
        self.cones = [
            clarabel.PSDTriangleConeT(n),
            clarabel.PSDTriangleConeT(n),
            clarabel.PSDTriangleConeT(n),
            clarabel.PSDTriangleConeT(n + 1),
            clarabel.PSDTriangleConeT(n + 1),
        ]
        n_vars = 2 * self.n_sym + 1
        self.objective = np.zeros(n_vars)
        self.objective[-1] = 1.0
        self.hessian = scipy.sparse.csc_matrix((n_vars, n_vars))
        basis = np.zeros((self.n_sym, n, n))
        basis[np.arange(self.n_sym), self.rows, self.cols] = 1.0
        basis[np.arange(self.n_sym), self.cols, self.rows] = 1.0
        self.basis = basis  # E_i: P = sum_i x_i E_i

    def _svec(self, matrices: np.ndarray) -> np.ndarray:
        """Clarabel's scaled upper triangle, column by column (= numpy's lower triangle, row by row)."""
        m = matrices.shape[-1]
        rows, cols = np.tril_indices(m)
        scale = np.where(rows == cols, 1.0, math.sqrt(2.0))
        return matrices[..., rows, cols] * scale

    def _congruence(self, x: np.ndarray) -> np.ndarray:
        """X' E_i X for every basis matrix E_i: shape (n_sym, m, m) for X of shape (n, m).

        With E_i = e_r e_c' + e_c e_r' (e_r e_r' on the diagonal), X' E_i X = x_r x_c' + x_c x_r'
        where x_r is row r of X."""
        outer = x[self.rows][:, :, None] * x[self.cols][:, None, :]
        both = outer + outer.transpose(0, 2, 1)
        both[self.rows == self.cols] /= 2.0
        return both

    def _data(self, ends: tuple[BalancedLoop, BalancedLoop], rho: float):
        n, n_sym = N_STATES, self.n_sym
        eye, eye1 = np.eye(n), np.eye(n + 1)
        embed = np.zeros((self.n_sym, n + 1, n + 1))
        embed[:, :n, :n] = self.basis
        e_last = np.zeros((n + 1, n + 1))
        e_last[n, n] = 1.0
        blocks, offsets = [], []
        # P - I >= 0
        blocks.append(np.hstack([-self._svec(self.basis).T, np.zeros((n_sym, n_sym + 1))]))
        offsets.append(self._svec(-eye))
        for loop in ends:
            decay = rho * rho * self.basis - self._congruence(loop.a)
            blocks.append(np.hstack([-self._svec(decay).T, np.zeros((n_sym, n_sym + 1))]))
            offsets.append(self._svec(-self.eps * eye))
        for loop in ends:
            w = np.column_stack([loop.a, loop.b])
            brl = embed - self._congruence(w)
            cd = np.append(loop.c, loop.d)
            size = (n + 1) * (n + 2) // 2
            blocks.append(
                np.hstack([np.zeros((size, n_sym)), -self._svec(brl).T, -self._svec(e_last)[:, None]])
            )
            offsets.append(self._svec(-np.outer(cd, cd) - self.delta * eye1))
        return scipy.sparse.csc_matrix(np.vstack(blocks)), np.concatenate(offsets)

    def _symmetric(self, values: np.ndarray) -> np.ndarray:
        m = np.zeros((N_STATES, N_STATES))
        m[self.rows, self.cols] = values
        m[self.cols, self.rows] = values
        return m

    def solve(self, ends: tuple[BalancedLoop, BalancedLoop], rho: float) -> IntervalCertificate:
        """Assemble, solve, and check the answer in float64; never raises."""
        start = time.perf_counter()
        try:
            a, b = self._data(ends, rho)
            solution = clarabel.DefaultSolver(
                self.hessian, self.objective, a, b, self.cones, self.settings
            ).solve()
        except (ValueError, ArithmeticError, RuntimeError) as err:
            return IntervalCertificate(
                False, math.inf, f"solver error ({type(err).__name__})", "clarabel", elapsed_ms(start)
            )
        status = str(solution.status)
        if status == "PrimalInfeasible":
            return IntervalCertificate(
                False, math.inf, cp.INFEASIBLE, "clarabel", elapsed_ms(start), detail="LMI infeasible"
            )
        if status != "Solved":
            return IntervalCertificate(False, math.inf, status, "clarabel", elapsed_ms(start), detail=status)
        x = np.asarray(solution.x)
        p = self._symmetric(x[: self.n_sym])
        q = self._symmetric(x[self.n_sym : 2 * self.n_sym])
        gamma, failure, p = check_common_certificate(ends, p, q, rho, self.eps)
        if failure:
            return IntervalCertificate(
                False, math.inf, "unverified", "clarabel", elapsed_ms(start), detail=failure
            )
        return IntervalCertificate(True, gamma, SOLVED, "clarabel", elapsed_ms(start), p, q=q)
