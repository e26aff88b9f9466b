"""The exact path: a QP that OSQP did not finish, solved once more to its exact solution.

The controllers use OSQP for speed.  When OSQP does not return a polished solution
(iteration limit, numerical trouble, or a converged ADMM point whose polishing failed —
for this weakly input-weighted problem that can leave 1e-4 in the inputs), the same QP is
solved again by :func:`solve_exact`, and that solution is used (and warm-starts OSQP on the
next step):

- a small QP (at most :data:`DENSE_EXACT_VARIABLES` variables) by DAQP's dual active-set
  method on its dense matrices (:func:`solve_dense`), whose answer is kept only if it meets
  the QP's optimality conditions (:func:`kkt_residuals`);
- otherwise, or where DAQP's answer fails that check, by Clarabel's interior point to tight
  tolerances (:func:`solve_clarabel`), then an active-set polish of its solution
  (:func:`polish_active_set`).

In the paper's closed loop this never happens; it exists so that a controller's answer does
not depend on ADMM's luck on a hard instance.
"""

from __future__ import annotations

import time
from dataclasses import replace

import clarabel
import daqp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from convexmpc.qp.checks import INVALID_DATA, qp_data_problem
from convexmpc.qp.daqp_backend import DAQPSettings, daqp_status
from convexmpc.qp.osqp_backend import DENSE_EXACT_VARIABLES
from convexmpc.qp.result import QPResult
from convexmpc.validation import is_finite

__all__ = ["DENSE_EXACT_VARIABLES", "kkt_residuals", "polish_active_set", "solve_clarabel", "solve_dense", "solve_exact"]

FloatArray = NDArray[np.float64]

_INF = 1e19

#: Tolerance of :func:`kkt_residuals` for accepting DAQP's answer (relative to the data's scale).
DENSE_KKT_TOL = 1e-9

#: DAQP's constraint sense flag of an equality row (active and immutable).
_DAQP_EQUALITY = 5

#: Regularisation of the equilibrated polished KKT system (whose entries are at most about 1).
POLISH_DELTA = 1e-10

#: Ruiz equilibration steps of the polished KKT system.
POLISH_SCALING_ITER = 10

#: Iterative-refinement steps of the polished KKT system against the unregularised one ...
POLISH_REFINE_ITER = 10

#: ... and at most this many while it is not solved to 1e-9.
POLISH_REFINE_MAX = 50


