"""Steady-state targets of a model: find ``(x_s, u_s)`` with ``step(x_s, u_s) = x_s``.

Used by NN-MPC's ``target="model"`` option: the network's own equilibrium for the
set-points (h1, h2), instead of the Torricelli static model's (paper Table 3).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, SolverError
from plants.protocol import Model, step_and_jacobians

__all__ = ["model_steady_state"]

FloatArray = NDArray[np.float64]


def model_steady_state(
    model: Model,
    fixed: Sequence[int],
    values: ArrayLike,
    x_guess: ArrayLike,
    u_guess: ArrayLike,
    *,
    tol: float = 1e-12,
    max_iter: int = 50,
) -> tuple[FloatArray, FloatArray]:
    """Equilibrium of ``model.step`` with the states ``fixed`` held at ``values``.

    Solves ``step(x, u) - x = 0`` (``nx`` equations) for the free states and all inputs
    (``nx - len(fixed) + nu`` unknowns, which must equal ``nx``) by Newton's method with
    backtracking on the residual norm, from ``(x_guess, u_guess)``.

    Raises
    ------
    SolverError
        If Newton does not reach ``tol`` within ``max_iter`` iterations.
    BoundsError
        If the equilibrium lies outside the model's state or input bounds.
    """
    nx, nu = int(model.nx), int(model.nu)
    fixed_idx = np.asarray(fixed, dtype=np.intp)
    free = np.setdiff1d(np.arange(nx), fixed_idx)
    if free.size + nu != nx:
        raise BoundsError(f"fixed: {fixed_idx.size} fixed states leave {free.size + nu} unknowns for {nx} equations")
    x = np.array(x_guess, dtype=np.float64)
    u = np.array(u_guess, dtype=np.float64)
    x[fixed_idx] = np.asarray(values, dtype=np.float64)
    eye = np.eye(nx)

    def residual(xx: FloatArray, uu: FloatArray) -> FloatArray:
        return np.asarray(model.step(xx, uu), dtype=np.float64) - xx

    r = residual(x, u)
    for _ in range(max_iter):
        if np.abs(r).max() < tol:
            break
        _, A, B = step_and_jacobians(model, x, u)
        J = np.hstack([(A - eye)[:, free], B])
        dz = np.linalg.solve(J, -r)
        alpha = 1.0
        while True:
            xt, ut = x.copy(), u + alpha * dz[free.size :]
            xt[free] += alpha * dz[: free.size]
            rt = residual(xt, ut)
            if np.abs(rt).max() < np.abs(r).max() or alpha < 1e-4:
                break
            alpha *= 0.5
        x, u, r = xt, ut, rt
    else:
        if np.abs(r).max() >= tol:
            raise SolverError(
                f"values: no equilibrium found for the fixed states {fixed_idx.tolist()} = "
                f"{np.asarray(values).tolist()} (residual {np.abs(r).max():.2e})"
            )
    x_lo, x_hi = np.asarray(model.x_min), np.asarray(model.x_max)
    u_lo, u_hi = np.asarray(model.u_min), np.asarray(model.u_max)
    if (x < x_lo - 1e-9).any() or (x > x_hi + 1e-9).any() or (u < u_lo - 1e-9).any() or (u > u_hi + 1e-9).any():
        raise BoundsError(
            f"values: the model's equilibrium x={x.round(4).tolist()}, u={u.round(4).tolist()} is outside the bounds"
        )
    return x, u
