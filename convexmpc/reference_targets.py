"""Steady states closest to *all* references, for more references than inputs.

Two pumps set two of the four levels; when the references of all four are not a steady
state of the plant, these targets are the best steady compromise: in the weighted
least-squares sense (:func:`least_squares_target`, :func:`affine_references_target`) or in
the weighted mean absolute error of the paper's metric (:func:`l1_target`,
:func:`affine_l1_target`).  Used by :class:`convexmpc.OffsetFreeMPC` with
``target="references"`` and ``target="references-l1"``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from convexmpc.targets import affine_setpoint_target, steady_target, within_bounds
from plants.protocol import step_and_jacobians

__all__ = [
    "L1Memo",
    "affine_l1_target",
    "affine_references_target",
    "l1_box",
    "l1_target",
    "least_squares_target",
    "vertex_geometry",
]

FloatArray = NDArray[np.float64]


def affine_references_target(
    lin: Any, x_ref: ArrayLike, d: ArrayLike, weight: ArrayLike, bounds: Any
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Steady state of ``x+ = A x + B u + c + d`` closest to all of ``x_ref``, inputs in bounds.

    .. math::

        \min_{u_{\min} \le u \le u_{\max}} (x - x^r)^T W (x - x^r)
        \quad\text{s.t.}\; x = A x + B u + c + d

    The steady states are ``x = M u + m`` with ``M = (I - A)^{-1} B`` and
    ``m = (I - A)^{-1} (c + d)``, so this is a small box-constrained least-squares problem in
    ``u`` (closed form when its optimum is inside the box, else BVLS).  If ``I - A`` is
    singular or the resulting state leaves its bounds,
    :func:`affine_setpoint_target` for the first two references is returned instead.

    Returns
    -------
    x_s, u_s, ok
        The target and whether it is the least-squares optimum (False: the fallback).
    """
    A, B = np.asarray(lin.A), np.asarray(lin.B)
    xr = np.asarray(x_ref, dtype=np.float64)
    nx = B.shape[0]
    try:
        Mm = np.linalg.solve(np.eye(nx) - A, np.column_stack([B, np.asarray(lin.c) + np.asarray(d, dtype=np.float64)]))
    except np.linalg.LinAlgError:
        Mm = None
    if Mm is not None:
        M, m = Mm[:, :-1], Mm[:, -1]
        u = _box_lsq(M, xr - m, np.asarray(weight, dtype=np.float64), np.asarray(bounds.u_min), np.asarray(bounds.u_max))
        if u is not None:
            x = M @ u + m
            if within_bounds(bounds, x, u):
                return x, u, True
    xs, us, _ = affine_setpoint_target(lin, xr[:2], d, bounds)
    return xs, us, False