def solve_clarabel(
    P: sp.csc_matrix,
    q: FloatArray,
    A: sp.csc_matrix,
    l: FloatArray,
    u: FloatArray,
    *,
    tol: float = 1e-11,
) -> QPResult:
    """Solve ``min 1/2 z'Pz + q'z  s.t.  l <= A z <= u`` with Clarabel.

    Parameters
    ----------
    P
        Upper-triangular (or full symmetric) cost matrix, CSC.
    q, A, l, u
        The rest of the QP in OSQP form; rows with ``l == u`` are equalities, infinite
        sides (``|bound| >= 1e19``) are dropped.
    tol
        Gap and feasibility tolerance.

    Returns
    -------
    QPResult
        Primal ``x``, dual ``y`` in OSQP's sign convention (``Pz + q + A'y = 0``, ``y > 0``
        on an active upper bound), status ``"solved"``, ``"primal infeasible"``, ... ; for
        data with NaN or infinity (bounds may be infinite) or ``l > u``, status
        ``"invalid data: ..."`` without calling Clarabel (NaN vectors).
    """
    t0 = time.perf_counter()
    m = A.shape[0]
    problem = qp_data_problem(sp.csc_matrix(P).data, np.asarray(q, dtype=np.float64), sp.csc_matrix(A).data, l, u)
    if problem is not None:
        nan = float("nan")
        return QPResult(np.full(A.shape[1], nan), np.full(m, nan), f"{INVALID_DATA}: {problem}", 0, 0.0, nan)
    eq = np.isclose(l, u, rtol=0.0, atol=1e-14) & np.isfinite(l)
    up = ~eq & (u < _INF)
    lo = ~eq & (l > -_INF)
    ieq, iup, ilo = np.flatnonzero(eq), np.flatnonzero(up), np.flatnonzero(lo)
    Acsr = A.tocsr()
    Ac = sp.vstack([Acsr[ieq], Acsr[iup], -Acsr[ilo]], format="csc")
    b = np.concatenate([u[ieq], u[iup], -l[ilo]])
    cones = []
    if ieq.size:
        cones.append(clarabel.ZeroConeT(int(ieq.size)))
    if iup.size + ilo.size:
        cones.append(clarabel.NonnegativeConeT(int(iup.size + ilo.size)))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = tol
    settings.tol_gap_rel = tol
    settings.tol_feas = tol
    settings.tol_ktratio = 1e-8
    Pu = sp.triu(P, format="csc")
    solver = clarabel.DefaultSolver(Pu, np.asarray(q, dtype=np.float64), Ac, b, cones, settings)
    sol = solver.solve()
    x = np.asarray(sol.x, dtype=np.float64)
    z = np.asarray(sol.z, dtype=np.float64)
    y = np.zeros(m)
    ne, nu_ = ieq.size, iup.size
    y[ieq] = z[:ne]
    y[iup] += z[ne : ne + nu_]
    y[ilo] -= z[ne + nu_ :]
    status_map = {
        "Solved": "solved",
        "AlmostSolved": "solved inaccurate",
        "PrimalInfeasible": "primal infeasible",
        "AlmostPrimalInfeasible": "primal infeasible inaccurate",
        "DualInfeasible": "dual infeasible",
        "AlmostDualInfeasible": "dual infeasible inaccurate",
        "MaxIterations": "maximum iterations reached",
        "MaxTime": "run time limit reached",
    }
    status = status_map.get(str(sol.status).split(".")[-1], "numerical error")
    obj = float("nan")
    if status == "solved":
        obj = float(0.5 * x @ (_symmetric(P) @ x) + q @ x)
    return QPResult(
        x=x,
        y=y,
        status=status,
        iterations=int(sol.iterations),
        solve_time=time.perf_counter() - t0,
        objective=obj,
        polished=status == "solved",
    )


