r"""The linear programme of the L1 steady-state target, solved by vertex enumeration for few inputs.

:func:`l1_box` minimises ``sum_i w_i |M_i u + m_i - r_i|`` over an input box and state bounds on
``x = M u + m``: the steady states of an affine model are ``x = M u + m``, so this is the
target problem of :func:`convexmpc.targets.references.l1_target` at one linearisation.

The optimum of the LP is a vertex of the arrangement of the hyperplanes where a term's sign
changes (``M_i u = r_i - m_i``) and of the bound hyperplanes: with ``nu`` inputs, an
intersection of ``nu`` of them.  For a small number of such intersections (a plant with few
inputs) every one is evaluated and the best kept; beyond :data:`MAX_VERTICES` the LP goes
to :func:`scipy.optimize.linprog` (HiGHS).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from convexmpc.errors import NotFiniteError

__all__ = ["MAX_VERTICES", "L1Memo", "VertexGeometry", "l1_box", "vertex_geometry"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: Largest number of candidate vertices enumerated; larger problems are solved by HiGHS.
MAX_VERTICES = 20_000


@dataclass(frozen=True, eq=False)
class VertexGeometry:
    """The intersections of ``nu`` hyperplanes of :func:`l1_box`, up to their right-hand sides.

    Attributes
    ----------
    subsets : ndarray of int, shape (K, nu)
        The hyperplanes of each intersection (rows of the stacked hyperplane matrix).
    inverses : ndarray, shape (K, nu, nu)
        The inverse of each subset's matrix (NaN for a singular one: its "vertex" fails
        every bound test), so a vertex is ``inverses[k] @ rhs[subsets[k]]``.
    """

    subsets: IntArray
    inverses: FloatArray


@dataclass
class L1Memo:
    """What :func:`l1_box` keeps between calls of one controller (a cache, not a setting).

    Attributes
    ----------
    active : tuple of int, or None
        The ``nu`` reference hyperplanes whose intersection was optimal last time.
    geometry : VertexGeometry or None
        :func:`vertex_geometry` of ``fixed_M``.
    fixed_M : ndarray or None
        The ``M`` the geometry belongs to (LMPC's, which does not change).
    """

    active: tuple[int, ...] | None = None
    geometry: VertexGeometry | None = None
    fixed_M: FloatArray | None = None


def l1_box(
    M: FloatArray, m: FloatArray, x_ref: FloatArray, w: FloatArray, bounds: Any, *, memo: L1Memo | None = None
) -> FloatArray | None:
    r"""``argmin_u sum_i w_i |M_i u + m_i - x^r_i|`` over the input box and the state bounds on ``M u + m``.

    A linear programme, solved exactly by enumerating its candidate vertices (see the
    module docstring): first without the state bounds (that optimum is the answer when it
    meets them), else with them; by HiGHS when there are more than :data:`MAX_VERTICES`.
    None if no input meets the state bounds.

    ``memo`` (an :class:`L1Memo` kept by the caller) makes repeated calls cheap: the vertex
    of last time's reference hyperplanes is tried first and taken when the LP's optimality
    conditions certify it (:func:`_certified`), and the geometry of an ``M`` that does not
    change is kept.

    Raises
    ------
    NotFiniteError
        If the data hold NaN.
    """
    nx, nu = M.shape
    ulo, uhi = np.asarray(bounds.u_min, dtype=np.float64), np.asarray(bounds.u_max, dtype=np.float64)
    xlo, xhi = np.asarray(bounds.x_min, dtype=np.float64), np.asarray(bounds.x_max, dtype=np.float64)
    if np.isnan(x_ref).any() or np.isnan(m).any() or np.isnan(M).any() or np.isnan(w).any():
        raise NotFiniteError("M, m, x_ref, w: expected finite values in the L1 target's linear programme")
    if _count(nx + 2 * nu, nu) > MAX_VERTICES:
        return _l1_linprog(M, m, x_ref, w, ulo, uhi, xlo, xhi)
    if memo is not None and memo.active is not None:
        u = _certified(M, m, x_ref, w, memo.active, ulo, uhi, xlo, xhi)
        if u is not None:
            return u
    if memo is not None and memo.fixed_M is M and memo.geometry is not None:
        geom = memo.geometry
    else:
        geom = vertex_geometry(M)
    rhs = np.concatenate([x_ref - m, ulo, uhi])
    u, k = _best_vertex(geom, rhs, M, m, x_ref, w, ulo, uhi, None)
    if memo is not None:
        memo.active = tuple(int(i) for i in geom.subsets[k]) if u is not None and (geom.subsets[k] < nx).all() else None
    if u is not None:
        x = M @ u + m
        if (x >= xlo - 1e-10).all() and (x <= xhi + 1e-10).all():
            return u
    if memo is not None:
        memo.active = None  # the state bounds decide: no reference set to certify next time
    if _count(3 * nx + 2 * nu, nu) > MAX_VERTICES:
        return _l1_linprog(M, m, x_ref, w, ulo, uhi, xlo, xhi)
    full = vertex_geometry(M, state_bounds=True)
    rhs = np.concatenate([rhs, xlo - m, xhi - m])  # an infinite bound gives no vertex
    return _best_vertex(full, rhs, M, m, x_ref, w, ulo, uhi, (xlo, xhi))[0]


def _certified(
    M: FloatArray,
    m: FloatArray,
    x_ref: FloatArray,
    w: FloatArray,
    active: tuple[int, ...],
    ulo: FloatArray,
    uhi: FloatArray,
    xlo: FloatArray,
    xhi: FloatArray,
) -> FloatArray | None:
    """The intersection of the reference hyperplanes ``active`` if it is optimal for :func:`l1_box`, else None.

    Strictly inside the input and state bounds, the optimality condition of
    ``sum_k w_k |M_k u + m_k - r_k|`` at a point where the terms of ``active`` vanish and no
    other does is ``sum_{i in active} lambda_i M_i = -sum_{k not in active} w_k sign(res_k) M_k``
    with ``|lambda_i| <= w_i`` (0 in the subdifferential).  Any other case returns None and
    the caller enumerates.
    """
    S = list(active)
    Ms = M[S]
    try:
        u = np.linalg.solve(Ms, x_ref[S] - m[S])
    except np.linalg.LinAlgError:
        return None
    t = 1e-9
    if not ((u > ulo + t).all() and (u < uhi - t).all()):
        return None
    x = M @ u + m
    if not ((x > xlo + t).all() and (x < xhi - t).all()):
        return None
    res = x - x_ref
    others = np.ones(M.shape[0], dtype=bool)
    others[S] = False
    if (np.abs(res[others]) < 1e-12).any():  # degenerate: a further term vanishes too
        return None
    g = (w[others] * np.sign(res[others])) @ M[others]
    try:
        lam = np.linalg.solve(Ms.T, -g)
    except np.linalg.LinAlgError:
        return None
    if (np.abs(lam) <= w[S]).all():
        return np.asarray(u)
    return None


def _count(k: int, nu: int) -> int:
    """Number of ``nu``-subsets of ``k`` hyperplanes."""
    return math.comb(k, nu)


def vertex_geometry(M: FloatArray, *, state_bounds: bool = False) -> VertexGeometry:
    """The ``nu``-wise intersections of the hyperplanes of :func:`l1_box`, up to their right-hand sides.

    The hyperplanes are ``M_i u`` (references), the input bounds ``u_k`` twice, and with
    ``state_bounds`` ``M_i u`` twice more; a singular subset gets NaN coefficients (its
    "intersection" fails every bound).
    """
    nu = M.shape[1]
    eye = np.eye(nu)
    lines = np.vstack([M, eye, eye, M, M] if state_bounds else [M, eye, eye])
    subsets = _subsets(lines.shape[0], nu)
    mats = lines[subsets]  # (K, nu, nu)
    det = np.linalg.det(mats)
    scale = np.abs(mats).max(axis=(1, 2))
    ok = np.abs(det) > 1e-14 * np.maximum(scale**nu, 1e-300)
    inverses = np.full(mats.shape, np.nan)
    if ok.any():
        inverses[ok] = np.linalg.inv(mats[ok])
    return VertexGeometry(subsets=subsets, inverses=inverses)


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
    """The intersection in the bounds with the least cost and its index (None, -1: none)."""
    t = 1e-10
    with np.errstate(invalid="ignore", over="ignore"):  # singular subsets and infinite bounds: inf/NaN fails the bounds
        U = np.einsum("kij,kj->ki", geom.inverses, rhs[geom.subsets])
        feasible = ((U >= ulo - t) & (U <= uhi + t)).all(1)
        X = U @ M.T + m
        if x_bounds is not None:
            feasible &= ((X >= x_bounds[0] - t) & (X <= x_bounds[1] + t)).all(1)
        if not feasible.any():
            return None, -1
        cost = np.where(feasible, np.abs(X - x_ref) @ w, np.inf)
    k = int(cost.argmin())
    return np.asarray(np.clip(U[k], ulo, uhi)), k


@functools.cache
def _subsets(n: int, nu: int) -> IntArray:
    """The ``nu``-subsets of ``n`` hyperplanes, in lexicographic order (read-only, computed once)."""
    out = np.array(list(itertools.combinations(range(n), nu)), dtype=np.intp).reshape(-1, nu)
    out.flags.writeable = False
    return out


def _l1_linprog(
    M: FloatArray, m: FloatArray, r: FloatArray, w: FloatArray, ulo: FloatArray, uhi: FloatArray, xlo: FloatArray, xhi: FloatArray
) -> FloatArray | None:
    """:func:`l1_box` by HiGHS: ``min w.t`` s.t. ``-t <= M u + m - r <= t`` and the bounds."""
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