def least_squares_target(
    model: Any,
    x_ref: ArrayLike,
    d: ArrayLike,
    guess: tuple[FloatArray, FloatArray],
    weight: ArrayLike,
    *,
    iterations: int = 3,
    tol: float = 1e-10,
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Steady state closest to *all* references: ``min (x - x_ref)^T W (x - x_ref)`` s.t. ``x = f(x, u) + d``.

    For a plant with fewer inputs than references (two pumps, four levels) the references
    cannot all be met; this is the best compromise at steady state in the weighted
    least-squares sense (``W`` the MPC's state weight ``Q``), inside the input bounds.

    Gauss-Newton on ``u``: at the current point the steady-state condition is linearised,
    ``x = M u + m`` with ``M = (I - A)^{-1} B``, the weighted problem in ``u`` is solved
    over the input box (closed form when the unconstrained optimum is inside, else
    :func:`scipy.optimize.lsq_linear`), and ``x`` is brought back to the exact steady
    state of ``u`` by Newton.  With exact Jacobians a fixed point satisfies the first-order
    conditions of the problem (LTV-MPC's ZOH predictor leaves out ``dE/dx f``, which
    moves its fixed point by ~1e-4 m³/h in ``u`` for a 2 mm disturbance); warm-started
    from the previous step's target one or two iterations suffice.  Where it fails (a
    singular system, a Newton solve that does not converge) or the state leaves its
    bounds, :func:`steady_target` for the first two references is used instead, so the
    result is always a steady state of the model.

    Returns
    -------
    x_s, u_s, ok
        The target and whether the iteration converged inside the bounds.
    """
    W = np.asarray(weight, dtype=np.float64)
    lo, hi = np.asarray(model.u_min), np.asarray(model.u_max)
    return _steady_compromise(model, x_ref, d, guess, lambda M, m, xr: _box_lsq(M, xr - m, W, lo, hi), iterations, tol)


def _steady_compromise(
    model: Any,
    x_ref: ArrayLike,
    d: ArrayLike,
    guess: tuple[FloatArray, FloatArray],
    solve_u: Callable[[FloatArray, FloatArray, FloatArray], FloatArray | None],
    iterations: int,
    tol: float,
) -> tuple[FloatArray, FloatArray, bool]:
    """The outer iteration of :func:`least_squares_target` and :func:`l1_target`.

    ``solve_u(M, m, x_ref)`` minimises the chosen distance to ``x_ref`` over the steady
    states ``x = M u + m`` of the model linearised at the current point (None: no
    solution); ``x`` is then brought to the exact steady state of the new ``u`` by Newton,
    until ``u`` and ``x`` stop moving (1e-9).  The fallback is :func:`steady_target`.
    """
    xr = np.asarray(x_ref, dtype=np.float64)
    dv = np.asarray(d, dtype=np.float64)
    nx = int(model.nx)
    eye = np.eye(nx)
    x = np.array(guess[0], dtype=np.float64)
    u = np.array(guess[1], dtype=np.float64)
    affine = bool(getattr(model, "affine", False))
    ok = False
    steady = False  # (x, u) is an exact steady state (not just the guess)
    for _ in range(iterations):
        f, A, B = step_and_jacobians(model, x, u)
        try:
            inv = np.linalg.inv(eye - A)
        except np.linalg.LinAlgError:
            break
        M = inv @ B
        m = inv @ (f - A @ x - B @ u + dv)
        u_new = solve_u(M, m, xr)
        if u_new is None:
            break
        x_new = M @ u_new + m
        if affine:  # the linearisation is the model: exact in one iteration
            x, u, ok, steady = x_new, u_new, True, True
            break
        converged = False
        for _ in range(20):  # exact steady state of u_new: x = f(x, u) + d
            f, A, _ = step_and_jacobians(model, x_new, u_new)
            res = f + dv - x_new
            if np.abs(res).max() < tol:
                converged = True
                break
            try:
                x_new = x_new - np.linalg.solve(A - eye, res)
            except np.linalg.LinAlgError:
                break
            if not np.isfinite(x_new).all():
                break
        if not converged:
            break
        moved = max(np.abs(u_new - u).max(), np.abs(x_new - x).max())
        x, u, steady = x_new, u_new, True
        if moved < 1e-9:
            ok = True
            break
    if steady and within_bounds(model, x, u):  # u is in its box by construction
        return x, u, ok
    xs, us, _ = steady_target(model, xr[:2], dv, guess)
    return xs, us, False


def l1_target(
    model: Any,
    x_ref: ArrayLike,
    d: ArrayLike,
    guess: tuple[FloatArray, FloatArray],
    weight: ArrayLike,
    *,
    iterations: int = 6,
    tol: float = 1e-10,
    memo: L1Memo | None = None,
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Steady state with the least weighted mean absolute distance to *all* references.

    .. math::

        \min_{x, u}\; \sum_i w_i |x_i - x^r_i|
        \quad\text{s.t.}\; x = f(x, u) + d,\; u_{\min} \le u \le u_{\max},\; x_{\min} \le x \le x_{\max}

    The paper's 4-tank metric is a mean absolute error, and this is its steady-state
    optimum (``w`` the diagonal of the MPC's ``Q``); :func:`least_squares_target` is the
    quadratic compromise.  Each iteration solves the linear programme over the steady
    states of the model linearised at the current point (:func:`l1_box`) and moves ``x``
    to the exact steady state of the new ``u``; the optimum of the LP is, as a rule, a
    point where as many distances vanish as there are inputs, so near the solution the
    iteration is Newton's method on those equations.  Fallback and return values as
    :func:`least_squares_target`; ``memo`` as :func:`l1_box`.
    """
    w = np.asarray(weight, dtype=np.float64)
    if w.ndim == 2:
        w = np.diag(w).copy()
    return _steady_compromise(model, x_ref, d, guess, lambda M, m, xr: l1_box(M, m, xr, w, model, memo=memo), iterations, tol)


def affine_l1_target(
    lin: Any, x_ref: ArrayLike, d: ArrayLike, weight: ArrayLike, bounds: Any, *, memo: L1Memo | None = None
) -> tuple[FloatArray, FloatArray, bool]:
    """:func:`l1_target` for the affine model ``x+ = A x + B u + c + d`` (one linear programme, exact).

    The steady states are ``x = M u + m`` with ``M = (I - A)^{-1} B``,
    ``m = (I - A)^{-1} (c + d)``; if ``I - A`` is singular or no steady state meets the
    bounds, :func:`affine_setpoint_target` is returned instead (``ok`` False).  ``memo`` as
    :func:`l1_box`.
    """
    A, B = np.asarray(lin.A), np.asarray(lin.B)
    nx = B.shape[0]
    w = np.asarray(weight, dtype=np.float64)
    if w.ndim == 2:
        w = np.diag(w).copy()
    xr = np.asarray(x_ref, dtype=np.float64)
    try:
        Mm = np.linalg.solve(np.eye(nx) - A, np.column_stack([B, np.asarray(lin.c) + np.asarray(d, dtype=np.float64)]))
    except np.linalg.LinAlgError:
        Mm = None
    if Mm is not None:
        M, m = Mm[:, :-1], Mm[:, -1]
        u = l1_box(M, m, xr, w, bounds, memo=memo)
        if u is not None:
            return M @ u + m, u, True
    xs, us, _ = affine_setpoint_target(lin, xr[:2], d, bounds)
    return xs, us, False


@dataclass
class L1Memo:
    """What :func:`l1_box` keeps between calls of one controller (a cache, not a setting).

    Attributes
    ----------
    pair : tuple of int, or None
        The two reference lines whose intersection was optimal last time.
    geometry : VertexGeometry or None
        :func:`vertex_geometry` of ``fixed_M``.
    fixed_M : ndarray or None
        The ``M`` the geometry belongs to (LMPC's, which does not change).
    """

    pair: tuple[int, int] | None = None
    geometry: VertexGeometry | None = None
    fixed_M: FloatArray | None = None


def l1_box(
    M: FloatArray, m: FloatArray, x_ref: FloatArray, w: FloatArray, bounds: Any, *, memo: L1Memo | None = None
) -> FloatArray | None:
    r"""``argmin_u sum_i w_i |M_i u + m_i - x^r_i|`` over the input box and the state bounds on ``M u + m``.

    A linear programme.  With two inputs it is solved exactly by enumeration: its optimum
    is a vertex of the arrangement of the lines ``M_i u + m_i = x^r_i`` (where a term's
    sign changes) and of the bound lines, so every pairwise intersection inside the
    bounds is evaluated and the best kept: first without the state bounds (28 points for
    four states; that optimum is the answer when it meets them), else with them (120);
    with more inputs by :func:`scipy.optimize.linprog` (HiGHS).  None if no input meets
    the state bounds.

    ``memo`` (an :class:`L1Memo` kept by the caller) makes repeated calls cheap: the
    vertex of last time's two reference lines is tried first and taken when the LP's
    optimality conditions certify it (:func:`_certified`: inside the bounds, and
    multipliers ``|lambda| <= w`` of its two lines balance the gradient of the other terms),
    and the geometry of an ``M`` that does not change is kept.
    """
    _, nu = M.shape
    ulo, uhi = np.asarray(bounds.u_min, dtype=np.float64), np.asarray(bounds.u_max, dtype=np.float64)
    xlo, xhi = np.asarray(bounds.x_min, dtype=np.float64), np.asarray(bounds.x_max, dtype=np.float64)
    if nu != 2:
        return _l1_linprog(M, m, x_ref, w, ulo, uhi, xlo, xhi)
    if memo is not None and memo.pair is not None:
        u = _certified(M, m, x_ref, w, memo.pair, ulo, uhi, xlo, xhi)
        if u is not None:
            return u
    if memo is not None and memo.fixed_M is M and memo.geometry is not None:
        geom = memo.geometry
    else:
        geom = vertex_geometry(M)
    rhs = np.concatenate([x_ref - m, ulo, uhi])
    u, k = _best_vertex(geom, rhs, M, m, x_ref, w, ulo, uhi, None)
    if memo is not None:
        nx = M.shape[0]
        memo.pair = (int(geom[0][k]), int(geom[1][k])) if u is not None and geom[1][k] < nx else None
    if u is not None:
        x = M @ u + m
        if (x >= xlo - 1e-10).all() and (x <= xhi + 1e-10).all():
            return u
    full = vertex_geometry(M, state_bounds=True)
    rhs = np.concatenate([rhs, xlo - m, xhi - m])  # an infinite bound gives no vertex
    return _best_vertex(full, rhs, M, m, x_ref, w, ulo, uhi, (xlo, xhi))[0]


def _certified(
    M: FloatArray,
    m: FloatArray,
    x_ref: FloatArray,
    w: FloatArray,
    pair: tuple[int, int],
    ulo: FloatArray,
    uhi: FloatArray,
    xlo: FloatArray,
    xhi: FloatArray,
) -> FloatArray | None:
    """The intersection of reference lines ``pair`` if it is optimal for :func:`l1_box`, else None.

    Strictly inside the input and state bounds, the optimality condition of
    ``sum_k w_k |M_k u + m_k - r_k|`` at a point where terms ``i, j`` vanish and no other
    does is ``lambda_i M_i + lambda_j M_j = -sum_{k != i, j} w_k sign(res_k) M_k`` with
    ``|lambda_i| <= w_i``, ``|lambda_j| <= w_j`` (0 in the subdifferential).  Any other case
    returns None and the caller enumerates.
    """
    i, j = pair
    # a handful of numbers: plain Python floats are several times faster than numpy calls here
    Ml, ml, rl, wl = M.tolist(), m.tolist(), x_ref.tolist(), w.tolist()
    (p00, p01), (p10, p11) = Ml[i], Ml[j]
    det = p00 * p11 - p01 * p10
    if abs(det) < 1e-14 * max(1.0, abs(p00 * p11), abs(p01 * p10)):
        return None
    bi, bj = rl[i] - ml[i], rl[j] - ml[j]
    u0, u1 = (bi * p11 - p01 * bj) / det, (p00 * bj - bi * p10) / det
    t = 1e-9
    if not (ulo[0] + t < u0 < uhi[0] - t and ulo[1] + t < u1 < uhi[1] - t):
        return None
    g0 = g1 = 0.0
    for k, (a0, a1) in enumerate(Ml):
        xk = a0 * u0 + a1 * u1 + ml[k]
        if not (xlo[k] + t < xk < xhi[k] - t):
            return None
        if k in (i, j):
            continue
        res = xk - rl[k]
        if abs(res) < 1e-12:  # degenerate: a third term vanishes too
            return None
        sw = wl[k] if res > 0.0 else -wl[k]
        g0 += sw * a0
        g1 += sw * a1
    # lambda solves P^T lambda = -g
    lam0 = (-g0 * p11 + p10 * g1) / det
    lam1 = (-p00 * g1 + g0 * p01) / det
    if abs(lam0) <= wl[i] and abs(lam1) <= wl[j]:
        return np.array([u0, u1])
    return None


#: ``(i, j, Ci, Cj)``: line pairs and the coefficients of their intersections ``U = rhs_i Ci + rhs_j Cj``
VertexGeometry = tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray]


