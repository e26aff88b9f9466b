r"""Set-point targets: the steady state ``x_s = f(x_s, u_s) + d`` with ``C x_s = r``, within bounds.

The target problem of offset-free MPC (Muske & Badgwell 2002; Pannocchia & Rawlings 2003)
and of a controller asked to track outputs: with as many controlled variables ``C x`` as
inputs it has, as a rule, one solution; when that solution leaves the bounds, or ``C`` has
more or fewer rows than there are inputs, the target is the steady state in the bounds whose
``C x`` is closest to ``r`` (least squares).  :func:`affine_setpoint_target` is the affine
case (LMPC, LTV-MPC), :func:`steady_target` the nonlinear one (NLMPC, NN-MPC).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConvexMPCError, NotFiniteError
from convexmpc.linalg import solve
from convexmpc.model.protocol import Model, step_and_jacobians
from convexmpc.targets.steady import Controlled, box_of, closest_steady_state, steady_state_of, within_bounds
from convexmpc.validation import is_finite

__all__ = ["LastEvaluation", "affine_setpoint_target", "meets", "setpoint_system", "steady_target"]

FloatArray = NDArray[np.float64]


class LastEvaluation:
    """The last ``step_and_jacobians(model, x, u)`` of a target's Newton iteration (a cache kept by the caller).

    Newton's last evaluation is at the target it returns, and an offset-free controller
    starts the next step's Newton from that target (only the disturbance estimate has moved),
    so its first evaluation is this one.  It keeps copies (a model may reuse its output
    buffers); the caller must not write into the arrays it returns.
    """

    def __init__(self) -> None:
        self._model: object | None = None
        self._key: bytes = b""
        self._value: tuple[FloatArray, FloatArray, FloatArray] | None = None

    def evaluate(self, model: Model, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``step_and_jacobians(model, x, u)``, reused when ``model``, ``x`` and ``u`` are those of the last call."""
        key = x.tobytes() + u.tobytes()
        if self._value is None or model is not self._model or key != self._key:
            self._value = None  # nothing stale is kept if the evaluation raises
            f, A, B = step_and_jacobians(model, x, u)
            self._model, self._key = model, key
            self._value = (np.array(f, dtype=np.float64), np.array(A, dtype=np.float64), np.array(B, dtype=np.float64))
        return self._value

    def clear(self) -> None:
        """Forget the evaluation."""
        self._model, self._key, self._value = None, b"", None


def meets(z: FloatArray, r: FloatArray) -> bool:
    """True if the controlled variables ``z`` meet the set-points ``r`` to rounding (1e-9, relative)."""
    return bool(np.abs(z - r).max(initial=0.0) <= 1e-9 * (1.0 + float(np.abs(r).max(initial=0.0))))


def setpoint_system(A: FloatArray, B: FloatArray, controlled: Controlled) -> FloatArray | None:
    """The square matrix of the set-point equations, or None when they are not square.

    With ``C`` selecting the states ``i`` (the others ``j``), the unknowns are ``x_j`` and
    ``u`` and the matrix is ``[(A - I)[:, j], B]``; for a general ``C`` they are ``(x, u)`` and
    it is ``[[A - I, B], [C, 0]]``.  Square when there are as many controlled variables as
    inputs.
    """
    nx, nu = B.shape
    if controlled.size != nu:
        return None
    if controlled.free is not None:
        J = np.concatenate((A[:, controlled.free], B), axis=1)
        J -= controlled.free_columns
        return J
    top = np.concatenate([A - np.eye(nx), B], axis=1)
    return np.vstack([top, np.concatenate([controlled.matrix, np.zeros((nu, nu))], axis=1)])


def _solve_setpoint(
    A: FloatArray, B: FloatArray, rhs: FloatArray, controlled: Controlled, r: FloatArray, inverse: FloatArray | None
) -> tuple[FloatArray, FloatArray] | None:
    """Solve ``x = A x + B u - rhs``, ``C x = r`` (square case); None if singular."""
    nx = B.shape[0]
    idx, free = controlled.indices, controlled.free
    if idx is not None and free is not None:
        # (A - I)[:, j] x_j + B u = rhs - (A - I)[:, i] r, with (A - I)[:, i] r = A[:, i] r - (r at rows i)
        b = rhs - A[:, idx] @ r
        b[idx] += r
    else:
        b = np.concatenate([rhs, r])
    try:
        if inverse is not None:
            sol = inverse @ b
        else:
            J = setpoint_system(A, B, controlled)
            if J is None:
                return None
            sol = solve(J, b)
    except np.linalg.LinAlgError:
        return None
    if idx is not None and free is not None:
        x = np.empty(nx)
        x[idx] = r
        x[free] = sol[: free.size]
        return x, sol[free.size :]
    return sol[:nx], sol[nx:]