def polish_active_set(
    P: sp.csc_matrix,
    q: FloatArray,
    A: sp.csc_matrix,
    l: FloatArray,
    u: FloatArray,
    x: FloatArray,
    y: FloatArray,
    *,
    tol: float = 1e-7,
) -> tuple[FloatArray, FloatArray] | None:
    """Exact solution on the active set guessed from an approximate primal-dual pair.

    Rows with ``l == u``, or whose multiplier or slack says they are active, are held as
    equalities and the KKT system ``K [x; y] = [-q; b_act]``, ``K = [[P, A_act'], [A_act, 0]]``,
    is solved as OSQP polishes: ``K`` is equilibrated symmetrically (``D K D`` after
    :data:`POLISH_SCALING_ITER` Ruiz steps: every row's largest entry near 1, so ``P`` and ``A``
    in any units weigh alike), the quasi-definite ``D K D + diag(δ I, -δ I)`` (``δ`` =
    :data:`POLISH_DELTA`) is factorised by a sparse LU (SuperLU: no BLAS thread pool, which on
    a busy machine made the dense solve of this small system take up to 0.1 s), and
    :data:`POLISH_REFINE_ITER` steps of iterative refinement against ``K`` (up to
    :data:`POLISH_REFINE_MAX` while ``K`` is not solved to 1e-9) remove the regularisation.
    The regularised matrix is nonsingular also when active rows are redundant (a degenerate
    vertex), where ``K`` is singular and SuperLU would print BLAS errors.  The result is
    returned only if it is primal feasible, its multipliers have the right signs (to 1e-9)
    and it solves ``K`` (to 1e-9), i.e. if it is the QP's solution; else None.
    """
    n = P.shape[0]
    full = _symmetric(P)
    Ad = sp.csr_matrix(A)
    r = Ad @ x
    scale = max(1.0, float(np.abs(y).max(initial=0.0)))
    eq = np.isclose(l, u, rtol=0.0, atol=1e-14)
    upper = ~eq & (u < _INF) & ((y > tol * scale) | ((u - r) < tol) & (y >= -tol * scale))
    lower = ~eq & (l > -_INF) & ((y < -tol * scale) | ((r - l) < tol) & (y <= tol * scale)) & ~upper
    act = np.flatnonzero(eq | upper | lower)
    b = np.where(lower, l, u)[act]
    Aa = Ad[act]
    kkt = sp.bmat([[full, Aa.T], [Aa, None]], format="csc")
    rhs = np.concatenate([-np.asarray(q, dtype=np.float64), b])
    d = _equilibration(kkt)
    scaled = sp.diags(d) @ kkt @ sp.diags(d)
    reg = sp.diags(np.concatenate([np.full(n, POLISH_DELTA), np.full(act.size, -POLISH_DELTA)]))
    try:
        lu = spla.splu(sp.csc_matrix(scaled + reg))
    except RuntimeError:  # pragma: no cover - quasi-definite, hence nonsingular
        return None
    sol = d * lu.solve(d * rhs)
    tol_kkt = 1e-9 * max(1.0, float(np.abs(rhs).max(initial=0.0)))
    for i in range(POLISH_REFINE_MAX):  # at least POLISH_REFINE_ITER steps, more until K is solved to tol_kkt
        res = rhs - kkt @ sol
        if i >= POLISH_REFINE_ITER and not np.abs(res).max(initial=0.0) > tol_kkt:  # met (or NaN: refused below)
            break
        sol = sol + d * lu.solve(d * res)
    if not np.isfinite(sol).all():
        return None
    if np.abs(kkt @ sol - rhs).max(initial=0.0) > tol_kkt:
        return None
    xp = sol[:n]
    yp = np.zeros_like(y)
    yp[act] = sol[n:]
    rp = Ad @ xp
    feas = bool(((rp >= l - 1e-9) & (rp <= u + 1e-9)).all())
    signs = bool((yp[upper] >= -1e-9 * scale).all() and (yp[lower] <= 1e-9 * scale).all())
    if not (feas and signs):
        return None
    return xp, yp


def kkt_residuals(
    P: sp.csc_matrix, q: FloatArray, A: sp.csc_matrix, l: FloatArray, u: FloatArray, x: FloatArray, y: FloatArray
) -> tuple[float, float, float]:
    """How far ``(x, y)`` is from meeting the optimality conditions of the OSQP-form QP.

    Returns
    -------
    primal, dual, complementarity
        The largest bound violation of ``A x`` (``max(A x - u, l - A x, 0)``); the largest
        entry of ``P x + q + A^T y`` (``P`` upper-triangular or full); the largest distance
        of ``A x`` from the bound its multiplier says is active (``u`` where ``y > 0``, ``l``
        where ``y < 0``).  All three are zero, to rounding, at the solution.
    """
    r = A @ x
    primal = float(max(0.0, np.max(r - u, initial=0.0), np.max(l - r, initial=0.0)))
    dual = float(np.abs(_symmetric(P) @ x + q + A.T @ y).max(initial=0.0))
    gap = np.where(y > 0, u - r, np.where(y < 0, r - l, 0.0))
    comp = float(np.abs(gap).max(initial=0.0))
    return primal, dual, comp


