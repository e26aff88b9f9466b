"""Linear MPC: one affine model at a fixed linearisation point, one fixed QP (paper "LMPC")."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.osqp_backend import OSQPSettings
from convexmpc.problem import SoftConstraints
from convexmpc.qp_controller import SparseQPController, WarmStart
from convexmpc.terminal import dlyap_terminal
from convexmpc.validation import as_vector, check_model
from plants.linearization import AffineModel, choose_discretization, linearize_step, linearize_zoh, steady_input

__all__ = ["LMPC"]

FloatArray = NDArray[np.float64]


class LMPC(SparseQPController):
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
    l1 + quadratic penalty, see :class:`~convexmpc.problem.SoftConstraints`), in which
    only ``x_m`` (bounds ``l, u``) and the references (``q``) change.

    Parameters
    ----------
    model
        Any :class:`plants.protocol.Model`.
    horizon
        Prediction horizon N (paper: 5).
    Q, R
        Weights (paper: ``I4`` and ``0.01 I2``).
    P
        Terminal weight; default: the solution of ``P - A^T P A = Q`` (``control.dlyap``).
    x_lin
        Linearisation state; default: ``model.nominal_state`` (the paper's
        h0 = (0.65, 0.66, 0.65, 0.66) for the quadruple tank).
    u_lin
        Linearisation input; default: the input minimising ``|f(x_lin, u)|`` within the
        input bounds (h0 is not an equilibrium: the residual drift goes into ``c``).
    discretization
        ``"zoh"`` (needs continuous dynamics), ``"step"``, or None to choose.
    settings
        OSQP settings.
    warm_start
        ``"shift"`` (previous solution shifted one step, default), ``"previous"`` (as it
        was) or ``"none"``.
    soft
        Soft state bounds (default ``SoftConstraints()``: a state outside its bounds, at
        start or after a disturbance, still gives a solution); None for hard state bounds,
        with which such a QP is infeasible and the controller falls back.
    """

    def __init__(
        self,
        model: object,
        horizon: int = 5,
        Q: ArrayLike | None = None,
        R: ArrayLike | None = None,
        P: ArrayLike | None = None,
        *,
        x_lin: ArrayLike | None = None,
        u_lin: ArrayLike | None = None,
        discretization: str | None = None,
        settings: OSQPSettings | None = None,
        warm_start: WarmStart = "shift",
        soft: SoftConstraints | None = SoftConstraints(),  # noqa: B008 - frozen, immutable default
    ) -> None:
        check_model(model)
        nx, nu = int(model.nx), int(model.nu)  # type: ignore[attr-defined]
        if x_lin is None:
            x_lin = getattr(model, "nominal_state", None)
            if x_lin is None:
                raise ConfigurationError("x_lin: required for a model without a 'nominal_state' attribute")
        self._x_lin_arg = as_vector("x_lin", x_lin, nx)
        self._u_lin_arg = None if u_lin is None else as_vector("u_lin", u_lin, nu)
        self._discretization = choose_discretization(model, discretization)
        self._P_arg = P
        self.linear_model: AffineModel
        super().__init__(model, horizon, Q, R, settings, warm_start, soft)

    def _initial_dynamics(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        model = self.model
        x_lin = self._x_lin_arg
        u_lin = self._u_lin_arg if self._u_lin_arg is not None else steady_input(model, x_lin)  # type: ignore[arg-type]
        zoh = self._discretization == "zoh"
        lin = linearize_zoh(model, x_lin, u_lin) if zoh else linearize_step(model, x_lin, u_lin)  # type: ignore[arg-type]
        self.linear_model = lin
        if self._P_arg is None:
            P = dlyap_terminal(lin.A, self.problem.Q)
        else:
            P = np.asarray(self._P_arg, dtype=np.float64)
        return lin.A, lin.B, lin.c, P
