"""The SQP controller (the method is in :mod:`convexmpc.control.sqp`) and NLMPC."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from typing_extensions import Unpack

from convexmpc.control.controller import MPCController, Target, _clip, _tie_needed
from convexmpc.control.options import ControllerConfig, MPCOptions
from convexmpc.control.problem import CostEvaluation
from convexmpc.control.solution import Lazy, Solution, SolveStatus
from convexmpc.control.sparse_qp import Multipliers
from convexmpc.control.sqp import HessianChoice, Iterate, SQPSettings, solve_sqp
from convexmpc.errors import ConfigurationError, ConvergenceWarning, warn_caller
from convexmpc.model.linearization import AffineModel
from convexmpc.model.protocol import Model, step_and_jacobians
from convexmpc.model.second_order import stack_hessians, weighted_hessians
from convexmpc.targets.setpoint import steady_target
from convexmpc.targets.steady import Controlled

__all__ = ["NLMPC", "SQPController"]

FloatArray = NDArray[np.float64]


def _step_linearization(model: Model, x: FloatArray, u: FloatArray) -> AffineModel:
    """The Taylor model of ``model.step`` at ``(x, u)`` (one fused evaluation where the model offers it)."""
    xn, A, B = step_and_jacobians(model, x, u)
    return AffineModel(A=A, B=B, c=xn - A @ x - B @ u, x_lin=x.copy(), u_lin=u.copy(), dt=float(model.dt))


class SQPController(MPCController):
    """Nonlinear MPC by SQP on the sparse QP (model-agnostic).

    Parameters
    ----------
    model
        Any :class:`convexmpc.model.Model`; ``step`` and ``jacobians`` are used, and
        ``weighted_hessians`` with the exact Hessian where the model has it (else finite
        differences of its Jacobians).
    horizon
        Prediction horizon N (paper: 5).
    sqp
        Iteration settings (:class:`~convexmpc.control.sqp.SQPSettings`; ``SQPSettings.rti()``
        for one iteration per control step).  ``sqp.hessian=None`` takes the class's
        :attr:`default_hessian`.
    **options
        As :class:`~convexmpc.LMPC` (:class:`~convexmpc.control.options.MPCOptions`).  The
        default terminal weight is recomputed every control step: ``P - A^T P A = Q`` with
        ``A = d step/dx`` at the measured state and the first input of the initial guess
        (the previous plan shifted), as the paper does for NLMPC; where that ``A`` is not
        Schur stable the previous weight is kept (at setup: the Riccati solution).  The
        warm start applies to the first QP of a step; later QPs of the same step start from
        the previous QP's solution.  With soft state bounds the slacks are iterated with
        the states and inputs and their penalty is part of the merit function.

        A step that stops unconverged (``MAX_ITER``, ``MAX_TIME``) applies the best iterate
        and issues a :class:`~convexmpc.ConvergenceWarning` the first time after
        construction or :meth:`reset`.
    """

    #: The QP Hessian when ``sqp.hessian`` is None.
    default_hessian: HessianChoice = "gauss-newton"

    def __init__(self, model: Model, horizon: int = 5, *, sqp: SQPSettings | None = None, **options: Unpack[MPCOptions]) -> None:
        config = ControllerConfig.build(model, horizon, options, time_varying=True)
        if sqp is not None and not isinstance(sqp, SQPSettings):
            raise ConfigurationError(f"sqp: expected an SQPSettings instance or None, got {type(sqp).__name__}")
        given = sqp or SQPSettings()
        self.sqp_settings = given if given.hessian is not None else replace(given, hessian=self.default_hessian)
        exact = self.sqp_settings.hessian == "exact"
        spec = {"horizon": horizon, "sqp": sqp, **options}
        given_point = self.setup_state(model, config)
        #: the QP is set up again at the first measured state (no x_setup, no nominal_state)
        self._setup_pending = given_point is None
        if given_point is None:  # a placeholder QP until the first state is measured
            nx, nu = config.problem.nx, config.problem.nu
            P0 = np.eye(nx) if config.P is None else config.P
            setup = (np.eye(nx), np.zeros((nx, nu)), np.zeros(nx), P0)
        else:
            setup = self.setup_at(model, config, lambda x, u: _step_linearization(model, x, u), given_point)
        super().__init__(model, config, setup, spec, curvature=exact)
        self._exact = exact
        self._y_dyn: FloatArray | None = None  # dynamics multipliers of the last plan (solver scaling)
        self._warned = False
        pr = self.problem
        width = np.where(np.isfinite(pr.x_max - pr.x_min), pr.x_max - pr.x_min, 1.0)
        self._fd_scale = (np.maximum(width, 1e-12), np.maximum(pr.u_max - pr.u_min, 1e-12))
        self._P_fixed = config.P
        self._controlled = Controlled.of(self.problem.C, self.problem.nx, "outputs")
        #: (x_0, u_0, f(x_0, u_0), A_0) of the step's last linearisation (see evaluated_at)
        self._first_stage: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None

    def evaluated_at(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """The model's step and state Jacobian at ``(x, u)`` from the last step's last linearisation, if there.

        The SQP ends by linearising at its solution, so after a converged step the first
        stage of that linearisation is ``(f(x, u_0), A_0)`` at the measured state and the
        first input (unless the returned input was clipped).  It comes from the batched
        evaluation of the whole plan, which for some models rounds differently from an
        evaluation of the single point (by a few units in the last place).  None where
        :meth:`prediction_model` is not the model the SQP linearises.  As
        :meth:`convexmpc.control.controller.MPCController.evaluated_at`.
        """
        first = self._first_stage
        if first is None or x.tobytes() != first[0].tobytes() or u.tobytes() != first[1].tobytes():
            return None
        return first[2], first[3]

    def multipliers(self) -> Multipliers | None:
        """Multipliers of the last accepted QP (None before the first step or after a fallback)."""
        if self._last is None:
            return None
        return self.qp.multipliers(self._last.y)

    def step(
        self,
        x: ArrayLike,
        y_ref: ArrayLike | None = None,
        u_ref: ArrayLike | None = None,
        *,
        d: ArrayLike | None = None,
        x_ref: ArrayLike | None = None,
    ) -> Solution:
        """Solve the nonlinear MPC problem from the measured state ``x`` (see :mod:`convexmpc.control.sqp`).

        Parameters and result as :meth:`convexmpc.LMPC.step`; ``Solution.sqp_iterations``
        counts the QPs solved, ``Solution.iterations`` their OSQP iterations.
        """
        xv = self._read_step(x, y_ref, u_ref, d, x_ref)
        if self._setup_pending:
            self._setup_again(xv)
        pr = self.problem
        model = self.model
        qp = self.qp
        refs = self._references(xv)
        dist = qp.disturbance if qp._d_preview is None else qp.disturbance + qp._d_preview
        qp.set_state(xv)
        self._start_qp()
        self._first_stage = None
        last: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = []  # the last linearisation's first stage

        def linearize(X: FloatArray, U: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
            f, A, B = step_and_jacobians(model, X, U)
            last[:] = [(X[0], U[0], f[0].copy(), A[0].copy())]  # copied: a model may reuse its output arrays
            return f + dist, A, B  # the prediction model is f + d (d is zero unless offset-free or measured)

        def predict(X: FloatArray, U: FloatArray) -> FloatArray:
            return np.asarray(model.step(X, U)) + dist

        def cost(X: FloatArray, U: FloatArray, S: FloatArray) -> CostEvaluation:
            return pr.cost(X, U, refs, qp.terminal_weight, S)

        def terminal(A0: FloatArray) -> None:
            qp.set_terminal(self._P_fixed if self._P_fixed is not None else self._lyapunov_or_keep(A0))

        def hessian(X: FloatArray, U: FloatArray, Y: FloatArray) -> FloatArray:
            return stack_hessians(weighted_hessians(model, X, U, Y, scale=self._fd_scale))

        guess = self._initial_guess(xv, refs.u)
        y0 = None
        if self._exact and self._y_dyn is not None:
            y0 = np.concatenate([self._y_dyn[1:], self._y_dyn[-1:]], axis=0)  # shifted with the plan
        out = solve_sqp(
            qp,
            linearize,
            predict,
            cost,
            guess,
            self.sqp_settings,
            d=dist,
            first_linearization=terminal,
            hessian=hessian if self._exact else None,
            multipliers=y0,
        )
        if out.status is SolveStatus.FALLBACK:  # the first QP failed: the documented fallback of every controller
            sol = self._finish(out.last_qp, xv, refs)
            self._u_prev = sol.u
            self._y_dyn = None
            return sol
        if out.status.unconverged and not self._warned:
            self._warned = True
            warn_caller(  # attributed to the user's call (NNMPC and OffsetFreeMPC step through this one)
                ConvergenceWarning(
                    f"{type(self).__name__}: the SQP stopped unconverged ({out.status.value}, {out.qps} QPs); the best "
                    "iterate is applied (further unconverged steps are counted in the status, not warned)"
                )
            )
        self._y_dyn = out.multipliers
        self._last = out.accepted_qp
        U = _clip(out.point.U, pr.u_min, pr.u_max)
        X = out.point.X
        if last and self.prediction_model() is model:
            self._first_stage = last[0]
        self._last_X, self._last_U = X, U
        S = np.maximum(out.point.S, 0.0)
        P = qp.terminal_weight  # replaced, not written into, by the next step's set_terminal
        # the plan's cost and largest slack are computed when read (a closed loop needs only u)
        sol = self._solution(
            X,
            U,
            out.status,
            out.iterations,
            out.solve_time,
            out.last_qp.description,
            Lazy(lambda: pr.cost(X, U, refs, P, S).value),
            out.qps,
            Lazy(lambda: pr.max_violation(X, U)),
            lazy=True,
        )
        self._u_prev = sol.u
        return sol

    def _setup_again(self, x: FloatArray) -> None:
        """Set the QP up at the measured state ``x`` (the disturbance and the references carried over)."""
        model = self.model
        A, B, c, P = self.setup_at(
            model, self.config, lambda xx, u: _step_linearization(model, xx, u), (x, "the first measured state")
        )
        old = self.qp
        qp = self._new_qp(A, B, c, P, curvature=self._exact, at=(x, "the first measured state"))
        qp.set_disturbance(old.disturbance, old._d_preview)
        self.qp = qp
        self._refs = None
        self._ref_key = None
        self._tie_needed = _tie_needed(A, B, self.problem.C)
        self._setup_pending = False

    def reset(self, u_prev: ArrayLike | None = None) -> None:
        """As :meth:`convexmpc.LMPC.reset`; the multipliers are forgotten and the convergence warning re-armed."""
        super().reset(u_prev)
        self._y_dyn = None
        self._warned = False
        self._first_stage = None

    def _steady_target(self, y_ref: FloatArray, d: FloatArray, x: FloatArray, u_seed: FloatArray) -> Target:
        """The model's steady state with ``C x_s = y_ref``, else the closest in the bounds (least squares in ``Q``).

        Warm-started from the previous target (else from the measured state and ``u_seed``).
        """
        pr = self.problem
        prev = self._target
        guess = (prev[0], prev[1]) if prev is not None else (np.clip(x, pr.x_min, pr.x_max), u_seed)
        return steady_target(self.model, self._controlled, y_ref, d, guess, weight=pr.Q, tie=(u_seed, pr.R))

    def _initial_guess(self, x: FloatArray, u_ref: FloatArray) -> Iterate:
        """The previous plan shifted one step (multiple shooting), else ``x`` held and the reference input."""
        pr = self.problem
        N = self.horizon
        if self._last_X is not None and self._last_U is not None:
            Xg = np.concatenate([self._last_X[1:], self._last_X[-1:]], axis=0)
            Ug = np.concatenate([self._last_U[1:], self._last_U[-1:]], axis=0)
        else:
            Xg = np.tile(x, (N + 1, 1))
            Ug = np.clip(u_ref, pr.u_min, pr.u_max).copy()
        Xg[0] = x
        # the slacks of the softened constraints, feasible for the guess (none for hard constraints)
        return Iterate(Xg, Ug, pr.slack_values(Xg, Ug))


class NLMPC(SQPController):
    """Nonlinear MPC (paper implementation 3): SQP on the model's own discrete step.

    For :class:`plants.QuadrupleTank` that step is the RK4 discretisation of the
    Torricelli ODE with analytic Jacobians of the RK4 map.  Everything else is
    :class:`SQPController`; the network MPC uses the same core with the network as model.

    Notes
    -----
    The default QP Hessian is ``"gauss-newton"``: on the tank over the paper's schedule
    both choices take one QP per step at the median (mean 1.12 Gauss-Newton, 1.05 exact;
    the plans agree to 6e-8 m), and a step with the exact Hessian costs about 1.5 times
    as much (its second derivatives and the per-stage eigenvalue clipping).  For a model
    with strong curvature (exponential kinetics, far set-point moves) consider
    ``sqp=SQPSettings(hessian="exact")``: on the CSTR of the tests, with the default filter
    line search, Gauss-Newton takes up to 19 QPs on the step after a set-point change and
    the exact Hessian at most 12; both closed loops equal Ipopt's to 1e-9 K.  See
    ``docs/how-to/sqp.md``.
    """
