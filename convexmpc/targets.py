"""Steady-state targets of a model: ``(x_s, u_s)`` with ``x_s = f(x_s, u_s) + d``.

Used by offset-free MPC (:mod:`convexmpc.offset_free`, with the disturbance estimate) and
by NN-MPC's ``target="model"`` option (the network's own equilibrium, ``d = 0``).  These
targets meet the set-points ``x_s[:2]``; :mod:`convexmpc.reference_targets` has the
steady states closest to all references (least squares, least absolute error).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from plants.protocol import step_and_jacobians

__all__ = ["affine_setpoint_target", "steady_state_map", "steady_state_of", "steady_target", "within_bounds"]

FloatArray = NDArray[np.float64]


def within_bounds(model: Any, x: FloatArray, u: FloatArray) -> bool:
    """True if ``x`` and ``u`` are inside the model's state and input bounds."""
    return bool((x >= model.x_min).all() and (x <= model.x_max).all() and (u >= model.u_min).all() and (u <= model.u_max).all())


def affine_setpoint_target(
    lin: Any,
    setpoints: ArrayLike,
    d: ArrayLike,
    bounds: Any,
    *,
    inverse: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Steady state of the affine model ``x+ = A x + B u + c + d`` with ``x[:2] = setpoints``, within bounds.

    The target problem of offset-free linear MPC (Muske & Badgwell 2002):

    .. math::

        x_s = A x_s + B u_s + c + d, \qquad x_{s,1:2} = r

    With as many inputs as set-points it is one linear solve,
    ``[(A - I)[:, 2:], B] @ (x_s[2:], u_s) = -(c + d) - (A - I)[:, :2] @ r``.  If the
    system is singular or the solution leaves the state or input bounds, the steady state
    in the bounds whose first two levels are closest to the set-points:

    .. math::

        \min_{x, u}\; \|x_{1:2} - r\|^2 \quad\text{s.t.}\; x = A x + B u + c + d,\;
        x_{\min} \le x \le x_{\max},\; u_{\min} \le u \le u_{\max}

    (a QP in the two inputs over the steady states ``x = M u + m``, solved exactly by
    enumerating the unconstrained optimum, the minimum along each edge of the feasible
    polygon and its vertices).  Only when no steady state lies in the bounds does the
    target stop being one: the bounded least-squares problem
    ``min 1e4 |(A - I) x + B u + c + d|^2 + |x[:2] - r|^2`` (BVLS) then gives the nearest.

    Parameters
    ----------
    lin
        The affine model (``A``, ``B``, ``c``: a :class:`plants.linearization.AffineModel`).
    setpoints
        References of the first two states, shape ``(2,)``.
    d
        Disturbance estimate, shape ``(nx,)``.
    bounds
        Anything with ``x_min``, ``x_max``, ``u_min``, ``u_max`` (the model).
    inverse
        The inverse of ``[(A - I)[:, 2:], B]``, cached by a caller whose ``A, B`` do not
        change (LMPC); None solves the system.

    Returns
    -------
    x_s, u_s, exact
        The target and whether it meets the set-points exactly.
    """
    A, B = np.asarray(lin.A), np.asarray(lin.B)
    r = np.asarray(setpoints, dtype=np.float64)
    dv = np.asarray(d, dtype=np.float64)
    rhs = -(np.asarray(lin.c) + dv)
    nx, nu = B.shape
    lo, hi = _box_of(bounds)
    if nu == 2:  # [(A - I)[:, 2:], B] is square
        # (A - I)[:, 2:] = A[:, 2:] - I[:, 2:]; (A - I)[:, :2] r = A[:, :2] r - (r, 0)
        b = rhs - A[:, :2] @ r
        b[:2] += r
        try:
            if inverse is not None:
                sol = inverse @ b
            else:
                J = np.concatenate([A[:, 2:], B], axis=1)
                J[2:, : nx - 2] -= np.eye(nx - 2)
                sol = np.linalg.solve(J, b)
        except np.linalg.LinAlgError:
            sol = None
        if sol is not None:
            z = np.concatenate([r, sol])
            # in the box (NaN fails), and a steady state to rounding (an ill-conditioned system is not)
            if (z >= lo).all() and (z <= hi).all():
                res = A @ z[:nx] + B @ z[nx:] - z[:nx] - rhs
                if np.abs(res).max() <= 1e-9 * max(1.0, float(np.abs(rhs).max())):
                    return z[:nx], z[nx:], True
    closest = _closest_steady_state(A, B, rhs, r, lo, hi)
    if closest is not None:
        return closest[0], closest[1], False
    # no steady state in the bounds (or I - A singular): the least steady-state residual, then the set-points
    sel = np.zeros((2, nx + nu))
    sel[0, 0] = sel[1, 1] = 1.0
    M = np.vstack([100.0 * np.hstack([A - np.eye(nx), B]), sel])
    z = scipy.optimize.lsq_linear(M, np.r_[100.0 * rhs, r], bounds=(lo, hi), method="bvls", tol=1e-14).x
    z = np.clip(z, lo, hi)  # BVLS can end 1e-16 outside an active bound
    return np.asarray(z[:nx]), np.asarray(z[nx:]), False


def steady_state_map(A: FloatArray, B: FloatArray, offset: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """The steady states of ``x+ = A x + B u + offset``: ``x = M u + m``, ``M = (I - A)^{-1} B``, ``m = (I - A)^{-1} offset``.

    None when ``I - A`` is singular (an integrator: no unique steady state per input).
    """
    nx = A.shape[0]
    try:
        Mm = np.linalg.solve(np.eye(nx) - A, np.column_stack([B, offset]))
    except np.linalg.LinAlgError:
        return None
    return np.asarray(Mm[:, :-1], dtype=np.float64), np.asarray(Mm[:, -1], dtype=np.float64)


def _closest_steady_state(
    A: FloatArray, B: FloatArray, rhs: FloatArray, r: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """The steady state in the bounds with ``x[:2]`` closest to ``r``: a QP in two inputs, solved exactly.

    The steady states are ``x = M u + m`` (``M = (I - A)^{-1} B``, ``m = -(I - A)^{-1} rhs``);
    ``|M[:2] u + m[:2] - r|^2`` is minimised over the polygon of inputs in their box whose
    state is in its bounds.  The optimum is the unconstrained one, the minimum along one
    edge line, or a vertex: every candidate inside the polygon is evaluated.  None for
    other than two inputs, a singular ``I - A`` or an empty polygon.
    """
    nx, nu = B.shape
    if nu != 2:
        return None
    mm = steady_state_map(A, B, -rhs)
    if mm is None:
        return None
    M, m = mm
    ulo, uhi, xlo, xhi = lo[nx:], hi[nx:], lo[:nx], hi[:nx]
    G, h = M[:2], r - m[:2]
    lines = np.vstack([np.eye(2), np.eye(2), M, M])  # a . u = b: the polygon's edge lines
    offs = np.concatenate([ulo, uhi, xlo - m, xhi - m])
    keep = np.isfinite(offs)
    lines, offs = lines[keep], offs[keep]
    cand = []
    try:
        cand.append(np.linalg.lstsq(G, h, rcond=None)[0])  # unconstrained
    except np.linalg.LinAlgError:
        pass
    for a, b in zip(lines, offs, strict=True):  # the minimum along each edge line
        n2 = float(a @ a)
        if n2 == 0.0:
            continue
        p0, v = a * (b / n2), np.array([-a[1], a[0]])
        gv = G @ v
        t = float(gv @ (h - G @ p0)) / float(gv @ gv) if float(gv @ gv) > 0.0 else 0.0
        cand.append(p0 + t * v)
    i, j = np.triu_indices(len(offs), 1)  # vertices
    P = np.stack([lines[i], lines[j]], axis=1)  # (K, 2, 2)
    det = np.linalg.det(P)
    ok = np.abs(det) > 1e-12
    if ok.any():
        cand.extend(np.linalg.solve(P[ok], np.stack([offs[i], offs[j]], axis=1)[ok][..., None])[..., 0])
    U = np.array(cand)
    X = U @ M.T + m
    t = 1e-10
    feasible = ((U >= ulo - t) & (U <= uhi + t)).all(1) & ((X >= xlo - t) & (X <= xhi + t)).all(1)
    if not feasible.any():
        return None
    cost = np.where(feasible, ((X[:, :2] - r) ** 2).sum(1), np.inf)
    u = np.clip(U[int(cost.argmin())], ulo, uhi)
    return M @ u + m, u


def _box_of(bounds: Any) -> tuple[FloatArray, FloatArray]:
    """Bounds of ``z = (x, u)``: ``bounds.z_min, z_max`` where it caches them, else concatenated."""
    lo = getattr(bounds, "z_min", None)
    hi = getattr(bounds, "z_max", None)
    if lo is None or hi is None:
        lo = np.concatenate([np.asarray(bounds.x_min), np.asarray(bounds.u_min)])
        hi = np.concatenate([np.asarray(bounds.x_max), np.asarray(bounds.u_max)])
    return lo, hi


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
    suffices).  If it fails or the result leaves the bounds, the steady state in the bounds
    with ``x[:2]`` closest to the set-points is computed by sequential quadratic programming
    (:func:`_closest_steady_state_slp`: the exact two-input QP of the affine fallback on the
    model linearised at the current point, then Newton to the exact steady state of its
    input).  Only if that fails, the bounded least-squares problem
    ``min 1e4 |f(x, u) + d - x|^2 + |x[:2] - setpoints|^2`` over the box gives a target that
    is nearly a steady state.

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
    if ok and within_bounds(model, x, u):
        return x, u, True
    lo, hi = _box_of(model)
    closest = _closest_steady_state_slp(model, r, dv, guess, lo, hi)
    if closest is not None:
        return closest[0], closest[1], False
    # bounded least squares: nearly steady, the set-points as close as the bounds allow
    z0 = np.clip(np.r_[guess[0], guess[1]], np.r_[x_lo, u_lo], np.r_[x_hi, u_hi])

    nu = u.size
    sel = np.zeros((2, nx + nu))
    sel[0, 0] = sel[1, 1] = 1.0
    cache: dict[bytes, tuple[FloatArray, FloatArray, FloatArray]] = {}

    def lin(z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        key = z.tobytes()
        if key not in cache:
            cache.clear()
            f, A, B = step_and_jacobians(model, z[:nx], z[nx:])
            cache[key] = (np.asarray(f), np.asarray(A), np.asarray(B))
        return cache[key]

    def residual(z: FloatArray) -> FloatArray:  # steadiness weighted 100 (1e4 in the squares) over the set-points
        f, _, _ = lin(z)
        return np.concatenate([100.0 * (f + dv - z[:nx]), z[:2] - r])

    def jacobian(z: FloatArray) -> FloatArray:  # the model's own Jacobians (one evaluation per point)
        _, A, B = lin(z)
        return np.vstack([100.0 * np.hstack([A - eye, B]), sel])

    bounds = (np.concatenate([x_lo, u_lo]), np.concatenate([x_hi, u_hi]))
    sol = scipy.optimize.least_squares(residual, z0, jac=jacobian, bounds=bounds, xtol=1e-12, ftol=1e-12)
    return sol.x[:nx], sol.x[nx:], False


def steady_state_of(
    model: Any, u: FloatArray, x0: FloatArray, d: FloatArray, *, tol: float = 1e-10, max_iter: int = 20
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
            x = x - np.linalg.solve(A - eye, res)
        except np.linalg.LinAlgError:
            return None
        if not np.isfinite(x).all():
            return None
    return None


def _closest_steady_state_slp(
    model: Any,
    r: FloatArray,
    d: FloatArray,
    guess: tuple[FloatArray, FloatArray],
    lo: FloatArray,
    hi: FloatArray,
    iterations: int = 25,
) -> tuple[FloatArray, FloatArray] | None:
    """The steady state in the bounds with ``x[:2]`` closest to ``r``, for a nonlinear model.

    Each iteration linearises at the current point, takes the input of
    :func:`_closest_steady_state` for that affine model and brings ``x`` to the exact steady
    state of the input (:func:`steady_state_of`); a fixed point meets the optimality
    conditions of the nonlinear problem, since ``(I - A)^{-1} B`` is the exact sensitivity
    of the steady states to the input.  Where the optimum meets two active constraints the
    iteration converges quadratically; with one (the minimum along an edge) linearly, as
    Gauss-Newton.  None if an iteration fails, it does not settle or the result leaves the
    bounds.
    """
    nx = int(model.nx)
    x = np.clip(np.asarray(guess[0], dtype=np.float64), lo[:nx], hi[:nx])
    u = np.clip(np.asarray(guess[1], dtype=np.float64), lo[nx:], hi[nx:])
    for _ in range(iterations):
        f, A, B = step_and_jacobians(model, x, u)
        got = _closest_steady_state(A, B, -(f - A @ x - B @ u + d), r, lo, hi)
        if got is None:
            return None
        u_new = got[1]
        x_new = steady_state_of(model, u_new, got[0], d)
        if x_new is None:
            return None
        moved = max(np.abs(u_new - u).max(), np.abs(x_new - x).max())
        x, u = x_new, u_new
        if moved < 1e-10:
            z = np.concatenate([x, u])
            if (z < lo - 1e-12).any() or (z > hi + 1e-12).any():
                return None
            z = np.clip(z, lo, hi)  # an active bound met to rounding
            return z[:nx], z[nx:]
    return None
