"""Linear time-varying MPC: relinearised every step (paper "LTV-MPC")."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from typing_extensions import Unpack

from convexmpc.control.controller import MPCController, Target
from convexmpc.control.options import ControllerConfig, MPCOptions
from convexmpc.errors import ConfigurationError
from convexmpc.model.derived import ZOHStepModel
from convexmpc.model.linearization import (
    AffineModel,
    choose_discretization,
    linearize_step,
    linearize_zoh,
    linearize_zoh_batch,
    steady_input,
)
from convexmpc.model.protocol import ContinuousModel, Model, as_continuous, step_and_jacobians
from convexmpc.targets.setpoint import affine_setpoint_target
from convexmpc.targets.steady import Controlled
from convexmpc.validation import as_trajectory, as_vector

__all__ = ["LTVMPC"]

FloatArray = NDArray[np.float64]
Relinearize = Literal["state", "trajectory"]


class LTVMPC(MPCController):
    r"""Linear time-varying MPC on the sparse QP (paper implementation 2).

    Every step the model is relinearised and only the numbers of the existing QP change:
    the ``A_k, B_k`` values of the constraint matrix, the offsets ``c_k`` and the measured
    state in ``l, u``, the terminal block of ``P`` and the linear cost ``q``.  The QP is

    .. math::

        \min_{x,u}\; \|x_N - x^r\|_{P_t}^2 + \sum_{k=0}^{N-1} \|x_k - x^r\|_Q^2 + \|u_k - u^r\|_R^2
        \quad\text{s.t.}\; x_{k+1} = A_k x_k + B_k u_k + c_k,\; x_0 = x_m,\; \text{bounds}

    with, for ``relinearize="state"`` (the paper), ``A_k, B_k, c_k`` the exact ZOH of the
    Jacobian linearisation at the measured state and the last applied input (the same for
    every stage), and ``P_t`` the solution of ``P - A^T P A = Q`` for that ``A``.  With
    ``relinearize="trajectory"`` each stage is linearised along the previous plan shifted
    by one step (one SQP iteration per sample, no line search).

    Parameters
    ----------
    model
        A :class:`convexmpc.model.Model`; with continuous dynamics it is discretised by ZOH
        (``discretization="zoh"``), otherwise its discrete step is linearised.
    horizon
        Prediction horizon N (paper: 5).
    relinearize
        ``"state"`` (default) or ``"trajectory"``.
    discretization
        ``"zoh"``, ``"step"`` or None to choose.
    **options
        As :class:`~convexmpc.LMPC` (:class:`~convexmpc.control.options.MPCOptions`); a fixed
        ``P`` replaces the terminal weight recomputed from ``dlyap`` every step.

    Notes
    -----
    The "last applied input" is the input this controller returned on its previous step;
    on the first step after construction or :meth:`reset` it is the input reference.
    """

    def __init__(
        self,
        model: Model,
        horizon: int = 5,
        *,
        relinearize: Relinearize = "state",
        discretization: str | None = None,
        **options: Unpack[MPCOptions],
    ) -> None:
        config = ControllerConfig.build(model, horizon, options, time_varying=True)
        if relinearize not in ("state", "trajectory"):
            raise ConfigurationError(f"relinearize: expected 'state' or 'trajectory', got {relinearize!r}")
        self.relinearize: Relinearize = relinearize
        self.discretization = choose_discretization(model, discretization)
        spec = {"horizon": horizon, "relinearize": relinearize, "discretization": discretization, **options}
        #: the model's continuous dynamics, used by the ZOH discretisation (None: the discrete step is linearised)
        self._continuous: ContinuousModel | None = as_continuous(model) if self.discretization == "zoh" else None
        #: the affine model of the last step (stage 0 along the plan with ``relinearize="trajectory"``)
        self.linear_model: AffineModel | None = None
        self._pending: tuple[bytes, AffineModel] | None = None  # from step_linearization(), for the next step
        self._model = model  # the base sets self.model; the setup linearisation needs it before
        super().__init__(model, config, self.setup_at(model, config, self._linearize), spec)
        self._P_fixed = config.P
        self._controlled = Controlled.of(self.problem.C, self.problem.nx, "outputs")

    def _linearize(self, x: FloatArray, u: FloatArray) -> AffineModel:
        """ZOH of the continuous linearisation at ``(x, u)``, or the Taylor model of the step."""
        if self._continuous is not None:
            return linearize_zoh(self._continuous, x, u)
        return linearize_step(self._model, x, u)

    def prediction_model(self) -> Model:
        """The one-step model of the prediction: the ZOH of the linearisation at the point, or the model's step."""
        if self._continuous is not None:
            return ZOHStepModel(self._continuous)
        return self.model

    def reset(self, u_prev: ArrayLike | None = None) -> None:
        """As :meth:`convexmpc.LMPC.reset`; the next step linearises afresh."""
        super().reset(u_prev)
        self._pending = None

    def step_linearization(self, x: ArrayLike, u_ref: ArrayLike | None) -> AffineModel | None:
        """The affine model the next :meth:`step` from state ``x`` will predict with (``relinearize="state"``).

        The linearisation at ``x`` and the last applied input (before the first step,
        ``u_ref[0]`` clipped into the input box stands in for it, ``u_ref`` of shape ``(nu,)``
        or ``(N, nu)``; without ``u_ref``, the input that best holds ``x`` at rest).  The next
        ``step`` from the same ``x`` and the same last input reuses it instead of linearising
        again, so a caller that needs the model first (the steady-state target of
        :class:`~convexmpc.OffsetFreeMPC`) costs no second matrix exponential.
        """
        if self.relinearize != "state":
            return None
        pr = self.problem
        xv = as_vector("x", x, pr.nx)
        if self._u_prev is not None:
            u_last = self._u_prev
        elif u_ref is not None:  # a seed only: clipped into the box (step() checks the u_ref it is given)
            u_last = np.clip(as_trajectory("u_ref", u_ref, self.horizon, pr.nu)[0], pr.u_min, pr.u_max)
        else:
            u_last = steady_input(self.model, np.clip(xv, pr.x_min, pr.x_max))
        lin = self._linearize(xv, u_last)
        self._pending = (xv.tobytes() + np.asarray(u_last, dtype=np.float64).tobytes(), lin)
        return lin

    _prepares = True

    def _prepare(self, x: FloatArray, u_seed: FloatArray) -> None:
        u_last = u_seed
        pending, self._pending = self._pending, None
        if self.relinearize == "state" or self._last_X is None or self._last_U is None:
            key = x.tobytes() + np.asarray(u_last, dtype=np.float64).tobytes()
            lin = pending[1] if pending is not None and pending[0] == key else self._linearize(x, u_last)
            self.linear_model = lin
            self.qp.set_dynamics(lin.A, lin.B, lin.c)
            A_term = lin.A
        else:
            N = self.horizon
            xs = np.concatenate([x[None, :], self._last_X[2:], self._last_X[-1:]], axis=0)[:N]
            us = np.concatenate([self._last_U[1:], self._last_U[-1:]], axis=0)
            if self._continuous is not None:
                A, B, c = linearize_zoh_batch(self._continuous, xs, us)
            else:
                xn, A, B = step_and_jacobians(self.model, xs, us)
                c = xn - np.einsum("kij,kj->ki", A, xs) - np.einsum("kij,kj->ki", B, us)
            self.qp.set_dynamics(A, B, c)
            A_term = A[0]
            self.linear_model = AffineModel(A=A[0], B=B[0], c=c[0], x_lin=x.copy(), u_lin=us[0].copy(), dt=float(self.model.dt))
        self.qp.set_terminal(self._P_fixed if self._P_fixed is not None else self._lyapunov_or_keep(A_term))

    def _steady_target(self, y_ref: FloatArray, d: FloatArray, x: FloatArray, u_seed: FloatArray) -> Target:
        """The steady state of this step's affine model with ``C x_s = y_ref``, else the closest in the bounds."""
        pr = self.qp.problem
        assert self.linear_model is not None
        return affine_setpoint_target(self.linear_model, self._controlled, y_ref, d, pr, weight=pr.Q, tie=(u_seed, pr.R))

    def _target_key(self, x: FloatArray) -> bytes:
        """The target is the steady state of this step's model: it depends on where the model was linearised."""
        assert self.linear_model is not None
        return super()._target_key(x) + self.linear_model.x_lin.tobytes() + self.linear_model.u_lin.tobytes()