def vertex_geometry(M: FloatArray, *, state_bounds: bool = False) -> VertexGeometry:
    """Pairwise intersections of the lines of :func:`l1_box` (two inputs), up to their right-hand sides.

    The lines are ``M_i u`` (references), the input bounds ``u_k`` twice, and with
    ``state_bounds`` ``M_i u`` twice more; parallel pairs get infinite coefficients
    (their "intersection" fails every bound).
    """
    lines = np.vstack([M, _EYE2, _EYE2, M, M] if state_bounds else [M, _EYE2, _EYE2])
    i, j = _pairs(lines.shape[0])
    a0, a1, b0, b1 = lines[i, 0], lines[i, 1], lines[j, 0], lines[j, 1]
    with np.errstate(divide="ignore", invalid="ignore"):  # parallel: inf or NaN (0 * inf)
        inv_det = 1.0 / (a0 * b1 - a1 * b0)
        Ci = np.stack([b1 * inv_det, -b0 * inv_det], axis=1)
        Cj = np.stack([-a1 * inv_det, a0 * inv_det], axis=1)
    return i, j, Ci, Cj


def _best_vertex(
    geom: VertexGeometry,
    rhs: FloatArray,
    M: FloatArray,
    m: FloatArray,
    x_ref: FloatArray,
    w: FloatArray,
    ulo: FloatArray,
    uhi: FloatArray,
    x_bounds: tuple[FloatArray, FloatArray] | None,
) -> tuple[FloatArray | None, int]:
    """The intersection of two of the lines in the bounds with the least cost and its pair index (None, -1: none)."""
    i, j, Ci, Cj = geom
    t = 1e-10
    with np.errstate(invalid="ignore", over="ignore"):  # parallel lines: inf/NaN fails the bounds
        U = rhs[i, None] * Ci + rhs[j, None] * Cj
        feasible = ((U >= ulo - t) & (U <= uhi + t)).all(1)
        X = U @ M.T + m
        if x_bounds is not None:
            feasible &= ((X >= x_bounds[0] - t) & (X <= x_bounds[1] + t)).all(1)
        if not feasible.any():
            return None, -1
        cost = np.where(feasible, np.abs(X - x_ref) @ w, np.inf)
    k = int(cost.argmin())
    return np.asarray(np.clip(U[k], ulo, uhi)), k


