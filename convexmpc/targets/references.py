r"""Steady states closest to *all* references, for more references than inputs.

A plant with fewer inputs than references (two pumps, four levels) cannot meet them all at
steady state; these targets are the best steady compromise: in the weighted least-squares
sense (:func:`least_squares_target`, :func:`affine_references_target`) or in the weighted mean
absolute error (:func:`l1_target`, :func:`affine_l1_target`).  Used by
:class:`convexmpc.OffsetFreeMPC` with ``target="references"`` and ``target="references-l1"``.
Each returns a steady state of the model within its bounds; where none exists, the nearly
steady least-squares point of :func:`~convexmpc.targets.setpoint.affine_setpoint_target`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.model.protocol import Model, step_and_jacobians
from convexmpc.targets.l1_lp import L1Memo, l1_box
from convexmpc.targets.setpoint import affine_setpoint_target, steady_target
from convexmpc.targets.steady import Controlled, box_of, closest_on_map, steady_state_map, steady_state_of, within_bounds

__all__ = ["affine_l1_target", "affine_references_target", "l1_target", "least_squares_target"]

FloatArray = NDArray[np.float64]


def affine_references_target(
    lin: Any, x_ref: ArrayLike, d: ArrayLike, weight: ArrayLike, bounds: Any
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Steady state of ``x+ = A x + B u + c + d`` closest to all of ``x_ref``, within the bounds.

    .. math::

        \min_{u} (x - x^r)^T W (x - x^r)
        \quad\text{s.t.}\; x = A x + B u + c + d,\; x_{\min} \le x \le x_{\max},\; u_{\min} \le u \le u_{\max}

    The steady states are ``x = M u + m`` with ``M = (I - A)^{-1} B`` and
    ``m = (I - A)^{-1} (c + d)``, so this is a small QP in ``u``
    (:func:`~convexmpc.targets.steady.closest_on_map`).

    Returns
    -------
    x_s, u_s, ok
        The target and whether it is the least-squares optimum (False: no steady state in
        the bounds, the nearly steady fallback).
    """
    A, B = np.asarray(lin.A), np.asarray(lin.B)
    xr = np.asarray(x_ref, dtype=np.float64)
    nx = xr.size
    mm = steady_state_map(A, B, np.asarray(lin.c) + np.asarray(d, dtype=np.float64))
    if mm is not None:
        M, m = mm
        lo, hi = box_of(bounds)
        u = closest_on_map(M, m, np.eye(nx), np.asarray(weight, dtype=np.float64), xr, lo, hi)
        if u is not None:
            return np.clip(M @ u + m, lo[:nx], hi[:nx]), u, True  # an active state bound met to rounding
    xs, us, _ = affine_setpoint_target(lin, Controlled.of(None, nx), xr, d, bounds)
    return xs, us, False


def least_squares_target(
    model: Model,
    x_ref: ArrayLike,
    d: ArrayLike,
    guess: tuple[FloatArray, FloatArray],
    weight: ArrayLike,
    *,
    iterations: int = 3,
    tol: float = 1e-10,
) -> tuple[FloatArray, FloatArray, bool]:
    r"""Steady state closest to *all* references: ``min (x - x_ref)^T W (x - x_ref)`` s.t. ``x = f(x, u) + d``.

    The best compromise at steady state in the weighted least-squares sense (``W`` the MPC's
    state weight ``Q``), inside the state and input bounds.

    Gauss-Newton on ``u``: at the current point the steady-state condition is linearised,
    ``x = M u + m`` with ``M = (I - A)^{-1} B``, the weighted problem in ``u`` is solved
    within the bounds (:func:`~convexmpc.targets.steady.closest_on_map`), and ``x`` is
    brought back to the exact steady state of ``u`` by Newton.  With exact Jacobians a fixed
    point satisfies the first-order conditions of the problem (LTV-MPC's ZOH predictor
    leaves out ``dE/dx f``, which moves its fixed point by ~1e-4 m³/h in ``u`` for a 2 mm
    disturbance); warm-started from the previous step's target one or two iterations
    suffice.  Where it fails (a singular system, a Newton solve that does not converge) or
    the state leaves its bounds, :func:`~convexmpc.targets.setpoint.steady_target` for all
    references is used instead, so the result is always a steady state of the model where
    one lies in the bounds.

    Returns
    -------
    x_s, u_s, ok
        The target and whether the iteration converged inside the bounds.
    """
    W = np.asarray(weight, dtype=np.float64)
    lo, hi = box_of(model)
    eye = np.eye(int(model.nx))
    return _steady_compromise(model, x_ref, d, guess, lambda M, m, xr: closest_on_map(M, m, eye, W, xr, lo, hi), iterations, tol)


def _steady_compromise(
    model: Model,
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
    until ``u`` and ``x`` stop moving (1e-9).  The fallback is
    :func:`~convexmpc.targets.setpoint.steady_target` for all references.
    """
    xr = np.asarray(x_ref, dtype=np.float64)
    dv = np.asarray(d, dtype=np.float64)
    x = np.array(guess[0], dtype=np.float64)
    u = np.array(guess[1], dtype=np.float64)
    affine = bool(getattr(model, "affine", False))
    ok = False
    steady = False  # (x, u) is an exact steady state (not just the guess)
    for _ in range(iterations):
        f, A, B = step_and_jacobians(model, x, u)
        mm = steady_state_map(A, B, f - A @ x - B @ u + dv)  # of the model linearised here
        if mm is None:
            break
        M, m = mm
        u_new = solve_u(M, m, xr)
        if u_new is None:
            break
        x_new = M @ u_new + m
        if affine:  # the linearisation is the model: exact in one iteration
            x, u, ok, steady = x_new, u_new, True, True
            break
        exact = steady_state_of(model, u_new, x_new, dv, tol=tol)  # x = f(x, u_new) + d
        if exact is None:
            break
        x_new = exact
        moved = max(np.abs(u_new - u).max(), np.abs(x_new - x).max())
        x, u, steady = x_new, u_new, True
        if moved < 1e-9:
            ok = True
            break
    if steady and within_bounds(model, x, u):
        return x, u, ok
    xs, us, _ = steady_target(model, Controlled.of(None, xr.size), xr, dv, guess)
    return xs, us, False


def l1_target(
    model: Model,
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
    states of the model linearised at the current point (:func:`~convexmpc.targets.l1_lp.l1_box`)
    and moves ``x`` to the exact steady state of the new ``u``; the optimum of the LP is, as
    a rule, a point where as many distances vanish as there are inputs, so near the
    solution the iteration is Newton's method on those equations.  Fallback and return
    values as :func:`least_squares_target`; ``memo`` as :func:`~convexmpc.targets.l1_lp.l1_box`.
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
    bounds, the fallback of :func:`affine_references_target` is returned instead (``ok``
    False).  ``memo`` as :func:`~convexmpc.targets.l1_lp.l1_box`.
    """
    A, B = np.asarray(lin.A), np.asarray(lin.B)
    w = np.asarray(weight, dtype=np.float64)
    if w.ndim == 2:
        w = np.diag(w).copy()
    xr = np.asarray(x_ref, dtype=np.float64)
    mm = steady_state_map(A, B, np.asarray(lin.c) + np.asarray(d, dtype=np.float64))
    if mm is not None:
        M, m = mm
        u = l1_box(M, m, xr, w, bounds, memo=memo)
        if u is not None:
            return M @ u + m, u, True
    xs, us, _ = affine_setpoint_target(lin, Controlled.of(None, xr.size), xr, d, bounds)
    return xs, us, False
