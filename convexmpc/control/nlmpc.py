"""The SQP controller (the method is in :mod:`convexmpc.control.sqp`) and NLMPC."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from typing_extensions import Unpack

from convexmpc.control.controller import MPCController
from convexmpc.control.options import ControllerConfig, MPCOptions
from convexmpc.control.problem import CostEvaluation
from convexmpc.control.solution import Solution, SolveStatus
from convexmpc.control.sparse_qp import Multipliers
from convexmpc.control.sqp import Iterate, SQPSettings, solve_sqp
from convexmpc.errors import ConfigurationError
from convexmpc.model.linearization import AffineModel
from convexmpc.model.protocol import Model, step_and_jacobians

__all__ = ["NLMPC", "SQPController"]

FloatArray = NDArray[np.float64]


def _step_linearization(model: Model, x: FloatArray, u: FloatArray) -> AffineModel:
    """The Taylor model of ``model.step`` at ``(x, u)`` (one fused evaluation where the model offers it)."""
    xn, A, B = step_and_jacobians(model, x, u)
    return AffineModel(A=A, B=B, c=xn - A @ x - B @ u, x_lin=x.copy(), u_lin=u.copy(), dt=float(model.dt))


class SQPController(MPCController):
    """Nonlinear MPC by Gauss-Newton SQP on the sparse QP (model-agnostic).

    Parameters
    ----------
    model
        Any :class:`convexmpc.model.Model`; only ``step`` and ``jacobians`` are used.
    horizon
        Prediction horizon N (paper: 5).
    sqp
        Iteration settings (:class:`~convexmpc.control.sqp.SQPSettings`; ``SQPSettings.rti()``
        for one iteration per control step).
    **options
        As :class:`~convexmpc.LMPC` (:class:`~convexmpc.control.options.MPCOptions`).  The
        default terminal weight is recomputed every control step: ``P - A^T P A = Q`` with
        ``A = d step/dx`` at the measured state and the first input of the initial guess
        (the previous plan shifted), as the paper does for NLMPC; where that ``A`` is not
        Schur stable the previous weight is kept (at setup: the Riccati solution).  The
        warm start applies to the first QP of a step; later QPs of the same step start from
        the previous QP's solution.  With soft state bounds the slacks are iterated with
        the states and inputs and their penalty is part of the merit function.
    """

    def __init__(self, model: Model, horizon: int = 5, *, sqp: SQPSettings | None = None, **options: Unpack[MPCOptions]) -> None:
        config = ControllerConfig.build(model, horizon, options)
        if sqp is not None and not isinstance(sqp, SQPSettings):
            raise ConfigurationError(f"sqp: expected an SQPSettings instance or None, got {type(sqp).__name__}")
        self.sqp_settings = sqp or SQPSettings()
        super().__init__(model, config, self.setup_at(model, config, lambda x, u: _step_linearization(model, x, u)))
        self._P_fixed = config.P

    def multipliers(self) -> Multipliers | None:
        """Multipliers of the last accepted QP (None before the first step or after a fallback)."""
        if self._last is None:
            return None
        return self.qp.multipliers(self._last.y)

    def step(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike) -> Solution:
        """Solve the nonlinear MPC problem from the measured state ``x`` (see :mod:`convexmpc.control.sqp`).

        Parameters and result as :meth:`convexmpc.LMPC.step`; ``Solution.sqp_iterations``
        counts the QPs solved, ``Solution.iterations`` their OSQP iterations.
        """
        xv, xr, ur = self._read_inputs(x, x_ref, u_ref)
        pr = self.problem
        model = self.model
        d = self.qp.disturbance
        qp = self.qp
        qp.set_state(xv)
        self._start_qp()

        def linearize(X: FloatArray, U: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
            f, A, B = step_and_jacobians(model, X, U)
            return f + d, A, B  # the prediction model is f + d (d is zero unless offset-free)

        def predict(X: FloatArray, U: FloatArray) -> FloatArray:
            return np.asarray(model.step(X, U)) + d

        def cost(X: FloatArray, U: FloatArray, S: FloatArray) -> CostEvaluation:
            return pr.cost(X, U, xr, ur, qp.terminal_weight, S)

        def terminal(A0: FloatArray) -> None:
            qp.set_terminal(self._P_fixed if self._P_fixed is not None else self._lyapunov_or_keep(A0))

        out = solve_sqp(
            qp, linearize, predict, cost, self._initial_guess(xv, ur), self.sqp_settings, d=d, first_linearization=terminal
        )
        if out.status is SolveStatus.FALLBACK:  # the first QP failed: the documented fallback of every controller
            return self._finish(out.last_qp, xv, xr, ur)
        self._last = out.accepted_qp
        U = np.clip(out.point.U, pr.u_min, pr.u_max)
        X = out.point.X
        self._last_X, self._last_U = X, U
        S = np.maximum(out.point.S, 0.0)
        return Solution(
            u=U[0].copy(),
            X=X,
            U=U,
            status=out.status,
            iterations=out.iterations,
            solve_time=out.solve_time,
            qp_status=out.last_qp.description,
            objective=cost(X, U, S).value,
            sqp_iterations=out.qps,
            max_slack=float(pr.violation(X).max(initial=0.0)),
        )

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
        # slacks of soft bounds, feasible for the guess (none for hard bounds)
        Sg = pr.violation(Xg) if pr.soft is not None else np.zeros((0, pr.nx))
        return Iterate(Xg, Ug, Sg)


class NLMPC(SQPController):
    """Nonlinear MPC (paper implementation 3): SQP on the model's own discrete step.

    For :class:`plants.QuadrupleTank` that step is the RK4 discretisation of the
    Torricelli ODE with analytic Jacobians of the RK4 map.  Everything else is
    :class:`SQPController`; the network MPC uses the same core with the network as model.
    """
