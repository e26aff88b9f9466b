r"""The MPC problem written in CVXPY: the readable reference and the test oracle.

The problem is built once with :class:`cvxpy.Parameter` objects for everything that
changes between steps (measured state, references, linearisations, terminal weight), and
it is DPP-compliant, so CVXPY compiles it once and later solves only substitute numbers.
The fast path (:class:`convexmpc.LMPC` and friends on the sparse OSQP layout) must agree
with it; the tests check that.

.. math::

    \min_{x,u}\; (x_N - x^r_N)^T P (x_N - x^r_N)
        + \sum_{k=0}^{N-1} (x_k - x^r_k)^T Q (x_k - x^r_k) + (u_k - u^r_k)^T R (u_k - u^r_k)

    \text{s.t.}\; x_0 = x_m,\; x_{k+1} = A_k x_k + B_k u_k + c_k,\;
        x_{\min} \le x_k \le x_{\max}\ (k = 1..N),\; u_{\min} \le u_k \le u_{\max}

With soft state bounds (``problem.soft``, a :class:`~convexmpc.control.problem.SoftConstraints`)
the bounds read ``x_min - s_k <= x_k <= x_max + s_k`` with slacks ``s_k >= 0`` and the
cost gains ``l1 sum(s) + quadratic sum(s^2)``.

The terminal term is written ``|L^T e|^2`` with ``P = L L^T`` and ``e = x_N - x^r_N`` an
auxiliary variable, because ``quad_form(x, P)`` with a Parameter ``P`` is not DPP.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.problem import MPCProblem
from convexmpc.errors import SolverError, missing_extra
from convexmpc.validation import as_trajectory, as_vector

try:
    import cvxpy as cp
except ImportError as exc:  # the optional extra is not installed
    raise missing_extra("cvxpy", "cvxpy", "the CVXPY formulation") from exc

__all__ = ["CLARABEL_TIGHT", "CvxpyMPC", "CvxpySolution"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class CvxpySolution:
    """Plan from the CVXPY formulation: ``X`` (N+1, nx), ``U`` (N, nu), objective, status; ``S`` (N, nx) slacks of soft bounds."""

    X: FloatArray
    U: FloatArray
    objective: float
    status: str
    S: FloatArray | None = None


#: Clarabel tolerances used when the formulation serves as a reference solution.
CLARABEL_TIGHT: Mapping[str, float] = MappingProxyType(
    {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}
)


def _psd_factor(P: FloatArray) -> FloatArray:
    w, v = np.linalg.eigh(0.5 * (P + P.T))
    return v * np.sqrt(np.maximum(w, 0.0))


class CvxpyMPC:
    """The tracking MPC as a parametrised CVXPY problem (one ``A_k, B_k, c_k`` per stage).

    Parameters
    ----------
    problem
        Dimensions, horizon, weights and bounds (the same object the fast path uses).

    Examples
    --------
    >>> ocp = CvxpyMPC(controller.problem)          # doctest: +SKIP
    >>> lin = controller.linear_model                 # doctest: +SKIP
    >>> sol = ocp.solve(x, x_ref, u_ref, lin.A, lin.B, lin.c, controller.terminal_weight)  # doctest: +SKIP
    """

    def __init__(self, problem: MPCProblem) -> None:
        self.problem = problem
        nx, nu, N = problem.nx, problem.nu, problem.horizon
        self.x0 = cp.Parameter(nx, name="x0")
        self.x_ref = cp.Parameter((N + 1, nx), name="x_ref")
        self.u_ref = cp.Parameter((N, nu), name="u_ref")
        self.A = [cp.Parameter((nx, nx), name=f"A{k}") for k in range(N)]
        self.B = [cp.Parameter((nx, nu), name=f"B{k}") for k in range(N)]
        self.c = cp.Parameter((N, nx), name="c")
        self.L = cp.Parameter((nx, nx), name="L")  # terminal weight factor, P = L L^T

        self.X = cp.Variable((N + 1, nx), name="X")
        self.U = cp.Variable((N, nu), name="U")
        e = cp.Variable(nx, name="e")

        # stage costs as sums of squares with constant factors Q = Lq Lq^T, R = Lr Lr^T
        # (``quad_form`` of a parametrised argument is not DPP on CVXPY's QP path)
        lq = _psd_factor(problem.Q)
        lr = _psd_factor(problem.R)
        cost = (
            cp.sum_squares(self.L.T @ e)
            + cp.sum_squares((self.X[:N] - self.x_ref[:N]) @ lq)
            + cp.sum_squares((self.U - self.u_ref) @ lr)
        )
        cons = [self.X[0] == self.x0, e == self.X[N] - self.x_ref[N]]
        for k in range(N):
            cons.append(self.X[k + 1] == self.A[k] @ self.X[k] + self.B[k] @ self.U[k] + self.c[k])
        finite_lo = np.isfinite(problem.x_min)
        finite_hi = np.isfinite(problem.x_max)
        self.S: cp.Variable | None = None
        soft = problem.soft
        if soft is not None:
            self.S = cp.Variable((N, nx), name="S", nonneg=True)
            cost = cost + soft.l1 * cp.sum(self.S) + soft.quadratic * cp.sum_squares(self.S)
        lo = np.flatnonzero(finite_lo)
        hi = np.flatnonzero(finite_hi)
        for k in range(1, N + 1):
            if self.S is None:
                lo_bound, hi_bound = problem.x_min[lo], problem.x_max[hi]
            else:
                lo_bound, hi_bound = problem.x_min[lo] - self.S[k - 1][lo], problem.x_max[hi] + self.S[k - 1][hi]
            if lo.size:
                cons.append(self.X[k][lo] >= lo_bound)
            if hi.size:
                cons.append(self.X[k][hi] <= hi_bound)
        cons += [self.U >= np.tile(problem.u_min, (N, 1)), self.U <= np.tile(problem.u_max, (N, 1))]
        self.cvx_problem = cp.Problem(cp.Minimize(cost), cons)
        if not self.cvx_problem.is_dpp():
            raise SolverError("internal: the CVXPY MPC formulation is not DPP")  # pragma: no cover

    def set_parameters(
        self,
        x0: ArrayLike,
        x_ref: ArrayLike,
        u_ref: ArrayLike,
        A: ArrayLike,
        B: ArrayLike,
        c: ArrayLike,
        P: ArrayLike,
    ) -> None:
        """Write the step's numbers; ``A``, ``B``, ``c`` may be one matrix/vector or one per stage."""
        pr = self.problem
        nx, nu, N = pr.nx, pr.nu, pr.horizon
        self.x0.value = as_vector("x0", x0, nx)
        self.x_ref.value = np.array(as_trajectory("x_ref", x_ref, N + 1, nx))
        self.u_ref.value = np.array(as_trajectory("u_ref", u_ref, N, nu))
        A_arr = np.broadcast_to(np.asarray(A, dtype=np.float64), (N, nx, nx))
        B_arr = np.broadcast_to(np.asarray(B, dtype=np.float64), (N, nx, nu))
        for k in range(N):
            self.A[k].value = np.array(A_arr[k])
            self.B[k].value = np.array(B_arr[k])
        self.c.value = np.array(np.broadcast_to(np.asarray(c, dtype=np.float64), (N, nx)))
        self.L.value = _psd_factor(pr.check_terminal(P))

    def solve(
        self,
        x0: ArrayLike,
        x_ref: ArrayLike,
        u_ref: ArrayLike,
        A: ArrayLike,
        B: ArrayLike,
        c: ArrayLike,
        P: ArrayLike,
        *,
        solver: str = "CLARABEL",
        **solver_options: Any,
    ) -> CvxpySolution:
        """Set the parameters and solve; returns the plan (raises :class:`SolverError` on failure)."""
        self.set_parameters(x0, x_ref, u_ref, A, B, c, P)
        if solver == "CLARABEL" and not solver_options:
            # Clarabel's default 1e-8 relative gap leaves ~1e-4 in the inputs of this
            # weakly weighted problem (R = 0.01): tighten it for an oracle.
            solver_options = dict(CLARABEL_TIGHT)
        try:
            self.cvx_problem.solve(solver=solver, enforce_dpp=True, **solver_options)
        except cp.error.SolverError as exc:
            raise SolverError(f"CVXPY/{solver} failed: {exc}") from exc
        status = str(self.cvx_problem.status)
        if self.X.value is None or self.U.value is None:
            raise SolverError(f"CVXPY/{solver} returned no solution (status {status})")
        return CvxpySolution(
            X=np.array(self.X.value),
            U=np.array(self.U.value),
            objective=float(self.cvx_problem.value),
            status=status,
            S=None if self.S is None or self.S.value is None else np.array(self.S.value),
        )
