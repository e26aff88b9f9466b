"""The linear programme of the L1 steady-state target, for two inputs solved by enumeration.

:func:`l1_box` minimises ``sum_i w_i |M_i u + m_i - r_i|`` over an input box and state bounds
on ``x = M u + m``: the steady states of an affine model are ``x = M u + m``, so this is the
target problem of :func:`convexmpc.reference_targets.l1_target` at one linearisation.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from convexmpc.errors import NotFiniteError

__all__ = ["L1Memo", "VertexGeometry", "l1_box", "vertex_geometry"]

FloatArray = NDArray[np.float64]

#: ``(i, j, Ci, Cj)``: line pairs and the coefficients of their intersections ``U = rhs_i Ci + rhs_j Cj``
VertexGeometry = tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray]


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
    if memo is not None:
        memo.pair = None  # the state bounds decide: no reference pair to certify next time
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
    if np.isnan(cost[k]):  # NaN data (argmin picks a NaN first)
        raise NotFiniteError("M, m, x_ref, w: expected finite values in the L1 target's linear programme")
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
