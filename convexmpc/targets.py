"""Steady-state targets of a model: ``(x_s, u_s)`` with ``x_s = f(x_s, u_s) + d``.

Used by offset-free MPC (:mod:`convexmpc.offset_free`, with the disturbance estimate) and
by NN-MPC's ``target="model"`` option (the network's own equilibrium, ``d = 0``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from plants.protocol import step_and_jacobians

__all__ = ["steady_target"]

FloatArray = NDArray[np.float64]


def steady_target(
    model: Any,
    setpoints: ArrayLike,
    d: ArrayLike,
    guess: tuple[FloatArray, FloatArray],
    *,
    tol: float = 1e-11,
    max_iter: int = 20,
    step_tol: float = 1e-10,
) -> tuple[FloatArray, FloatArray, bool]:
    """Target ``(x_s, u_s)`` with ``x_s = f(x_s, u_s) + d`` and ``x_s[:2] = setpoints``, within bounds.

    Newton's method on the free states ``x_s[2:]`` and the inputs, from ``guess``; it stops
    when the residual is below ``tol`` or a Newton step is below ``step_tol`` (the residual
    after it is then of the order of the step squared, so no further evaluation of ``f``
    is spent to confirm it: from the previous step's target, one evaluation usually
    suffices).  If it fails or the result leaves the bounds, the bounded least-squares problem
    ``min |f(x, u) + d - x|^2 + 1e4 |x[:2] - setpoints|^2`` over the box is solved instead
    (the set-points are then met as closely as the bounds allow).

    Returns
    -------
    x_s, u_s, exact
        The target and whether it meets the set-points exactly.
    """
    r = np.asarray(setpoints, dtype=np.float64)
    dv = np.asarray(d, dtype=np.float64)
    nx = int(model.nx)
    x = np.array(guess[0], dtype=np.float64)
    u = np.array(guess[1], dtype=np.float64)
    x[:2] = r
    x_lo, x_hi = np.asarray(model.x_min), np.asarray(model.x_max)
    u_lo, u_hi = np.asarray(model.u_min), np.asarray(model.u_max)
    eye = np.eye(nx)
    ok = False
    for _ in range(max_iter):
        f, A, B = step_and_jacobians(model, x, u)
        res = f + dv - x
        if np.abs(res).max() < tol:
            ok = True
            break
        J = np.hstack([(A - eye)[:, 2:], B])
        try:
            step = np.linalg.solve(J, -res)
        except np.linalg.LinAlgError:
            break
        x[2:] += step[: nx - 2]
        u += step[nx - 2 :]
        if not np.isfinite(x).all() or not np.isfinite(u).all():
            break
        if np.abs(step).max() < step_tol:
            ok = True
            break
    inside = bool((x >= x_lo).all() and (x <= x_hi).all() and (u >= u_lo).all() and (u <= u_hi).all())
    if ok and inside:
        return x, u, True
    # bounded least squares: the set-points as close as the bounds allow
    z0 = np.clip(np.r_[guess[0], guess[1]], np.r_[x_lo, u_lo], np.r_[x_hi, u_hi])

    def residual(z: FloatArray) -> FloatArray:
        xx, uu = z[:nx], z[nx:]
        return np.r_[np.asarray(model.step(xx, uu)) + dv - xx, 100.0 * (xx[:2] - r)]

    sol = scipy.optimize.least_squares(residual, z0, bounds=(np.r_[x_lo, u_lo], np.r_[x_hi, u_hi]), xtol=1e-12, ftol=1e-12)
    return sol.x[:nx], sol.x[nx:], False
