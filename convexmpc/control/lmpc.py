"""Linear MPC: one affine model at a fixed linearisation point, one fixed QP (paper "LMPC")."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from typing_extensions import Unpack

from convexmpc.control.controller import MPCController, Target
from convexmpc.control.options import ControllerConfig, MPCOptions
from convexmpc.control.terminal import terminal_weight_for
from convexmpc.errors import ConfigurationError
from convexmpc.model.derived import AffineStepModel
from convexmpc.model.linearization import AffineModel, choose_discretization, linearize, steady_input
from convexmpc.model.protocol import Model
from convexmpc.targets.setpoint import affine_setpoint_target
from convexmpc.targets.steady import Controlled
from convexmpc.validation import as_vector

__all__ = ["LMPC"]

FloatArray = NDArray[np.float64]


class LMPC(MPCController):
    r"""Linear MPC on the sparse QP (paper implementation 1).

    The model is linearised once at ``(x_lin, u_lin)``: exact zero-order hold of the
    Jacobian linearisation for a model that exposes continuous dynamics (as the paper
    does), else the Taylor model of its discrete step.  The affine term of the
    linearisation is kept (``x_{k+1} = A x_k + B u_k + c``), so the prediction is exact to
    first order even though the paper's nominal point is not an equilibrium.  Every step
    then solves

    .. math::

        \min_{x,u}\; \|x_N - x^r\|_P^2 + \sum_{k=0}^{N-1} \|x_k - x^r\|_Q^2 + \|u_k - u^r\|_R^2
        \quad\text{s.t.}\; x_{k+1} = A x_k + B u_k + c,\; x_0 = x_m,\;
        x_{\min} \le x_{1..N} \le x_{\max},\; u_{\min} \le u_k \le u_{\max}

    with the state bounds softened by default (``soft``: slack variables with an exact
    l1 + quadratic penalty, see :class:`~convexmpc.control.problem.SoftConstraints`), in which
    only ``x_m`` (bounds ``l, u``) and the references (``q``) change.

    Parameters
    ----------
    model
        Any :class:`convexmpc.model.Model`.
    horizon
        Prediction horizon N (paper: 5).
    x_lin
        Linearisation state; default: ``model.nominal_state`` (the paper's
        h0 = (0.65, 0.66, 0.65, 0.66) for the quadruple tank).
    u_lin
        Linearisation input; default: the input minimising ``|f(x_lin, u)|`` within the
        input bounds (h0 is not an equilibrium: the residual drift goes into ``c``).
    discretization
        ``"zoh"`` (needs continuous dynamics), ``"step"``, or None to choose.
    **options
        The options every controller takes (:class:`~convexmpc.control.options.MPCOptions`):
        ``Q``, ``R`` (paper: ``I4`` and ``0.01 I2``), ``P`` (default: the solution of
        ``P - A^T P A = Q``), ``soft`` (soft state bounds by default: a state outside its
        bounds, at start or after a disturbance, still gives a solution; None for hard
        bounds, with which such a QP is infeasible and the controller falls back),
        ``settings``, ``warm_start``.
    """

    def __init__(
        self,
        model: Model,
        horizon: int = 5,
        *,
        x_lin: ArrayLike | None = None,
        u_lin: ArrayLike | None = None,
        discretization: str | None = None,
        **options: Unpack[MPCOptions],
    ) -> None:
        config = ControllerConfig.build(model, horizon, options)
        nx, nu = config.problem.nx, config.problem.nu
        if x_lin is None:
            x_lin = config.x_setup if config.x_setup is not None else getattr(model, "nominal_state", None)
            if x_lin is None:
                raise ConfigurationError("x_lin: required for a model without a 'nominal_state' attribute (or pass x_setup=)")
        x0 = as_vector("x_lin", x_lin, nx)
        u0 = steady_input(model, x0) if u_lin is None else as_vector("u_lin", u_lin, nu)
        lin = linearize(model, choose_discretization(model, discretization), x0, u0)
        #: the affine model ``x+ = A x + B u + c`` every step predicts with
        self.linear_model: AffineModel = lin
        P = terminal_weight_for(lin.A, lin.B, config.problem.state_weight, config.problem.R) if config.P is None else config.P
        spec = {"horizon": horizon, "x_lin": x_lin, "u_lin": u_lin, "discretization": discretization, **options}
        super().__init__(model, config, (lin.A, lin.B, lin.c, P), spec)
        self._controlled = Controlled.of(self.problem.C, self.problem.nx, "outputs")

    def _default_terminal_changed(self) -> None:
        """The default terminal weight solves ``P - A^T P A = C^T Q C``: recomputed for the new ``Q``."""
        lin = self.linear_model
        self.qp.set_terminal(terminal_weight_for(lin.A, lin.B, self.problem.state_weight, self.problem.R))

    def prediction_model(self) -> Model:
        """The affine model of every step as a model (its Jacobians are constant)."""
        return AffineStepModel(self.linear_model, self.model)

    def _steady_target(self, y_ref: FloatArray, d: FloatArray, x: FloatArray, u_seed: FloatArray) -> Target:
        """The steady state of the affine model with ``C x_s = y_ref``, else the closest in the bounds (in ``Q``)."""
        pr = self.qp.problem
        return affine_setpoint_target(self.linear_model, self._controlled, y_ref, d, pr, weight=pr.Q, tie=(u_seed, pr.R))