_EYE2 = np.eye(2)
_EYE2.flags.writeable = False


@functools.cache
def _pairs(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Index pairs ``i < j`` of ``n`` lines (read-only, computed once per ``n``)."""
    i, j = np.triu_indices(n, 1)
    i.flags.writeable = False
    j.flags.writeable = False
    return i, j


def _l1_linprog(
    M: FloatArray, m: FloatArray, r: FloatArray, w: FloatArray, ulo: FloatArray, uhi: FloatArray, xlo: FloatArray, xhi: FloatArray
) -> FloatArray | None:
    """:func:`l1_box` for any number of inputs: ``min w.t`` s.t. ``-t <= M u + m - r <= t`` and the bounds."""
    nx, nu = M.shape
    eye = np.eye(nx)
    A_ub = np.vstack([np.hstack([M, -eye]), np.hstack([-M, -eye]), np.hstack([M, 0 * eye]), np.hstack([-M, 0 * eye])])
    b_ub = np.concatenate([r - m, m - r, xhi - m, m - xlo])
    keep = np.isfinite(b_ub)
    res = scipy.optimize.linprog(
        np.concatenate([np.zeros(nu), w]),
        A_ub=A_ub[keep],
        b_ub=b_ub[keep],
        bounds=[*zip(ulo, uhi, strict=True), *[(0.0, None)] * nx],
        method="highs",
    )
    return np.asarray(res.x[:nu]) if res.status == 0 else None


def _box_lsq(M: FloatArray, r: FloatArray, W: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray | None:
    """``argmin_u (M u - r)^T W (M u - r)`` over ``lo <= u <= hi`` (None if ``M^T W M`` is singular)."""
    H = M.T @ W @ M
    g = M.T @ W @ r
    try:
        u = np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return None
    if (u >= lo).all() and (u <= hi).all():
        return np.asarray(u)
    L = np.linalg.cholesky(0.5 * (W + W.T) + 1e-15 * np.eye(W.shape[0])).T  # W = L^T L
    sol = scipy.optimize.lsq_linear(L @ M, L @ r, bounds=(lo, hi), method="bvls", tol=1e-14)
    return np.asarray(sol.x)
