r"""Offset-free MPC: disturbance estimation, steady-state target calculation, tracking.

:class:`OffsetFreeMPC` wraps any controller of this package.  Every step:

1. the estimator (:class:`~convexmpc.estimation.kalman.DisturbanceEKF`) corrects ``(x, d)`` with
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
once, :meth:`LTVMPC.step_linearization`, and shared by target, QP and filter), the RK4 model of
NLMPC, the network of NN-MPC.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.solution import Solution
from convexmpc.errors import ConfigurationError
from convexmpc.estimation.kalman import DisturbanceEKF, EstimatorSettings
from convexmpc.model.derived import AffineStepModel
from convexmpc.model.linearization import AffineModel
from convexmpc.model.protocol import Model
from convexmpc.targets.affine import AffineTargets
from convexmpc.targets.l1_lp import L1Memo
from convexmpc.targets.references import affine_l1_target, affine_references_target, l1_target, least_squares_target
from convexmpc.targets.setpoint import affine_setpoint_target, steady_target
from convexmpc.targets.steady import Controlled
from convexmpc.validation import as_vector

__all__ = ["TARGETS", "OffsetFreeMPC"]

FloatArray = NDArray[np.float64]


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
        ``"setpoints"`` (default): the steady state whose controlled variables ``C x`` are
        exactly at ``C x_ref`` (offset free on them; the other states go where the plant
        puts them), or, where that steady state leaves the bounds or there are not as many
        controlled variables as inputs, the closest one in the bounds (least squares in
        ``C x``).  ``"references"``: the steady state closest to all
        of ``x_ref`` in the ``Q``-weighted least-squares sense
        (:func:`convexmpc.targets.references.least_squares_target`), the best compromise
        when there are more references than inputs.  ``"references-l1"``: the steady
        state with the least mean absolute distance to all of ``x_ref``, weighted by the
        diagonal of ``Q`` (:func:`convexmpc.targets.references.l1_target`): the optimum of
        the paper's 4-tank steady-state metric, which usually meets as many references
        exactly as there are inputs.
    controlled
        The controlled variables of ``"setpoints"``: state indices (``(0, 1)`` for the levels
        h1, h2 of the quadruple tank) or an ``(nc, nx)`` matrix ``C``; default every state.

    Notes
    -----
    ``step(y, x_ref, u_ref)`` takes the *measurement* ``y``, in which NaN marks a missing
    reading (a sensor dropout: the estimator then predicts that level instead of
    correcting it, see :meth:`DisturbanceEKF.correct`); ``C x_ref`` are the set-points,
    and the rest of ``x_ref`` counts for the ``"references"`` modes only;
    ``u_ref`` (and ``x_ref`` for the set-point mode) seed the first target of a nonlinear
    model, and LTV-MPC's first linearisation.  The
    returned :class:`~convexmpc.Solution` is the wrapped controller's; :attr:`target`,
    :attr:`x_hat`, :attr:`d_hat` expose the rest.
    """

    #: :func:`convexmpc.simulate` passes missing readings (NaN) through instead of holding the last one
    handles_missing_measurements = True

    def __init__(
        self,
        controller: Any,
        estimator: EstimatorSettings | None = None,
        *,
        target: str = "setpoints",
        controlled: ArrayLike | Sequence[int] | None = None,
    ) -> None:
        if target not in TARGETS:
            raise ConfigurationError(f"target: expected one of {', '.join(map(repr, TARGETS))}, got {target!r}")
        self.target_mode = target
        if not hasattr(controller, "set_disturbance"):
            raise ConfigurationError(
                f"controller: expected a convexmpc controller with set_disturbance, got {type(controller).__name__}"
            )
        self.controller = controller
        #: the controller's one-step predictor: the estimator and the target use it
        self.predictor: Model = controller.prediction_model()
        #: the controlled variables of the set-point target
        self.controlled = Controlled.of(controlled, int(self.predictor.nx))
        pred = self.predictor
        self._affine = AffineTargets(pred, self.controlled) if isinstance(pred, AffineStepModel) else None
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
        # the affine model this step predicts with (LTV-MPC), computed once for target, QP and filter
        lin = self.controller.step_linearization(x_hat, ur)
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
        unchanged (all of ``x_ref`` for the ``"references"`` modes, the set-points ``C x_ref``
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
            return affine_setpoint_target(lin, self.controlled, self.controlled.matrix @ xr, d, pred)
        affine = self._affine
        if affine is not None:
            if mode == "references":
                return affine.references_target(xr, d, Q)
            if mode == "references-l1":
                return affine.l1_target(xr, d, w, self._l1_memo)
            return affine.target(self.controlled.matrix @ xr, d)
        if mode != "setpoints":
            same = self._target_ref is not None and np.array_equal(self._target_ref, xr)
            guess = self._target if self._target is not None and same else (xr, ur)
            if mode == "references-l1":
                return l1_target(pred, xr, d, guess, w, memo=self._l1_memo)
            return least_squares_target(pred, xr, d, guess, Q)
        C = self.controlled.matrix
        r = C @ xr
        guess = self._target if self._target is not None and np.array_equal(C @ self._target[0], r) else (xr, ur)
        return steady_target(pred, self.controlled, r, d, guess)
