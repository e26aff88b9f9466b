"""Linear time-varying MPC: relinearised every step (paper "LTV-MPC")."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.osqp_backend import OSQPSettings
from convexmpc.problem import SoftConstraints
from convexmpc.qp_controller import SparseQPController, WarmStart
from convexmpc.terminal import terminal_weight_for
from convexmpc.validation import as_trajectory, as_vector
from plants.linearization import (
    AffineModel,
    choose_discretization,
    linearize_step,
    linearize_zoh,
    linearize_zoh_batch,
    steady_input,
)
from plants.protocol import step_and_jacobians

__all__ = ["LTVMPC"]

FloatArray = NDArray[np.float64]
Relinearize = Literal["state", "trajectory"]


class LTVMPC(SparseQPController):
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
        A :class:`plants.protocol.Model`; with continuous dynamics it is discretised by ZOH
        (``discretization="zoh"``), otherwise its discrete step is linearised.
    horizon, Q, R
        As :class:`~convexmpc.LMPC` (paper defaults N = 5, Q = I, R = 0.01 I).
    P
        Fixed terminal weight; default None recomputes it from ``dlyap`` every step.
    relinearize
        ``"state"`` (default) or ``"trajectory"``.
    discretization
        ``"zoh"``, ``"step"`` or None to choose.
    settings, warm_start, soft
        As :class:`~convexmpc.LMPC` (soft state bounds by default).

    Notes
    -----
    The "last applied input" is the input this controller returned on its previous step;
    on the first step after construction or :meth:`reset` it is the input reference.
    """

    def __init__(
        self,
        model: object,
        horizon: int = 5,
        Q: ArrayLike | None = None,
        R: ArrayLike | None = None,
        P: ArrayLike | None = None,
        *,
        relinearize: Relinearize = "state",
        discretization: str | None = None,
        settings: OSQPSettings | None = None,
        warm_start: WarmStart = "shift",
        soft: SoftConstraints | None = SoftConstraints(),  # noqa: B008 - frozen, immutable default
    ) -> None:
        if relinearize not in ("state", "trajectory"):
            raise ConfigurationError(f"relinearize: expected 'state' or 'trajectory', got {relinearize!r}")
        method = choose_discretization(model, discretization)
        self.relinearize: Relinearize = relinearize
        self.discretization = method
        self._P_arg = P
        self._u_prev: FloatArray | None = None
        self.linear_model: AffineModel | None = None
        self._pending: tuple[bytes, AffineModel] | None = None  # from linearization(), for the next step
        super().__init__(model, horizon, Q, R, settings, warm_start, soft)
        self._P_fixed = None if P is None else self.problem.check_terminal(P)

    def _linearize(self, x: FloatArray, u: FloatArray) -> AffineModel:
        if self.discretization == "zoh":
            return linearize_zoh(self.model, x, u)  # type: ignore[arg-type]
        return linearize_step(self.model, x, u)  # type: ignore[arg-type]

    def _initial_dynamics(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        x0 = self._setup_point()
        u0 = steady_input(self.model, x0)  # type: ignore[arg-type]
        lin = self._linearize(x0, u0)
        pr = self.problem
        P = terminal_weight_for(lin.A, lin.B, pr.Q, pr.R) if self._P_arg is None else np.asarray(self._P_arg, dtype=np.float64)
        return lin.A, lin.B, lin.c, P

    def reset(self) -> None:
        """Forget the previous solution and the last applied input."""
        super().reset()
        self._u_prev = None
        self._pending = None

    def linearization(self, x: ArrayLike, u_ref: ArrayLike) -> AffineModel:
        """The affine model the next :meth:`step` from state ``x`` will predict with (``relinearize="state"``).

        The linearisation at ``x`` and the last applied input (before the first step,
        ``u_ref[0]`` clipped into the input box stands in for it; ``u_ref`` has shape
        ``(nu,)`` or ``(N, nu)``).  The next ``step`` from the same ``x`` and the same last
        input reuses it instead of linearising again, so a caller that needs the model first
        (the steady-state target of :class:`~convexmpc.OffsetFreeMPC`) costs no second
        matrix exponential.
        """
        if self.relinearize != "state":
            raise ConfigurationError("linearization: only for relinearize='state' (one model for all stages)")
        pr = self.problem
        xv = as_vector("x", x, pr.nx)
        if self._u_prev is not None:
            u_last = self._u_prev
        else:  # a seed only: clipped into the box (step() checks the u_ref it is given)
            u_last = np.clip(as_trajectory("u_ref", u_ref, self.horizon, pr.nu)[0], pr.u_min, pr.u_max)
        lin = self._linearize(xv, u_last)
        self._pending = (xv.tobytes() + np.asarray(u_last, dtype=np.float64).tobytes(), lin)
        return lin

    def _prepare(self, x: FloatArray, x_ref: FloatArray, u_ref: FloatArray) -> None:
        u_last = u_ref[0] if self._u_prev is None else self._u_prev
        pending, self._pending = self._pending, None
        if self.relinearize == "state" or self._last_X is None or self._last_U is None:
            same = pending is not None and pending[0] == x.tobytes() + np.asarray(u_last, dtype=np.float64).tobytes()
            lin = pending[1] if same else self._linearize(x, u_last)  # type: ignore[index]
            self.linear_model = lin
            self._set_dynamics(lin.A, lin.B, lin.c)
            A_term = lin.A
        else:
            N = self.horizon
            xs = np.concatenate([x[None, :], self._last_X[2:], self._last_X[-1:]], axis=0)[:N]
            us = np.concatenate([self._last_U[1:], self._last_U[-1:]], axis=0)
            if self.discretization == "zoh":
                A, B, c = linearize_zoh_batch(self.model, xs, us)  # type: ignore[arg-type]
            else:
                xn, A, B = step_and_jacobians(self.model, xs, us)  # type: ignore[arg-type]
                c = xn - np.einsum("kij,kj->ki", A, xs) - np.einsum("kij,kj->ki", B, us)
            self._set_dynamics(A, B, c)
            A_term = A[0]
            self.linear_model = AffineModel(A=A[0], B=B[0], c=c[0], x_lin=x.copy(), u_lin=us[0].copy(), dt=float(self.model.dt))  # type: ignore[attr-defined]
        self._set_terminal(self._P_fixed if self._P_fixed is not None else self._lyapunov_or_keep(A_term))

    def step(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike):  # type: ignore[no-untyped-def]
        sol = super().step(x, x_ref, u_ref)
        self._u_prev = sol.u
        return sol

    step.__doc__ = SparseQPController.step.__doc__
