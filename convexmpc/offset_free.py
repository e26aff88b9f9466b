r"""Offset-free MPC: disturbance estimation, steady-state target calculation, tracking.

:class:`OffsetFreeMPC` wraps any controller of this package.  Every step:

1. the estimator (:class:`~convexmpc.estimation.DisturbanceEKF`) corrects ``(x, d)`` with
   the measurement;
2. a steady state ``(x_s, u_s)`` of the model with the disturbance,
   :math:`x_s = f(x_s, u_s) + d`, inside the bounds, is the target: with ``x_s[0:2]`` at the
   set-points ``x_ref[0:2]`` (``target="setpoints"``), or the closest to all of ``x_ref``
   in least squares (``"references"``) or in mean absolute error (``"references-l1"``);
3. the controller predicts with ``f + d`` (``controller.set_disturbance``) and tracks the
   target from the estimated state;
4. the estimator predicts with the applied input.

``f`` is the controller's own one-step predictor, so the estimate, the target and the
prediction agree and the closed loop has no steady-state offset whenever the target is
reachable: the affine model of LMPC, the linearisation of the step for LTV-MPC (computed
once, :meth:`LTVMPC.linearization`, and shared by target, QP and filter), the RK4 model of
NLMPC, the network of NN-MPC.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.estimation import DisturbanceEKF, EstimatorSettings
from convexmpc.l1_lp import L1Memo, l1_box, vertex_geometry
from convexmpc.lmpc import LMPC
from convexmpc.ltvmpc import LTVMPC
from convexmpc.reference_targets import affine_l1_target, affine_references_target, l1_target, least_squares_target
from convexmpc.solution import Solution
from convexmpc.targets import affine_setpoint_target, steady_target, within_bounds
from convexmpc.validation import as_vector
from plants.linearization import AffineModel, linearize_zoh

__all__ = ["TARGETS", "AffinePredictor", "OffsetFreeMPC", "ZOHPredictor", "predictor_of", "steady_target"]

FloatArray = NDArray[np.float64]


class _Bounds:
    """Bounds forwarded from the model a predictor stands for."""

    def __init__(self, model: Any) -> None:
        self.nx, self.nu, self.dt = int(model.nx), int(model.nu), float(model.dt)
        self.x_min, self.x_max = np.asarray(model.x_min), np.asarray(model.x_max)
        self.u_min, self.u_max = np.asarray(model.u_min), np.asarray(model.u_max)
        #: bounds of ``z = (x, u)`` (read by the target functions of :mod:`convexmpc.targets`)
        self.z_min = np.concatenate([self.x_min, self.u_min])
        self.z_max = np.concatenate([self.x_max, self.u_max])


class AffinePredictor(_Bounds):
    """The affine model ``x+ = A x + B u + c`` of LMPC as a model (step, Jacobians).

    Its steady-state targets have a closed form (:meth:`target`), and its Jacobians are
    constant, so the disturbance filter on it has a constant gain
    (:class:`~convexmpc.estimation.DisturbanceEKF` uses the steady-state Kalman filter).
    """

    #: the Jacobians do not depend on the point (read by DisturbanceEKF)
    affine = True

    def __init__(self, lin: AffineModel, bounds_of: Any) -> None:
        super().__init__(bounds_of)
        self.lin = lin
        nx = self.nx
        # x_s = A x_s + B u_s + c + d with x_s[:2] = r:  (A - I)[:, 2:] x_s[2:] + B u_s = -(c + d) - (A - I)[:, :2] r
        J = np.hstack([(lin.A - np.eye(nx))[:, 2:], lin.B])
        self._Jinv = np.linalg.inv(J) if J.shape[0] == J.shape[1] and np.linalg.cond(J) < 1e12 else None
        try:
            Minv = np.linalg.inv(np.eye(nx) - lin.A)
            self._M: FloatArray | None = np.asarray(Minv @ lin.B, dtype=np.float64)  # steady states x = M u + m
            self._Minv, self._m0 = Minv, Minv @ lin.c
        except np.linalg.LinAlgError:
            self._M = None
        self._gain_W: FloatArray | None = None
        self._gain_of: object = None
        self._gain: FloatArray | None = None

    def references_target(self, x_ref: FloatArray, d: FloatArray, W: FloatArray) -> tuple[FloatArray, FloatArray, bool]:
        """The steady state closest to ``x_ref`` (``W``-weighted least squares) inside the bounds.

        As :func:`~convexmpc.reference_targets.affine_references_target`, faster:
        ``x = M u + m`` with ``M = (I - A)^{-1} B``, ``m = (I - A)^{-1} (c + d)``; the
        unconstrained optimum ``u = (M^T W M)^{-1} M^T W (x_ref - m)`` with ``M`` and the
        gain cached (per ``W``), and the general function when that leaves the bounds.
        """
        M = self._M
        if M is not None:
            same = W is self._gain_of and not W.flags.writeable  # the controller's read-only Q, as every step
            if not same and (self._gain_W is None or not np.array_equal(self._gain_W, W)):
                H = M.T @ W @ M
                # Q too weak in the directions the inputs move: no unique optimum, no closed form
                self._gain = None if np.linalg.cond(H) > 1e12 else np.asarray(np.linalg.solve(H, M.T @ W), dtype=np.float64)
                self._gain_W = np.array(W)
            self._gain_of = W
            if self._gain is not None:
                m = self._m0 + self._Minv @ d
                u = self._gain @ (x_ref - m)
                x = M @ u + m
                z = np.concatenate([x, u])
                if (z >= self.z_min).all() and (z <= self.z_max).all():
                    return x, u, True
        return affine_references_target(self.lin, x_ref, d, W, self)

    def l1_target(
        self, x_ref: FloatArray, d: FloatArray, w: FloatArray, memo: L1Memo | None = None
    ) -> tuple[FloatArray, FloatArray, bool]:
        """The steady state with the least ``w``-weighted absolute distance to ``x_ref``.

        As :func:`~convexmpc.reference_targets.affine_l1_target`, with ``M`` cached: one
        linear programme over the steady states ``x = M u + m``.
        """
        if self._M is not None:
            m = self._m0 + self._Minv @ d
            memo = memo if memo is not None else L1Memo()
            if memo.fixed_M is not self._M and self._M.shape[1] == 2:  # the enumeration's geometry (two inputs)
                memo.fixed_M, memo.geometry = self._M, vertex_geometry(self._M)
            u = l1_box(self._M, m, x_ref, w, self, memo=memo)
            if u is not None:
                return self._M @ u + m, u, True
        return affine_l1_target(self.lin, x_ref, d, w, self)

    def target(
        self, setpoints: FloatArray, d: FloatArray, guess: tuple[FloatArray, FloatArray] | None = None
    ) -> tuple[FloatArray, FloatArray, bool]:
        """The steady state with ``x_s[:2] = setpoints`` inside the bounds (:func:`~convexmpc.targets.affine_setpoint_target`).

        One matrix-vector product with the cached inverse; the bounded least-squares
        target when the exact one leaves the bounds (``exact`` False).
        """
        return affine_setpoint_target(self.lin, setpoints, d, self, inverse=self._Jinv)

    def step(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        return np.asarray(x) @ self.lin.A.T + np.asarray(u) @ self.lin.B.T + self.lin.c

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        return self.lin.A, self.lin.B


class ZOHPredictor(_Bounds):
    """LTV-MPC's one-step predictor: the exact ZOH of the linearisation at the point itself.

    ``step(x, u) = x + E(x, u) f(x, u)`` with ``E = int_0^dt e^{A_c s} ds``; its Jacobians are
    those of the ZOH model at ``(x, u)`` (``A_d, B_d``), as LTV-MPC uses them.
    """

    #: move of the target (m) after which :meth:`target` re-evaluates ``E``
    E_REFRESH = 1e-5

    def __init__(self, model: Any) -> None:
        super().__init__(model)
        self.model = model
        self._E: FloatArray | None = None
        self._E_at = np.full(self.nx + self.nu, np.nan)

    def _E_matrix(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """``E = int_0^dt e^{A_c s} ds`` at ``(x, u)`` (one matrix exponential)."""
        _, ac, _ = self.model.derivatives_and_jacobians(x, u)
        nx = self.nx
        m = np.zeros((2 * nx, 2 * nx))
        m[:nx, :nx] = ac
        m[:nx, nx:] = np.eye(nx)
        return np.asarray(scipy.linalg.expm(m * self.dt)[:nx, nx:])

    def target(
        self, setpoints: FloatArray, d: FloatArray, guess: tuple[FloatArray, FloatArray], *, tol: float = 1e-13
    ) -> tuple[FloatArray, FloatArray] | None:
        """Steady state ``E(x, u) f(x, u) + d = 0`` with ``x[:2] = setpoints``; None if Newton fails.

        ``step(x, u) = x + E f`` is at rest with the disturbance ``d`` where
        ``f(x, u) = -E^{-1} d``: Newton on the continuous dynamics ``f`` (analytic
        Jacobians, no matrix exponential) with ``E`` held at a nearby point; ``E`` is
        re-evaluated only when the target has moved by more than :attr:`E_REFRESH` from
        where it was computed, which leaves an error of order ``E_REFRESH |dE/dx| |f|``
        (about 3e-10 m for a disturbance of 2e-4 m per step).
        """
        nx = self.nx
        x = np.array(guess[0], dtype=np.float64)
        u = np.array(guess[1], dtype=np.float64)
        x[:2] = setpoints
        for _ in range(12):  # E refreshes: a fixed-point iteration, contracting fast
            if self._E is None or np.abs(np.concatenate([x, u]) - self._E_at).max() > self.E_REFRESH:
                self._E = self._E_matrix(x, u)
                self._E_at = np.concatenate([x, u])
            g = -np.linalg.solve(self._E, d)
            for _ in range(20):
                f, ac, bc = self.model.derivatives_and_jacobians(x, u)
                res = f - g
                if np.abs(res).max() < tol * max(1.0, np.abs(g).max()):
                    break
                try:
                    step = np.linalg.solve(np.hstack([ac[:, 2:], bc]), -res)
                except np.linalg.LinAlgError:
                    return None
                x[2:] += step[: nx - 2]
                u += step[nx - 2 :]
                if not (np.isfinite(x).all() and np.isfinite(u).all()):
                    return None
                if np.abs(step).max() < 1e-12:
                    break
            else:
                return None
            if np.abs(np.concatenate([x, u]) - self._E_at).max() <= self.E_REFRESH:
                return x, u
        return None

    def step_and_jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        lin = linearize_zoh(self.model, np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64))
        return lin.predict(lin.x_lin, lin.u_lin), lin.A, lin.B

    def step(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        return self.step_and_jacobians(x, u)[0]

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        _, a, b = self.step_and_jacobians(x, u)
        return a, b


def predictor_of(controller: Any) -> Any:
    """The one-step predictor a controller uses (see the module docstring)."""
    if isinstance(controller, LMPC):
        return AffinePredictor(controller.linear_model, controller.model)
    if isinstance(controller, LTVMPC) and controller.discretization == "zoh":
        return ZOHPredictor(controller.model)
    return controller.model


#: target modes of :class:`OffsetFreeMPC`
TARGETS = ("setpoints", "references", "references-l1")


class OffsetFreeMPC:
    """Offset-free wrapper: estimator, target calculation and the wrapped controller.

    Parameters
    ----------
    controller
        An :class:`~convexmpc.LMPC`, :class:`~convexmpc.LTVMPC`, :class:`~convexmpc.NLMPC`
        or :class:`~convexmpc.NNMPC` (anything with ``set_disturbance``).
    estimator
        Noise covariances of the disturbance EKF.
    target
        ``"setpoints"`` (default): the steady state with ``h1, h2`` exactly at
        ``x_ref[0:2]`` (offset free on the two levels two pumps can set; the other levels
        go where the plant puts them).  ``"references"``: the steady state closest to all
        of ``x_ref`` in the ``Q``-weighted least-squares sense
        (:func:`convexmpc.reference_targets.least_squares_target`), the best compromise
        when there are more references than inputs.  ``"references-l1"``: the steady
        state with the least mean absolute distance to all of ``x_ref``, weighted by the
        diagonal of ``Q`` (:func:`convexmpc.reference_targets.l1_target`): the optimum of
        the paper's 4-tank steady-state metric, which usually meets as many references
        exactly as there are inputs.

    Notes
    -----
    ``step(y, x_ref, u_ref)`` takes the *measurement* ``y``, in which NaN marks a missing
    reading (a sensor dropout: the estimator then predicts that level instead of
    correcting it, see :meth:`DisturbanceEKF.correct`); ``x_ref[0:2]`` are the
    set-points, and the rest of ``x_ref`` counts for the ``"references"`` modes only;
    ``u_ref`` (and ``x_ref`` for the set-point mode) seed the first target of a nonlinear
    model, and LTV-MPC's first linearisation.  The
    returned :class:`~convexmpc.Solution` is the wrapped controller's; :attr:`target`,
    :attr:`x_hat`, :attr:`d_hat` expose the rest.
    """

    #: :func:`convexmpc.simulate` passes missing readings (NaN) through instead of holding the last one
    handles_missing_measurements = True

    def __init__(self, controller: Any, estimator: EstimatorSettings | None = None, *, target: str = "setpoints") -> None:
        if target not in TARGETS:
            raise ConfigurationError(f"target: expected one of {', '.join(map(repr, TARGETS))}, got {target!r}")
        self.target_mode = target
        if not hasattr(controller, "set_disturbance"):
            raise ConfigurationError(
                f"controller: expected a convexmpc controller with set_disturbance, got {type(controller).__name__}"
            )
        self.controller = controller
        self.predictor = predictor_of(controller)
        self._linearized = isinstance(controller, LTVMPC) and controller.relinearize == "state"
        self.estimator = DisturbanceEKF(self.predictor, estimator)
        self._l1_weight = np.diag(controller.problem.Q).copy() if target == "references-l1" else np.zeros(0)
        self._l1_memo = L1Memo()  # warm start of the L1 target's linear programme
        self._target: tuple[FloatArray, FloatArray] | None = None
        self._target_ref: FloatArray | None = None
        self.target_exact = True

    @property
    def target(self) -> tuple[FloatArray, FloatArray] | None:
        """The last steady-state target ``(x_s, u_s)``."""
        return self._target

    @property
    def x_hat(self) -> FloatArray:
        """Estimated state."""
        return self.estimator.x_hat

    @property
    def d_hat(self) -> FloatArray:
        """Estimated disturbance."""
        return self.estimator.d_hat

    def reset(self) -> None:
        """Reset the controller and the estimator."""
        self.controller.reset()
        self.controller.set_disturbance(np.zeros(self.estimator.nx))
        self.estimator.reset()
        self._target = None
        self._target_ref = None
        self.target_exact = True
        self._l1_memo = L1Memo()

    def step(self, y: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike) -> Solution:
        """Estimate, compute the target, control, predict (see the class docstring)."""
        nx = self.estimator.nx
        yv = as_vector("y", y, nx, finite=False)  # NaN: missing reading (checked by the estimator)
        xr = as_vector("x_ref", x_ref, nx)
        ur = as_vector("u_ref", u_ref, int(self.predictor.nu))
        self.estimator.correct(yv)
        d = self.estimator.d_hat
        x_hat = self.estimator.x_hat
        # LTV-MPC: the affine model this step predicts with, computed once for target, QP and filter
        lin = self.controller.linearization(x_hat, ur) if self._linearized else None
        xs, us, exact = self._steady_target(xr, ur, d, lin)
        self._target_ref = xr
        self._target = (xs, us)
        self.target_exact = exact
        self.controller.set_disturbance(d)
        sol = self.controller.step(x_hat, xs, us)
        if lin is not None:  # the model the QP predicted with (lin itself from the second step on)
            used = self.controller.linear_model
            self.estimator.predict_linear(used.predict(x_hat, sol.u), used.A)
        else:
            self.estimator.predict(sol.u)
        return sol

    def _steady_target(
        self, xr: FloatArray, ur: FloatArray, d: FloatArray, lin: AffineModel | None
    ) -> tuple[FloatArray, FloatArray, bool]:
        """Target of this step: the steady state of the affine model where there is one, else the general method.

        ``lin``: LTV-MPC's model of this step (its steady state is the ZOH model's once the
        loop is at rest there, which is all offset-freeness needs).  Nonlinear models are
        warm-started from the previous target while the references it answers are
        unchanged (all of ``x_ref`` for ``"references"``, the set-points ``x_ref[0:2]``
        otherwise).
        """
        pred = self.predictor
        mode = self.target_mode
        Q = self.controller.problem.Q
        w = self._l1_weight
        if lin is not None:
            if mode == "references":
                return affine_references_target(lin, xr, d, Q, pred)
            if mode == "references-l1":
                return affine_l1_target(lin, xr, d, w, pred, memo=self._l1_memo)
            return affine_setpoint_target(lin, xr[:2], d, pred)
        if isinstance(pred, AffinePredictor):
            if mode == "references":
                return pred.references_target(xr, d, Q)
            if mode == "references-l1":
                return pred.l1_target(xr, d, w, self._l1_memo)
            return pred.target(xr[:2], d)
        if mode != "setpoints":
            same = self._target_ref is not None and np.array_equal(self._target_ref, xr)
            guess = self._target if self._target is not None and same else (xr, ur)
            if mode == "references-l1":
                return l1_target(pred, xr, d, guess, w, memo=self._l1_memo)
            return least_squares_target(pred, xr, d, guess, Q)
        guess = self._target if self._target is not None and np.array_equal(self._target[0][:2], xr[:2]) else (xr, ur)
        if isinstance(pred, ZOHPredictor):  # LTV-MPC relinearised along its plan: Newton on f with E held
            closed = pred.target(xr[:2], d, guess)
            if closed is not None and within_bounds(pred, *closed):
                return closed[0], closed[1], True
        return steady_target(pred, xr[:2], d, guess)
