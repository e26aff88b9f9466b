"""Clarabel backend: an interior-point solve of an OSQP-form QP, for exact refinement.

The controllers use OSQP for speed.  When OSQP does not return a polished solution
(iteration limit, numerical trouble, or a converged ADMM point whose polishing failed —
for this weakly input-weighted problem that can leave 1e-4 in the inputs), the same QP is
solved once more here, to tight tolerances, and that solution is used (and warm-starts
OSQP on the next step).  In the paper's closed loop this never happens; it exists so
that a controller's answer does not depend on ADMM's luck on a hard instance.
"""

from __future__ import annotations

import time

import clarabel
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from convexmpc.qp.checks import INVALID_DATA, qp_data_problem
from convexmpc.qp.result import QPResult

__all__ = ["polish_active_set", "solve_clarabel"]

FloatArray = NDArray[np.float64]

_INF = 1e19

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
        full = Pu + sp.triu(Pu, 1).T
        obj = float(0.5 * x @ (full @ x) + q @ x)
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
    full = sp.csc_matrix(P + sp.triu(P, 1).T)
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
