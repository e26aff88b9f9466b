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
from convexmpc.errors import ConfigurationError, NotFiniteError
from convexmpc.estimation.kalman import DisturbanceEKF, DisturbanceModel, EstimatorSettings
from convexmpc.model.derived import AffineStepModel
from convexmpc.model.linearization import AffineModel, steady_input
from convexmpc.model.protocol import Model, step_and_jacobians
from convexmpc.targets.affine import AffineTargets
from convexmpc.targets.l1_lp import L1Memo
from convexmpc.targets.references import affine_l1_target, affine_references_target, l1_target, least_squares_target
from convexmpc.targets.setpoint import LastEvaluation, affine_setpoint_target, steady_target
from convexmpc.targets.steady import Controlled
from convexmpc.validation import as_vector

__all__ = ["TARGETS", "OffsetFreeMPC"]

FloatArray = NDArray[np.float64]


#: target modes of :class:`OffsetFreeMPC`
TARGETS = ("setpoints", "references", "references-l1", "outputs")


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
        exactly as there are inputs.  ``"outputs"``: the controller computes the target of its
        own tracked outputs (``outputs=``, least squares in ``Q``; see
        :meth:`convexmpc.LMPC.step` without ``u_ref``) for the model with the disturbance; the
        default when the controller tracks outputs or fewer states are measured.
    controlled
        The controlled variables of ``"setpoints"``: state indices (``(0, 1)`` for the levels
        h1, h2 of the quadruple tank) or an ``(nc, nx)`` matrix ``C``; default every state.
    measured
        The measured outputs ``y = C_m x``: state indices or an ``(ny, nx)`` matrix; default
        every state.  With fewer measurements than states the disturbance is an output
        disturbance on the measured outputs (:class:`~convexmpc.estimation.kalman.DisturbanceModel`),
        the observability of the augmented model is checked (a :class:`ConfigurationError`
        otherwise), and the target is ``"outputs"``.
    disturbance
        The disturbance model (:class:`~convexmpc.estimation.kalman.DisturbanceModel`):
        ``"state"`` (the default with every state measured), ``"input"`` (the default with
        partial measurement, when there are no more inputs than measurements) or ``"output"``
        (the tracked outputs must then be combinations of the measured ones, ``C = T C_m``,
        whose references are shifted by ``T d``).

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
        target: str | None = None,
        controlled: ArrayLike | Sequence[int] | None = None,
        measured: ArrayLike | Sequence[int] | None = None,
        disturbance: str | None = None,
    ) -> None:
        if not hasattr(controller, "set_disturbance") or not hasattr(controller, "prediction_model"):
            raise ConfigurationError(
                f"controller: expected a convexmpc controller with set_disturbance, got {type(controller).__name__}"
            )
        self.controller = controller
        #: the controller's one-step predictor: the estimator and the target use it
        self.predictor: Model = controller.prediction_model()
        nx = int(self.predictor.nx)
        x_op, u_op = self._setup_point(controller)
        _, A_op, B_op = step_and_jacobians(self.predictor, x_op, u_op)
        self.disturbance_model = dm = DisturbanceModel.of(nx, measured, disturbance, np.asarray(B_op))
        tracks_outputs = not controller.problem.identity_outputs
        if target is None:
            target = "outputs" if tracks_outputs or dm.kind != "state" else "setpoints"
        if target not in TARGETS:
            raise ConfigurationError(f"target: expected one of {', '.join(map(repr, TARGETS))}, got {target!r}")
        if target != "outputs" and (tracks_outputs or dm.kind != "state"):
            raise ConfigurationError(
                f"target: {target!r} computes a full-state target from full-state references; with tracked outputs or "
                "partial measurement use target='outputs'"
            )
        self.target_mode = target
        #: the controlled variables of the set-point target
        self.controlled = Controlled.of(controlled, nx)
        pred = self.predictor
        self._affine = AffineTargets(pred, self.controlled) if isinstance(pred, AffineStepModel) else None
        self._shift = self._output_shift(controller.problem.C) if dm.kind == "output" else None
        dm.check_observable(np.asarray(A_op))
        self.estimator = DisturbanceEKF(self.predictor, estimator, dm)
        self._l1_weight = np.diag(controller.problem.Q).copy() if target == "references-l1" else np.zeros(0)
        self._l1_memo = L1Memo()  # warm start of the L1 target's linear programme
        self._newton_memo = LastEvaluation()  # the set-point target's last model evaluation
        self._target: tuple[FloatArray, FloatArray] | None = None
        self._target_ref: FloatArray | None = None
        self.target_exact = True

    def _output_shift(self, C: FloatArray) -> FloatArray:
        """``T`` with ``C = T C_m``: how an output disturbance on the measurements moves the tracked outputs."""
        Cm = self.disturbance_model.C_m
        T = C @ np.linalg.pinv(Cm)
        if not np.allclose(T @ Cm, C, atol=1e-9 * max(1.0, float(np.abs(C).max()))):
            raise ConfigurationError(
                "measured: the controller's tracked outputs must be measured (combinations of the measured outputs) "
                "for offset-free control with an output disturbance"
            )
        return np.asarray(T, dtype=np.float64)

    @staticmethod
    def _setup_point(controller: Any) -> tuple[FloatArray, FloatArray]:
        """A representative point for the observability check: the model's nominal state and its steady input."""
        pr = controller.problem
        mid = 0.5 * (np.where(np.isfinite(pr.x_min), pr.x_min, 0.0) + np.where(np.isfinite(pr.x_max), pr.x_max, 0.0))
        x0 = np.asarray(getattr(controller.model, "nominal_state", mid), dtype=np.float64)
        return x0, steady_input(controller.model, x0)

    @property
    def horizon(self) -> int:
        """The wrapped controller's horizon."""
        return int(self.controller.horizon)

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
        self._newton_memo.clear()
        self._target = None
        self._target_ref = None
        self.target_exact = True
        self._l1_memo = L1Memo()

    def step(
        self,
        y: ArrayLike,
        y_ref: ArrayLike | None = None,
        u_ref: ArrayLike | None = None,
        *,
        d: ArrayLike | None = None,
        x_ref: ArrayLike | None = None,
    ) -> Solution:
        """Estimate, compute the target, control, predict (see the class docstring).

        ``y`` is the measurement (NaN: a missing reading); ``y_ref`` (or ``x_ref``) the
        references (the states', or the controller's tracked outputs' for ``"outputs"``; a
        preview's last row sets the target); ``u_ref`` seeds the first target and LTV-MPC's
        first linearisation; ``d`` a measured disturbance, passed to the controller.
        """
        ref = x_ref if y_ref is None else y_ref
        if ref is None:
            raise ConfigurationError("y_ref: expected the references (or x_ref)")
        yv = as_vector("y", y, self.estimator.ny, finite=False)  # NaN: missing reading (checked by the estimator)
        self.estimator.correct(yv)
        dh = self.estimator.d_hat
        x_hat = self.estimator.x_hat
        dm = np.asarray(d, dtype=np.float64) if d is not None else None
        if self.target_mode == "outputs":
            return self._step_outputs(x_hat, dh, ref, u_ref, dm)
        nx = self.estimator.nx
        xr_in = np.asarray(ref, dtype=np.float64)
        xr = as_vector("x_ref", xr_in[-1] if xr_in.ndim == 2 else xr_in, nx)
        if xr_in.ndim == 2:
            as_vector("x_ref", xr_in[0], nx)  # every row finite and of the right size
            if not np.isfinite(xr_in).all():
                raise NotFiniteError("x_ref: expected finite values in the preview")
        ur = self._seed(u_ref, x_hat)
        # the affine model this step predicts with (LTV-MPC), computed once for target, QP and filter
        lin = self.controller.step_linearization(x_hat, ur)
        xs, us, exact = self._steady_target(xr, ur, dh, lin)
        self._target_ref = xr
        self._target = (xs, us)
        self.target_exact = exact
        self.controller.set_disturbance(dh)
        sol = self.controller.step(x_hat, xs, us, d=dm)
        self._predict(x_hat, sol.u, lin, dm)
        return sol

    def _seed(self, u_ref: ArrayLike | None, x_hat: FloatArray) -> FloatArray:
        """The input seeding the first target: ``u_ref`` (its first row), else the input that holds ``x_hat``."""
        pr = self.controller.problem
        if u_ref is None:
            return steady_input(self.controller.model, np.clip(x_hat, pr.x_min, pr.x_max))
        ur = np.asarray(u_ref, dtype=np.float64)
        return as_vector("u_ref", ur[0] if ur.ndim == 2 else ur, pr.nu)

    def _step_outputs(
        self, x_hat: FloatArray, dh: FloatArray, ref: ArrayLike, u_ref: ArrayLike | None, dm: FloatArray | None
    ) -> Solution:
        """The ``"outputs"`` target: the controller's own, for the model with the disturbance."""
        ctrl = self.controller
        yr = np.asarray(ref, dtype=np.float64)
        if self._shift is not None:  # output disturbance: the tracked outputs' references move by T d
            yr = yr - self._shift @ dh
            ctrl.set_disturbance(np.zeros(self.estimator.nx))
        else:  # the disturbance acts on the states (state or input model)
            ctrl.set_disturbance(self.disturbance_model.B_d @ dh)
        lin = ctrl.step_linearization(x_hat, u_ref)
        sol = ctrl.step(x_hat, yr, None, d=dm)
        self._target = None if sol.x_target is None else (sol.x_target, sol.u_target)
        self.target_exact = sol.target_exact
        self._predict(x_hat, sol.u, lin, dm)
        return sol

    def _predict(self, x_hat: FloatArray, u: FloatArray, lin: AffineModel | None, dm: FloatArray | None) -> None:
        """The estimator's time update with the model the QP predicted with (and the measured disturbance)."""
        if lin is not None:  # the model the QP predicted with (lin itself from the second step on)
            used = self.controller.linear_model
            f = used.predict(x_hat, u)
            if dm is not None:
                f = f + (dm if dm.ndim == 1 else dm[0])
            self.estimator.predict_linear(f, used.A)
        else:
            # the controller's evaluation at (x_hat, u) where its step ended there (the SQP's last linearisation);
            # optional for a duck-typed controller
            handed = getattr(self.controller, "evaluated_at", None)
            done = handed(x_hat, u) if handed is not None else None
            if dm is None:
                self.estimator.predict(u, done)
                return
            f, A = done if done is not None else step_and_jacobians(self.predictor, x_hat, u)[:2]
            self.estimator.predict_linear(f + (dm if dm.ndim == 1 else dm[0]), A)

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
        return steady_target(pred, self.controlled, r, d, guess, memo=self._newton_memo)