def affine_setpoint_target(
    lin: Any,
    controlled: Controlled,
    setpoints: ArrayLike,
    d: ArrayLike,
    bounds: Any,
    *,
    inverse: FloatArray | None = None,
    weight: FloatArray | None = None,
    tie: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Steady state of the affine model ``x+ = A x + B u + c + d`` with ``C x = r``, within bounds.

    .. math::

        x_s = A x_s + B u_s + c + d, \qquad C x_s = r

    With as many controlled variables as inputs this is one linear solve
    (:func:`setpoint_system`).  If it is singular, not square, or its solution leaves the
    state or input bounds, the steady state in the bounds closest to the set-points:

    .. math::

        \min_{x, u}\; \|C x - r\|^2 \quad\text{s.t.}\; x = A x + B u + c + d,\;
        x_{\min} \le x \le x_{\max},\; u_{\min} \le u \le u_{\max}

    (:func:`~convexmpc.targets.steady.closest_steady_state`).  Only when no steady state
    lies in the bounds does the target stop being one: the bounded least-squares problem
    ``min 1e4 |(A - I) x + B u + c + d|^2 + |C x - r|^2`` (BVLS) then gives the nearest.

    Parameters
    ----------
    lin
        The affine model (``A``, ``B``, ``c``: a :class:`convexmpc.model.AffineModel`).
    controlled
        The controlled variables ``C x``.
    setpoints
        ``r``, shape ``(nc,)``.
    d
        Disturbance estimate, shape ``(nx,)``.
    bounds
        Anything with ``x_min``, ``x_max``, ``u_min``, ``u_max`` (the model).
    inverse
        The inverse of :func:`setpoint_system`, cached by a caller whose ``A, B`` do not
        change (LMPC); None solves the system.
    weight
        ``W`` of the least-squares fallback ``|C x - r|_W^2`` (default the identity).
    tie
        ``(u_t, R)`` of :func:`~convexmpc.targets.steady.closest_on_map`: where the set-points
        do not fix the input, the steady state nearest ``u_t``.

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
    lo, hi = box_of(bounds)
    sol = _solve_setpoint(A, B, rhs, controlled, r, inverse) if controlled.size == nu else None
    if sol is not None:
        z = np.concatenate(sol)
        # in the box (NaN fails), and a steady state to rounding (an ill-conditioned system is not)
        if (z >= lo).all() and (z <= hi).all():
            res = A @ z[:nx] + B @ z[nx:] - z[:nx] - rhs
            if np.abs(res).max() <= 1e-9 * max(1.0, float(np.abs(rhs).max())):
                return z[:nx], z[nx:], True
    W = np.eye(controlled.size) if weight is None else weight
    closest = closest_steady_state(A, B, -rhs, controlled.matrix, W, r, lo, hi, tie=tie)
    if closest is not None:
        return closest[0], closest[1], meets(controlled.matrix @ closest[0], r)
    # no steady state in the bounds (or I - A singular): the least steady-state residual, then the set-points
    sel = np.concatenate([controlled.matrix, np.zeros((controlled.size, nu))], axis=1)
    Mls = np.vstack([100.0 * np.hstack([A - np.eye(nx), B]), sel])
    z = scipy.optimize.lsq_linear(Mls, np.r_[100.0 * rhs, r], bounds=(lo, hi), method="bvls", tol=1e-14).x
    z = np.clip(z, lo, hi)  # BVLS can end 1e-16 outside an active bound
    return np.asarray(z[:nx]), np.asarray(z[nx:]), False


def steady_target(
    model: Model,
    controlled: Controlled,
    setpoints: ArrayLike,
    d: ArrayLike,
    guess: tuple[FloatArray, FloatArray],
    *,
    tol: float = 1e-11,
    max_iter: int = 20,
    step_tol: float = 1e-10,
    weight: FloatArray | None = None,
    tie: tuple[FloatArray, FloatArray] | None = None,
    memo: LastEvaluation | None = None,
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Target ``(x_s, u_s)`` with ``x_s = f(x_s, u_s) + d`` and ``C x_s = r``, within bounds.

    With as many controlled variables as inputs, Newton's method on the set-point equations
    (:func:`setpoint_system`: on the free states and the inputs when ``C`` selects states),
    from ``guess``; it stops when the residual is below ``tol`` or a Newton step is below
    ``step_tol`` (the residual after it is then of the order of the step squared, so no
    further evaluation of ``f`` is spent to confirm it: from the previous step's target, one
    evaluation usually suffices).  If it fails, is not square, or the result leaves the
    bounds, the steady state in the bounds with ``C x`` closest to the set-points,

    .. math::

        \min_{x, u}\; \tfrac12 (C x - r)^T W (C x - r) \quad\text{s.t.}\;
        x = f(x, u) + d,\; x_{\min} \le x \le x_{\max},\; u_{\min} \le u \le u_{\max},

    is computed by sequential linear-quadratic steps on the steady-state map
    (:func:`_closest_steady_state_slp`), and where those do not settle, by SLSQP on
    ``(x, u)`` (:func:`_closest_steady_state_nlp`): the case of set-points beyond a fold of
    the model's steady-state map, whose closest steady state is where ``C (I - A)^{-1} B``
    is singular and the linearised problem's answer jumps between iterates.  Only if both
    fail, the bounded least-squares problem ``min 1e4 |f(x, u) + d - x|^2 + |C x - r|^2`` over
    the box gives a target that is nearly a steady state.  ``weight`` (``W`` of
    ``|C x - r|_W^2``) and ``tie`` are those of :func:`affine_setpoint_target`.  ``memo``
    (a :class:`LastEvaluation` kept by the caller) holds Newton's last evaluation, so a call
    from the previous call's target does not evaluate the model there again.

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
    nu = u.size
    memo = memo if memo is not None else LastEvaluation()
    newton_ok = controlled.size == nu and _newton(model, controlled, r, dv, x, u, tol, max_iter, step_tol, memo)
    if newton_ok and within_bounds(model, x, u):
        return x, u, True
    lo, hi = box_of(model)
    closest = _closest_steady_state_slp(model, controlled, r, dv, guess, lo, hi, weight=weight, tie=tie)
    if closest is None:
        closest = _closest_steady_state_nlp(model, controlled, r, dv, guess, lo, hi, weight=weight, tie=tie)
    if closest is not None:
        return closest[0], closest[1], meets(controlled.matrix @ closest[0], r)
    # bounded least squares: nearly steady, the set-points as close as the bounds allow
    z0 = np.clip(np.r_[guess[0], guess[1]], lo, hi)
    eye = np.eye(nx)
    sel = np.concatenate([controlled.matrix, np.zeros((controlled.size, nu))], axis=1)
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
        return np.concatenate([100.0 * (f + dv - z[:nx]), controlled.matrix @ z[:nx] - r])

    def jacobian(z: FloatArray) -> FloatArray:  # the model's own Jacobians (one evaluation per point)
        _, A, B = lin(z)
        return np.vstack([100.0 * np.hstack([A - eye, B]), sel])

    sol = scipy.optimize.least_squares(residual, z0, jac=jacobian, bounds=(lo, hi), xtol=1e-12, ftol=1e-12)
    return sol.x[:nx], sol.x[nx:], False


def _newton(
    model: Model,
    controlled: Controlled,
    r: FloatArray,
    d: FloatArray,
    x: FloatArray,
    u: FloatArray,
    tol: float,
    max_iter: int,
    step_tol: float,
    memo: LastEvaluation,
) -> bool:
    """Newton on ``f(x, u) + d - x = 0``, ``C x = r`` in place on ``x, u``; True when it converged."""
    nx = x.size
    idx, free = controlled.indices, controlled.free
    if idx is not None:
        x[idx] = r
    for _ in range(max_iter):
        f, A, B = memo.evaluate(model, x, u)
        res = f + d - x
        if idx is None:
            res = np.concatenate([res, controlled.matrix @ x - r])
        if _MAX(_ABS(res)) < tol:
            return True
        J = setpoint_system(A, B, controlled)
        if J is None:
            return False
        try:
            step = solve(J, -res)
        except np.linalg.LinAlgError:
            return False
        if idx is not None and free is not None:
            x[free] += step[: free.size]
            u += step[free.size :]
        else:
            x += step[:nx]
            u += step[nx:]
        if not (is_finite(x) and is_finite(u)):
            return False
        if _MAX(_ABS(step)) < step_tol:
            return True
    return False


_MAX, _ABS = np.maximum.reduce, np.abs  # ufunc reduce: ndarray.max adds a Python wrapper


def _closest_steady_state_slp(
    model: Model,
    controlled: Controlled,
    r: FloatArray,
    d: FloatArray,
    guess: tuple[FloatArray, FloatArray],
    lo: FloatArray,
    hi: FloatArray,
    iterations: int = 25,
    *,
    weight: FloatArray | None = None,
    tie: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray] | None:
    """The steady state in the bounds with ``C x`` closest to ``r``, for a nonlinear model.

    Each iteration linearises at the current point, takes the input of
    :func:`~convexmpc.targets.steady.closest_steady_state` for that affine model and brings
    ``x`` to the exact steady state of the input (:func:`steady_state_of`); a fixed point
    meets the optimality conditions of the nonlinear problem, since ``(I - A)^{-1} B`` is the
    exact sensitivity of the steady states to the input.  Where the optimum meets as many
    active constraints as there are inputs the iteration converges quadratically; otherwise
    linearly, as Gauss-Newton.  None if an iteration fails, it does not settle or the result
    leaves the bounds.
    """
    nx = int(model.nx)
    C = controlled.matrix
    W = np.eye(controlled.size) if weight is None else weight
    x = np.clip(np.asarray(guess[0], dtype=np.float64), lo[:nx], hi[:nx])
    u = np.clip(np.asarray(guess[1], dtype=np.float64), lo[nx:], hi[nx:])
    for _ in range(iterations):
        f, A, B = step_and_jacobians(model, x, u)
        got = closest_steady_state(A, B, f - A @ x - B @ u + d, C, W, r, lo, hi, tie=tie)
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


def _closest_steady_state_nlp(
    model: Model,
    controlled: Controlled,
    r: FloatArray,
    d: FloatArray,
    start: tuple[FloatArray, FloatArray],
    lo: FloatArray,
    hi: FloatArray,
    *,
    weight: FloatArray | None = None,
    tie: tuple[FloatArray, FloatArray] | None = None,
    max_iter: int = 100,
) -> tuple[FloatArray, FloatArray] | None:
    """The steady state in the bounds with ``C x`` closest to ``r``, by SLSQP on ``(x, u)``.

    The problem of :func:`steady_target`, with the model's own Jacobians for the equality
    constraints ``f(x, u) + d - x = 0`` (one evaluation per point), from ``start`` clipped
    into the bounds.  SLSQP's answer is then made an exact steady state of its input
    (:func:`steady_state_of`) and checked against the bounds.  Where the distance does not
    fix the input (fewer controlled variables than inputs), ``tie = (u_t, R)`` then picks
    among the equally close steady states: one step of
    :func:`~convexmpc.targets.steady.closest_steady_state` with that tie, linearised at
    SLSQP's answer, taken where it lands on a steady state in the bounds no farther from the
    set-points.  None if SLSQP does not converge, the model is not finite on its way, or the
    result is not a steady state in the bounds.
    """
    nx = int(model.nx)
    C = controlled.matrix
    W = np.eye(controlled.size) if weight is None else np.asarray(weight, dtype=np.float64)
    W = 0.5 * (W + W.T)
    z0 = np.clip(np.concatenate([np.asarray(start[0], dtype=np.float64), np.asarray(start[1], dtype=np.float64)]), lo, hi)
    eye = np.eye(nx)
    memo = LastEvaluation()  # SLSQP asks for the defect and its Jacobian at the same point

    def evaluate(z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        return memo.evaluate(model, z[:nx], z[nx:])

    def distance(x: FloatArray) -> float:
        e = C @ x - r
        return 0.5 * float(e @ W @ e)

    def gradient(z: FloatArray) -> FloatArray:
        g = np.zeros(z.size)
        g[:nx] = C.T @ (W @ (C @ z[:nx] - r))
        return g

    def defect(z: FloatArray) -> FloatArray:
        return evaluate(z)[0] + d - z[:nx]

    def defect_jacobian(z: FloatArray) -> FloatArray:
        _, A, B = evaluate(z)
        return np.hstack([A - eye, B])

    try:
        with np.errstate(all="ignore"):
            sol = scipy.optimize.minimize(
                lambda z: distance(z[:nx]),
                z0,
                jac=gradient,
                bounds=scipy.optimize.Bounds(lo, hi),
                constraints=[{"type": "eq", "fun": defect, "jac": defect_jacobian}],
                method="SLSQP",
                options={"ftol": 1e-16, "maxiter": max_iter},
            )
    except NotFiniteError:  # an iterate where the model is not finite: this stage has failed
        return None
    except ConvexMPCError:
        raise
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return None
    if not sol.success or not is_finite(sol.x):
        return None
    found = _steady_in_bounds(model, sol.x[nx:], sol.x[:nx], d, lo, hi)
    if found is None or tie is None:
        return found
    x, u = found
    f, A, B = step_and_jacobians(model, x, u)
    got = closest_steady_state(A, B, f - A @ x - B @ u + d, C, W, r, lo, hi, tie=tie)
    if got is not None:
        tied = _steady_in_bounds(model, got[1], got[0], d, lo, hi)
        if tied is not None and distance(tied[0]) <= distance(x) + 1e-12 * (1.0 + distance(x)):
            return tied
    return found


def _steady_in_bounds(
    model: Model, u: FloatArray, x0: FloatArray, d: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """The exact steady state of the input ``u`` (clipped into its bounds; Newton from ``x0``) if it is in the bounds to 1e-9."""
    nx = x0.size
    uc = np.clip(u, lo[nx:], hi[nx:])
    x = steady_state_of(model, uc, x0, d)
    if x is None:
        return None
    t = 1e-9 * (1.0 + np.abs(x))
    if (x < lo[:nx] - t).any() or (x > hi[:nx] + t).any():
        return None
    return np.clip(x, lo[:nx], hi[:nx]), uc