def solve_dense(
    P: sp.csc_matrix,
    q: FloatArray,
    A: sp.csc_matrix,
    l: FloatArray,
    u: FloatArray,
    *,
    tol: float = DENSE_KKT_TOL,
) -> QPResult:
    r"""Solve ``min 1/2 z'Pz + q'z  s.t.  l <= A z <= u`` with DAQP on dense matrices, checked.

    DAQP's dual active-set method returns the solution of the KKT system of its final
    working set: exact to rounding, not to a tolerance (a singular ``P`` it regularises,
    which the check below then judges).  Rows with ``l == u`` are held as equalities.
    The answer is ``"solved"`` (and ``polished``) only if it meets the QP's optimality
    conditions to ``tol``: every row within its bounds and at the bound its multiplier holds
    active to ``tol max(1, |A_i z|, |l_i|, |u_i|)``, and ``P z + q + A^T y`` below
    ``tol max(1, |q|, |P z|, |A^T y|)``.  DAQP runs with the primal and dual tolerances of
    :class:`~convexmpc.qp.daqp_backend.DAQPSettings` (1e-9, 1e-12).  An optimum that fails the
    check is ``"solved inaccurate"``.

    Returns
    -------
    QPResult
        Primal ``x``, dual ``y`` in OSQP's sign convention; for invalid data (NaN, ``l > u``)
        status ``"invalid data: ..."`` without calling DAQP.
    """
    t0 = time.perf_counter()
    m, n = A.shape
    nan = float("nan")
    problem = qp_data_problem(sp.csc_matrix(P).data, np.asarray(q, dtype=np.float64), sp.csc_matrix(A).data, l, u)
    if problem is not None:
        return QPResult(np.full(n, nan), np.full(m, nan), f"{INVALID_DATA}: {problem}", 0, 0.0, nan)
    H = np.ascontiguousarray(_symmetric(P).toarray(), dtype=np.float64)
    f = np.array(q, dtype=np.float64)
    Ad = np.ascontiguousarray(A.toarray(), dtype=np.float64)
    lo = np.where(l <= -_INF, -np.inf, l)
    hi = np.where(u >= _INF, np.inf, u)
    sense = np.zeros(n + m, dtype=np.intc)
    sense[n:][np.isclose(l, u, rtol=0.0, atol=1e-14) & np.isfinite(lo)] = _DAQP_EQUALITY
    bu = np.ascontiguousarray(np.concatenate([np.full(n, np.inf), hi]))
    bl = np.ascontiguousarray(np.concatenate([np.full(n, -np.inf), lo]))
    own = DAQPSettings()  # DAQP's default primal tolerance (1e-6) would leave rows violated by that much
    x, _fval, flag, info = daqp.solve(H, f, Ad, bu, bl, sense, primal_tol=own.primal_tol, dual_tol=own.dual_tol)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(info["lam"], dtype=np.float64)[n:].copy()
    iterations = int(info["iterations"])
    if int(flag) not in (1, 2) or not (is_finite(x) and is_finite(y)):
        return QPResult(np.full(n, nan), np.full(m, nan), daqp_status(int(flag)), iterations, time.perf_counter() - t0, nan)
    exact = _meets_kkt(H, f, Ad, lo, hi, x, y, tol)
    return QPResult(
        x=x,
        y=y,
        status="solved" if exact else "solved inaccurate",
        iterations=iterations,
        solve_time=time.perf_counter() - t0,
        objective=float(0.5 * x @ (H @ x) + f @ x),
        polished=exact,
    )


def _meets_kkt(
    H: FloatArray, f: FloatArray, A: FloatArray, lo: FloatArray, hi: FloatArray, x: FloatArray, y: FloatArray, tol: float
) -> bool:
    """True if ``(x, y)`` meets the QP's optimality conditions to ``tol``, each relative to its own quantities.

    A row's violation and its distance from the bound its multiplier holds active are measured
    against ``max(1, |A_i x|, |l_i|, |u_i|)`` (its finite bounds); the stationarity residual
    ``H x + f + A^T y`` against ``max(1, |f|, |H x|, |A^T y|)``.
    """
    r = A @ x
    row = np.maximum(1.0, np.abs(r))
    row = np.maximum(row, np.where(np.isfinite(lo), np.abs(lo), 0.0))
    row = np.maximum(row, np.where(np.isfinite(hi), np.abs(hi), 0.0))
    bound = tol * row
    if np.count_nonzero(r - hi > bound) or np.count_nonzero(lo - r > bound):
        return False
    gap = np.where(y > 0, hi - r, np.where(y < 0, r - lo, 0.0))
    if np.count_nonzero(np.abs(gap) > bound):
        return False
    Hx, Aty = H @ x, A.T @ y
    scale = max(1.0, float(np.abs(f).max(initial=0.0)), float(np.abs(Hx).max(initial=0.0)), float(np.abs(Aty).max(initial=0.0)))
    return bool(np.abs(Hx + f + Aty).max(initial=0.0) <= tol * scale)


