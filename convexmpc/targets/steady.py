r"""Steady states of a model and the controlled variables a target is asked to meet.

A steady state of ``x+ = f(x, u) + d`` is a pair with ``x = f(x, u) + d``.  For an affine
model ``f = A x + B u + c`` they form the affine family ``x = M u + m`` with
``M = (I - A)^{-1} B`` and ``m = (I - A)^{-1} (c + d)`` (:func:`steady_state_map`).

The *controlled variables* of a target are ``z = C x``: a set of states
(:class:`Controlled` from indices) or any linear combination of them (from a matrix).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import DimensionError
from convexmpc.linalg import solve
from convexmpc.model.protocol import Model, step_and_jacobians
from convexmpc.qp.dense import solve_dense_qp
from convexmpc.validation import inside

__all__ = [
    "Controlled",
    "box_of",
    "closest_on_map",
    "closest_steady_state",
    "steady_state_map",
    "steady_state_of",
    "within_bounds",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class Controlled:
    """The controlled variables ``C x`` of a target, shape ``(nc, nx)``.

    Attributes
    ----------
    matrix : ndarray, shape (nc, nx)
        ``C``.
    indices : ndarray of int or None
        The states ``C`` selects, when each row of ``C`` is a unit vector on a different
        state (then a target can hold those states at their set-points exactly and solve for
        the rest); None for a general ``C``.
    free : ndarray of int or None
        The other states (with ``indices``).
    """

    matrix: FloatArray
    indices: IntArray | None
    free: IntArray | None

    @property
    def size(self) -> int:
        """Number of controlled variables ``nc``."""
        return int(self.matrix.shape[0])

    @cached_property
    def free_columns(self) -> FloatArray:
        """``(nx, nx)``: column ``i`` the unit vector on state ``free[i]``, zero beyond ``len(free)`` (needs ``free``).

        The ``-I`` part of the square set-point matrix ``[(A - I)[:, free], B]``.
        """
        if self.free is None:
            raise DimensionError("free_columns: defined when C selects states (free is None for a general C)")
        nx = self.matrix.shape[1]
        E = np.zeros((nx, nx))
        E[self.free, np.arange(self.free.size)] = 1.0
        E.flags.writeable = False
        return E

    @classmethod
    def of(cls, spec: ArrayLike | Sequence[int] | Controlled | None, nx: int, name: str = "controlled") -> Controlled:
        """From state indices (a sequence of ints), an ``(nc, nx)`` matrix, or None (every state).

        Raises
        ------
        DimensionError
            For indices outside ``0..nx-1``, repeated indices, or a matrix of the wrong width.
        """
        if isinstance(spec, Controlled):
            if spec.matrix.shape[1] != nx:
                raise DimensionError(f"{name}: expected {nx} columns, got {spec.matrix.shape[1]}")
            return spec
        if spec is None:
            return cls._from_indices(np.arange(nx), nx)
        arr = np.asarray(spec)
        if arr.ndim == 1 and arr.size and np.issubdtype(arr.dtype, np.integer):
            idx = arr.astype(np.intp)
            if (idx < 0).any() or (idx >= nx).any() or np.unique(idx).size != idx.size:
                raise DimensionError(f"{name}: expected distinct state indices in 0..{nx - 1}, got {arr.tolist()}")
            return cls._from_indices(idx, nx)
        try:
            C = np.asarray(spec, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DimensionError(f"{name}: expected state indices or an (nc, {nx}) matrix, got {spec!r}") from exc
        if C.ndim != 2 or C.shape[1] != nx or C.shape[0] < 1:
            raise DimensionError(f"{name}: expected state indices or an (nc, {nx}) matrix, got shape {C.shape}")
        if not np.isfinite(C).all():
            raise DimensionError(f"{name}: expected a finite matrix")
        unit = (np.count_nonzero(C, axis=1) == 1) & (C.max(axis=1) == 1.0)
        if unit.all():
            idx = np.argmax(C, axis=1).astype(np.intp)
            if np.unique(idx).size == idx.size:
                return cls._from_indices(idx, nx)
        C = C.copy()
        C.flags.writeable = False
        return cls(matrix=C, indices=None, free=None)

    @classmethod
    def _from_indices(cls, idx: IntArray, nx: int) -> Controlled:
        C = np.zeros((idx.size, nx))
        C[np.arange(idx.size), idx] = 1.0
        free = np.setdiff1d(np.arange(nx), idx).astype(np.intp)
        for a in (C, idx, free):
            a.flags.writeable = False
        return cls(matrix=C, indices=idx, free=free)


def within_bounds(model: Any, x: FloatArray, u: FloatArray) -> bool:
    """True if ``x`` and ``u`` are inside the model's state and input bounds."""
    return inside(x, model.x_min, model.x_max) and inside(u, model.u_min, model.u_max)


