r"""The MPC problem written in CVXPY: the readable reference and the test oracle.

This module states the optimal control problem of one MPC step directly from the
mathematics, with :class:`cvxpy.Parameter` objects for every number that changes between
steps, so that CVXPY compiles it once (it is DPP) and later solves only substitute numbers.
It takes an :class:`~convexmpc.control.problem.MPCProblem` as its description and reads
only its attributes; it shares no code with the fast path (the sparse OSQP layout of
:class:`convexmpc.LMPC` and friends), which the tests check against it.

The problem
-----------
With ``N`` the horizon, ``C`` the output matrix, ``x_s`` the terminal (steady) state and
``u_{-1}`` the last applied input (when there is one):

.. math::

    \min_{x, u, s}\; (x_N - x_s)^T P (x_N - x_s)
        + \sum_{k=0}^{N-1} (C x_k - y^r_k)^T Q (C x_k - y^r_k) + (u_k - u^r_k)^T R (u_k - u^r_k)
        + \sum_{k} (u_k - u_{k-1})^T S (u_k - u_{k-1})
        + \sum_{j} \ell_{1,j} s_j + q_j s_j^2

subject to

.. math::

    x_0 = x_m, \qquad x_{k+1} = A_k x_k + B_k u_k + c_k \quad (k = 0..N-1),

    u_{\min} \le u_k \le u_{\max} \quad (k = 0..N-1, \text{ always hard}),

    x_{\min} - s_k \le x_k \le x_{\max} + s_k \quad (k = 1..N;\ s_k = 0 \text{ for hard bounds}),

    \Delta u_{\min} \le u_k - u_{k-1} \le \Delta u_{\max},

    l_g - s_{g,k} \le E_g x_k + F_g u_k \le h_g + s_{g,k}
        \quad (k \in \text{stages}_g;\ s_{g,k} = 0 \text{ for hard groups}),

    x_N = x_s \quad (\text{only for } \texttt{terminal="equality"}), \qquad s \ge 0 .

- The rate sums (cost and limits) run over ``k = 1..N-1``, and also over ``k = 0`` when
  ``u_{-1}`` is given; the rate cost only with a rate weight ``S`` (``problem.du_weight``),
  the limits only with ``problem.du_min``/``du_max``.
- The state bounds are hard when ``problem.soft`` is None; otherwise each state at each
  stage ``k = 1..N`` has a slack, with the weights of :func:`penalty_weights`.
- A group ``g`` is one :class:`~convexmpc.control.constraints.ConstraintRows` of
  ``problem.constraint_rows`` (and ``problem.terminal_rows``, whose only stage is ``N``).  A
  soft group has one slack per row and stage, with the group's absolute weights
  ``g.l1``, ``g.quadratic`` per row.
- An infinite bound drops that side of its constraint.
- ``c_k`` already contains any (measured) disturbance.

The objective reported is this whole cost, constant terms included, so it compares with a
controller's ``Solution.objective``.

Soft weights.  A :class:`~convexmpc.control.constraints.SoftConstraints` gives weights per
row; with ``relative=True`` they are per *bound scale* of each row: the absolute weights
are ``l1 / scale`` and ``quadratic / scale**2``, where the scale is the width
``upper - lower`` of a row whose both bounds are finite (and distinct), otherwise the larger
absolute value of its finite bounds and 1, otherwise 1 (:func:`bound_scales`).

DPP.  ``quad_form(x, P)`` with a Parameter ``P`` is not DPP, so the terminal term is written
``|L^T e|^2`` with ``P = L L^T`` and ``e = x_N - x_s`` an auxiliary variable.  The constant
weights ``Q``, ``R``, ``S`` enter through constant factors the same way.  Whether ``u_{-1}``
is given changes the structure (the rate terms at ``k = 0``): the two problems are built
when first needed and kept.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.constraints import SoftConstraints
from convexmpc.control.problem import MPCProblem
from convexmpc.errors import ConfigurationError, DimensionError, SolverError, missing_extra
from convexmpc.validation import as_trajectory, as_vector

try:
    import cvxpy as cp
except ImportError as exc:  # the optional extra is not installed
    raise missing_extra("cvxpy", "cvxpy", "the CVXPY formulation") from exc

__all__ = ["CLARABEL_TIGHT", "CvxpyMPC", "CvxpySolution", "bound_scales", "penalty_weights"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class CvxpySolution:
    """Plan from the CVXPY formulation.

    Attributes
    ----------
    X, U : ndarray
        States ``(N+1, nx)`` and inputs ``(N, nu)``.
    objective : float
        The cost of the module docstring (constant terms included).
    status : str
        CVXPY's status (``"optimal"``, ``"optimal_inaccurate"``, ...).
    S : ndarray or None
        Slacks of the soft state bounds ``(N, nx)`` (row ``k - 1`` for stage ``k``); None for
        hard bounds.
    S_rows : tuple
        One entry per group of ``problem.row_groups`` (the terminal set's last): the slacks
        ``(len(stages), m)`` of a soft group, None for a hard one.
    """

    X: FloatArray
    U: FloatArray
    objective: float
    status: str
    S: FloatArray | None = None
    S_rows: tuple[FloatArray | None, ...] = ()


#: Clarabel tolerances used when the formulation serves as a reference solution.
CLARABEL_TIGHT: Mapping[str, float] = MappingProxyType(
    {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}
)


def bound_scales(lower: ArrayLike, upper: ArrayLike) -> FloatArray:
    """The scale of each bound pair, the unit of a relative soft weight (module docstring)."""
    lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
    hi = np.atleast_1d(np.asarray(upper, dtype=np.float64))
    scale = np.ones(lo.shape)
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        finite = [abs(v) for v in (a, b) if np.isfinite(v)]
        if len(finite) == 2 and b > a:
            scale[i] = b - a
        elif finite:
            scale[i] = max(*finite, 1.0)
    return scale


def penalty_weights(soft: SoftConstraints, lower: ArrayLike, upper: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Absolute ``(l1, quadratic)`` weights, one per row, of the rows ``lower <= r <= upper`` softened by ``soft``."""
    lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
    m = lo.size
    l1 = np.array(np.broadcast_to(np.asarray(soft.l1, dtype=np.float64), (m,)))
    quadratic = np.array(np.broadcast_to(np.asarray(soft.quadratic, dtype=np.float64), (m,)))
    if soft.relative:
        scale = bound_scales(lo, upper)
        l1, quadratic = l1 / scale, quadratic / scale**2
    return l1, quadratic


def _psd_factor(P: FloatArray) -> FloatArray:
    """``L`` with ``P = L L^T`` for a symmetric PSD ``P``."""
    w, v = np.linalg.eigh(0.5 * (P + P.T))
    return np.asarray(v * np.sqrt(np.maximum(w, 0.0)))


def _between(value: Any, lower: FloatArray, upper: FloatArray, slack: Any = None) -> list[Any]:
    """``lower - slack <= value <= upper + slack`` on the last axis of a 2-D ``value``, infinite sides dropped."""
    cons = []
    for side, bound in ((-1, lower), (1, upper)):
        idx = np.flatnonzero(np.isfinite(bound))
        if idx.size == 0:
            continue
        limit = np.tile(bound[idx], (value.shape[0], 1))
        lhs = value[:, idx] if slack is None else value[:, idx] - side * slack[:, idx]
        cons.append(lhs >= limit if side < 0 else lhs <= limit)
    return cons


def _penalty(slack: Any, l1: FloatArray, quadratic: FloatArray) -> Any:
    """``sum_k l1^T s_k + s_k^T diag(quadratic) s_k`` for slacks ``(stages, m)``."""
    return cp.sum(slack @ l1) + cp.sum_squares(slack @ np.diag(np.sqrt(quadratic)))


class CvxpyMPC:
    """The MPC problem of the module docstring as a parametrised CVXPY problem.

    Parameters
    ----------
    problem
        The problem description (the same object the fast path uses): dimensions, horizon,
        outputs, weights, bounds, rate weight and limits, general and terminal constraints,
        softening.

    Examples
    --------
    >>> ocp = CvxpyMPC(controller.problem)          # doctest: +SKIP
    >>> lin = controller.linear_model                 # doctest: +SKIP
    >>> sol = ocp.solve(x, x_ref, u_ref, lin.A, lin.B, lin.c, controller.terminal_weight)  # doctest: +SKIP
    """

    def __init__(self, problem: MPCProblem) -> None:
        self.problem = problem
        nx, nu, ny, N = problem.nx, problem.nu, problem.ny, problem.horizon
        # the numbers of one step
        self.x0 = cp.Parameter(nx, name="x0")
        self.y_ref = cp.Parameter((N, ny), name="y_ref")  # rows 0..N-1 of the output reference
        self.u_ref = cp.Parameter((N, nu), name="u_ref")
        self.A = [cp.Parameter((nx, nx), name=f"A{k}") for k in range(N)]
        self.B = [cp.Parameter((nx, nu), name=f"B{k}") for k in range(N)]
        self.c = cp.Parameter((N, nx), name="c")
        self.L = cp.Parameter((nx, nx), name="L")  # terminal weight factor, P = L L^T
        self.x_s = cp.Parameter(nx, name="x_s")
        self.u_prev = cp.Parameter((1, nu), name="u_prev")
        # the decision variables (shared by both structures)
        self.X = cp.Variable((N + 1, nx), name="X")
        self.U = cp.Variable((N, nu), name="U")
        self.e = cp.Variable(nx, name="e")  # x_N - x_s
        self.S: cp.Variable | None = None if problem.soft is None else cp.Variable((N, nx), name="S", nonneg=True)
        self.S_rows: list[cp.Variable | None] = [
            cp.Variable((len(g.stages), g.m), name=f"S_rows{i}", nonneg=True) if g.soft else None
            for i, g in enumerate(problem.row_groups)
        ]
        #: absolute penalty weights of the soft state bounds, one per state (empty when hard)
        self.state_l1, self.state_quadratic = np.zeros(0), np.zeros(0)
        if problem.soft is not None:
            self.state_l1, self.state_quadratic = penalty_weights(problem.soft, problem.x_min, problem.x_max)
        self._problems: dict[bool, cp.Problem] = {}
        self._with_prev = False

    # ---- the problem ------------------------------------------------------------------------
    @property
    def uses_u_prev(self) -> bool:
        """True when ``u_{-1}`` enters the problem (a rate weight or rate limits)."""
        return self.problem.du_weight is not None or self.problem.rate_limited

    @property
    def cvx_problem(self) -> cp.Problem:
        """The CVXPY problem of the last :meth:`set_parameters` (without ``u_{-1}`` before any)."""
        return self._structure(self._with_prev)

    def _structure(self, with_prev: bool) -> cp.Problem:
        if with_prev not in self._problems:
            rates = self._rates(with_prev)
            prob = cp.Problem(cp.Minimize(self._cost(rates)), self._constraints(rates))
            if not prob.is_dpp():
                raise SolverError("internal: the CVXPY MPC formulation is not DPP")  # pragma: no cover
            self._problems[with_prev] = prob
        return self._problems[with_prev]

    def _rates(self, with_prev: bool) -> Any:
        """The input rates ``u_k - u_{k-1}`` as rows: ``k = 0..N-1`` with ``u_{-1}``, else ``k = 1..N-1`` (None if none)."""
        U, N = self.U, self.problem.horizon
        if with_prev:
            return U - cp.vstack([self.u_prev, U[:-1]]) if N > 1 else U - self.u_prev
        return U[1:] - U[:-1] if N > 1 else None

    def _cost(self, rates: Any) -> Any:
        pr = self.problem
        N = pr.horizon
        outputs = self.X[:N] @ pr.C.T  # C x_k as rows
        cost = (
            cp.sum_squares(self.L.T @ self.e)
            + cp.sum_squares((outputs - self.y_ref) @ _psd_factor(pr.Q))
            + cp.sum_squares((self.U - self.u_ref) @ _psd_factor(pr.R))
        )
        if pr.du_weight is not None and rates is not None:
            cost = cost + cp.sum_squares(rates @ _psd_factor(pr.du_weight))
        if self.S is not None:
            cost = cost + _penalty(self.S, self.state_l1, self.state_quadratic)
        for g, slack in zip(pr.row_groups, self.S_rows, strict=True):
            if slack is not None:
                assert g.l1 is not None and g.quadratic is not None
                cost = cost + _penalty(slack, np.asarray(g.l1), np.asarray(g.quadratic))
        return cost

    def _constraints(self, rates: Any) -> list[Any]:
        pr = self.problem
        N = pr.horizon
        X, U = self.X, self.U
        cons = [X[0] == self.x0, self.e == X[N] - self.x_s]
        cons += [X[k + 1] == self.A[k] @ X[k] + self.B[k] @ U[k] + self.c[k] for k in range(N)]
        cons += _between(U, pr.u_min, pr.u_max)
        cons += _between(X[1:], pr.x_min, pr.x_max, self.S)
        if pr.rate_limited and rates is not None:
            assert pr.du_min is not None and pr.du_max is not None
            cons += _between(rates, pr.du_min, pr.du_max)
        for g, slack in zip(pr.row_groups, self.S_rows, strict=True):
            ks = np.asarray(g.stages)
            value = X[ks] @ g.E.T
            if g.uses_input:
                value = value + U[ks] @ g.F.T
            cons += _between(value, g.lower, g.upper, slack)
        if pr.terminal_equality:
            cons.append(X[N] == self.x_s)
        return cons

    # ---- the numbers of a step --------------------------------------------------------------
    def set_parameters(
        self,
        x0: ArrayLike,
        y_ref: ArrayLike,
        u_ref: ArrayLike,
        A: ArrayLike | Sequence[ArrayLike],
        B: ArrayLike | Sequence[ArrayLike],
        c: ArrayLike,
        P: ArrayLike,
        *,
        x_terminal: ArrayLike | None = None,
        u_prev: ArrayLike | None = None,
    ) -> None:
        """Write the step's numbers and select the structure (with or without ``u_{-1}``).

        Parameters
        ----------
        x0
            Measured state ``(nx,)``.
        y_ref
            Output references ``(ny,)`` or ``(N+1, ny)`` (the state references for the default
            identity outputs); rows ``0..N-1`` enter the stage cost.
        u_ref
            Input references ``(nu,)`` or ``(N, nu)``.
        A, B, c
            The dynamics: one ``(nx, nx)``, ``(nx, nu)``, ``(nx,)`` for all stages, or one per
            stage ``(N, nx, nx)``, ``(N, nx, nu)``, ``(N, nx)``.
        P
            Terminal weight ``(nx, nx)``, symmetric PSD.
        x_terminal
            ``x_s`` ``(nx,)``; default the last row of ``y_ref`` when the outputs are the
            identity (required otherwise).
        u_prev
            ``u_{-1}`` ``(nu,)`` or None (no rate terms at ``k = 0``).
        """
        pr = self.problem
        nx, nu, N = pr.nx, pr.nu, pr.horizon
        y = as_trajectory("y_ref", y_ref, N + 1, pr.ny)
        if x_terminal is None:
            if not pr.identity_outputs:
                raise ConfigurationError("x_terminal: required when the outputs are not the identity (x_s is a state)")
            x_terminal = y[N]
        self.x0.value = as_vector("x0", x0, nx)
        self.y_ref.value = np.array(y[:N])
        self.u_ref.value = np.array(as_trajectory("u_ref", u_ref, N, nu))
        for k, (A_k, B_k) in enumerate(zip(_per_stage("A", A, N, (nx, nx)), _per_stage("B", B, N, (nx, nu)), strict=True)):
            self.A[k].value = A_k
            self.B[k].value = B_k
        self.c.value = _per_stage("c", c, N, (nx,))
        self.L.value = _psd_factor(pr.check_terminal(P))
        self.x_s.value = as_vector("x_terminal", x_terminal, nx)
        self._with_prev = u_prev is not None and self.uses_u_prev
        if u_prev is not None:
            self.u_prev.value = as_vector("u_prev", u_prev, nu)[None, :]

    def solve(
        self,
        x0: ArrayLike,
        y_ref: ArrayLike,
        u_ref: ArrayLike,
        A: ArrayLike | Sequence[ArrayLike],
        B: ArrayLike | Sequence[ArrayLike],
        c: ArrayLike,
        P: ArrayLike,
        *,
        x_terminal: ArrayLike | None = None,
        u_prev: ArrayLike | None = None,
        solver: str = "CLARABEL",
        **solver_options: Any,
    ) -> CvxpySolution:
        """Set the parameters (see :meth:`set_parameters`) and solve.

        With Clarabel and no options, :data:`CLARABEL_TIGHT` is used.  Raises
        :class:`SolverError` when the solver fails or returns no solution (an infeasible
        problem: ``self.cvx_problem.status`` says which).
        """
        self.set_parameters(x0, y_ref, u_ref, A, B, c, P, x_terminal=x_terminal, u_prev=u_prev)
        if solver == "CLARABEL" and not solver_options:
            # Clarabel's default 1e-8 relative gap leaves ~1e-4 in the inputs of this
            # weakly weighted problem (R = 0.01): tighten it for an oracle.
            solver_options = dict(CLARABEL_TIGHT)
        prob = self.cvx_problem
        try:
            prob.solve(solver=solver, enforce_dpp=True, **solver_options)
        except cp.error.SolverError as exc:
            raise SolverError(f"CVXPY/{solver} failed: {exc}") from exc
        status = str(prob.status)
        if self.X.value is None or self.U.value is None or prob.value is None:
            raise SolverError(f"CVXPY/{solver} returned no solution (status {status})")
        return CvxpySolution(
            X=np.array(self.X.value),
            U=np.array(self.U.value),
            objective=float(prob.value),
            status=status,
            S=None if self.S is None else np.array(self.S.value),
            S_rows=tuple(None if s is None else np.array(s.value) for s in self.S_rows),
        )


def _per_stage(name: str, value: ArrayLike | Sequence[ArrayLike], N: int, shape: tuple[int, ...]) -> FloatArray:
    """``value`` as ``(N, *shape)``: one array for every stage, or one per stage."""
    arr = np.asarray(value, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise DimensionError(f"{name}: expected finite entries")
    if arr.shape == shape:
        return np.array(np.broadcast_to(arr, (N, *shape)))
    if arr.shape == (N, *shape):
        return np.array(arr)
    raise DimensionError(f"{name}: expected shape {shape} or {(N, *shape)}, got {arr.shape}")