def solve_exact(P: sp.csc_matrix, q: FloatArray, A: sp.csc_matrix, l: FloatArray, u: FloatArray) -> QPResult:
    """The exact solution of the OSQP-form QP (the module docstring's path).

    DAQP on the dense matrices when the QP has at most :data:`DENSE_EXACT_VARIABLES`
    variables and its answer passes its check (:func:`solve_dense`); otherwise Clarabel
    (:func:`solve_clarabel`) and the active-set polish of its solution
    (:func:`polish_active_set`).

    Returns
    -------
    QPResult
        ``refined_by`` names the solver whose answer it is (``"daqp"`` or ``"clarabel"``);
        set only on a ``"solved"`` result with a finite solution;
        ``polished`` is True for an active-set-exact solution (where neither is exact,
        the answer of the two nearer the optimality conditions, :func:`kkt_residuals`); ``iterations`` and
        ``solve_time`` count every solver tried.  Where no solver succeeds, Clarabel's result
        (its status says why: infeasible, invalid data, ...).
    """
    tried_iterations, tried_time = 0, 0.0
    dense: QPResult | None = None
    if A.shape[1] <= DENSE_EXACT_VARIABLES:
        dense = solve_dense(P, q, A, l, u)
        if dense.exact:
            return replace(dense, refined_by="daqp")
        if dense.status.startswith(INVALID_DATA):
            return dense
        tried_iterations, tried_time = dense.iterations, dense.solve_time
    ref = solve_clarabel(P, q, A, l, u)
    iterations, solve_time = tried_iterations + ref.iterations, tried_time + ref.solve_time
    if ref.status != "solved" or not is_finite(ref.x):
        return replace(ref, iterations=iterations, solve_time=solve_time)
    t0 = time.perf_counter()
    polished = polish_active_set(P, q, A, l, u, ref.x, ref.y)
    xs, ys = polished if polished is not None else (ref.x, ref.y)
    by = "clarabel"
    if polished is None and dense is not None and dense.acceptable:  # neither is exact: the one nearer optimality
        if max(kkt_residuals(P, q, A, l, u, dense.x, dense.y)) < max(kkt_residuals(P, q, A, l, u, xs, ys)):
            xs, ys, by = dense.x, dense.y, "daqp"
    obj = float(0.5 * xs @ (_symmetric(P) @ xs) + q @ xs)
    return QPResult(
        x=xs,
        y=ys,
        status="solved",
        iterations=iterations,
        solve_time=solve_time + time.perf_counter() - t0,
        objective=obj,
        polished=polished is not None,
        refined_by=by,
    )


def _symmetric(P: sp.spmatrix) -> sp.csc_matrix:
    """The full symmetric matrix of a cost given upper-triangular (OSQP's form) or full."""
    upper = sp.triu(P, format="csc")
    return sp.csc_matrix(upper + sp.triu(upper, 1).T)


def _equilibration(K: sp.csc_matrix) -> FloatArray:
    """``d`` with ``diag(d) K diag(d)`` of rows (and columns) whose largest entry is near 1 (symmetric Ruiz)."""
    n = K.shape[0]
    d = np.ones(n)
    M = abs(sp.csr_matrix(K))  # a new matrix: |K_ij| summed over duplicate entries, as the products of diags did
    M.sum_duplicates()
    data, cols = M.data, M.indices
    counts = np.diff(M.indptr)
    row_of = np.repeat(np.arange(n), counts)
    filled = counts > 0
    starts = M.indptr[:-1][filled]
    for _ in range(POLISH_SCALING_ITER):
        # the largest |d_i K_ij d_j| of every row, on the stored entries (a sparse row's implicit zeros do not raise it)
        rows = np.zeros(n)
        if data.size:
            rows[filled] = np.maximum.reduceat(d[row_of] * data * d[cols], starts)
        rows[rows <= 0.0] = 1.0  # an empty row (none in the KKT matrix of an active set) keeps its scale
        d = d / np.sqrt(rows)
    return d