def box_of(bounds: Any) -> tuple[FloatArray, FloatArray]:
    """Bounds of ``z = (x, u)``: ``bounds.z_min, z_max`` where it caches them, else concatenated."""
    lo = getattr(bounds, "z_min", None)
    hi = getattr(bounds, "z_max", None)
    if lo is None or hi is None:
        lo = np.concatenate([np.asarray(bounds.x_min, dtype=np.float64), np.asarray(bounds.u_min, dtype=np.float64)])
        hi = np.concatenate([np.asarray(bounds.x_max, dtype=np.float64), np.asarray(bounds.u_max, dtype=np.float64)])
    return lo, hi


def steady_state_map(A: FloatArray, B: FloatArray, offset: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """The steady states of ``x+ = A x + B u + offset``: ``x = M u + m``, ``M = (I - A)^{-1} B``, ``m = (I - A)^{-1} offset``.

    None when ``I - A`` is singular (an integrator: no unique steady state per input).
    """
    nx = A.shape[0]
    try:
        Mm = solve(np.eye(nx) - A, np.column_stack([B, offset]))
    except np.linalg.LinAlgError:
        return None
    return np.asarray(Mm[:, :-1], dtype=np.float64), np.asarray(Mm[:, -1], dtype=np.float64)


def steady_state_of(
    model: Model, u: FloatArray, x0: FloatArray, d: FloatArray, *, tol: float = 1e-10, max_iter: int = 20
) -> FloatArray | None:
    """The state ``x`` with ``x = f(x, u) + d`` for the input ``u`` (Newton from ``x0``; None if it fails)."""
    x = np.array(x0, dtype=np.float64)
    eye = np.eye(x.size)
    for _ in range(max_iter):
        f, A, _ = step_and_jacobians(model, x, u)
        res = f + d - x
        if np.abs(res).max() < tol:
            return x
        try:
            x = x - solve(A - eye, res)
        except np.linalg.LinAlgError:
            return None
        if not np.isfinite(x).all():
            return None
    return None


def closest_steady_state(
    A: FloatArray,
    B: FloatArray,
    offset: FloatArray,
    C: FloatArray,
    W: FloatArray,
    r: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    *,
    tie: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray] | None:
    r"""The steady state of ``x+ = A x + B u + offset`` in the bounds whose ``C x`` is closest to ``r``.

    .. math::

        \min_{u}\; (C x - r)^T W (C x - r) \quad\text{s.t.}\; x = M u + m,\;
        x_{\min} \le x \le x_{\max},\; u_{\min} \le u \le u_{\max}

    a QP in the inputs over the steady states ``x = M u + m`` (:func:`steady_state_map`,
    :func:`closest_on_map`).

    Parameters
    ----------
    A, B, offset
        The affine model.
    C, W, r
        Controlled variables ``(nc, nx)``, their weight ``(nc, nc)`` and set-points ``(nc,)``.
    lo, hi
        Bounds of ``(x, u)``, shape ``(nx + nu,)``.
    tie
        ``(u_t, R)``: see :func:`closest_on_map`.

    Returns
    -------
    (x, u) or None
        None when ``I - A`` is singular or no steady state lies in the bounds.
    """
    mm = steady_state_map(A, B, offset)
    if mm is None:
        return None
    u = closest_on_map(mm[0], mm[1], C, W, r, lo, hi, tie=tie)
    if u is None:
        return None
    nx = A.shape[0]
    return np.clip(mm[0] @ u + mm[1], lo[:nx], hi[:nx]), u  # an active state bound met to rounding


def closest_on_map(
    M: FloatArray,
    m: FloatArray,
    C: FloatArray,
    W: FloatArray,
    r: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    *,
    tie: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray | None:
    """The input of :func:`closest_steady_state` on the steady states ``x = M u + m``; None if none is in the bounds.

    Solved exactly by :func:`~convexmpc.qp.dense.solve_dense_qp`.  Where the weighted
    distance does not fix ``u`` (fewer controlled variables than inputs), ``tie = (u_t, R)``
    adds ``eps |u - u_t|_R^2`` with ``eps`` 1e-9 of the cost's scale, which picks among the
    equally close steady states the one nearest ``u_t``.
    """
    nx = M.shape[0]
    G = C @ M
    WG = W @ G
    H = G.T @ WG
    f = -(WG.T @ (r - C @ m))
    if tie is not None:
        eig = np.linalg.eigvalsh(0.5 * (H + H.T))
        if eig[0] <= 1e-10 * max(float(eig[-1]), 1e-300):
            u_t, R = tie
            eps = 1e-9 * max(float(np.abs(H).max(initial=0.0)), 1e-12) / max(float(np.abs(R).max()), 1e-300)
            H = H + eps * R
            f = f - eps * (R @ u_t)
    xlo, xhi = lo[:nx] - m, hi[:nx] - m
    keep = np.isfinite(xlo) | np.isfinite(xhi)
    res = solve_dense_qp(H, f, M[keep], xlo[keep], xhi[keep], x_min=lo[nx:], x_max=hi[nx:])
    if not res.solved:
        return None
    u = np.clip(res.x, lo[nx:], hi[nx:])
    x = M @ u + m
    t = 1e-9 * (1.0 + np.abs(x))
    if (x < lo[:nx] - t).any() or (x > hi[:nx] + t).any():
        return None
    return np.asarray(u)
