"""The controller base: the QP lifecycle of one step, shared by every controller.

:class:`MPCController` validates the step's arguments, lets the subclass write the numbers
that changed (:meth:`MPCController._prepare`), warm-starts the QP from the shifted
previous solution, solves it, and turns the solution into a
:class:`~convexmpc.control.solution.Solution` whose input is always within the bounds; a
failed QP gives the documented fallback plan.  The QP itself is a
:class:`~convexmpc.control.sparse_qp.SparseMPCQP`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.options import ControllerConfig
from convexmpc.control.solution import Solution, SolveStatus
from convexmpc.control.sparse_qp import SparseMPCQP
from convexmpc.control.terminal import dlyap_terminal, is_definite, terminal_weight_for
from convexmpc.errors import BoundsError
from convexmpc.model.linearization import AffineModel, steady_input
from convexmpc.model.protocol import Model
from convexmpc.qp.result import QPResult
from convexmpc.validation import as_trajectory, as_vector, check_in_box

__all__ = ["MPCController"]

FloatArray = NDArray[np.float64]

#: ``(A, B, c, P)``: the dynamics and terminal weight a controller sets its QP up with.
Setup = tuple[FloatArray, FloatArray, FloatArray, FloatArray]


class MPCController:
    """Base class: one QP, set up once, updated in place every step.

    Parameters
    ----------
    model
        The prediction model (checked by ``config``).
    config
        The validated configuration (:meth:`ControllerConfig.build`).
    setup
        ``(A, B, c, P)`` to set the QP up with (shapes ``(nx, nx)`` or ``(N, nx, nx)``, ...).

    Notes
    -----
    Subclasses override :meth:`_prepare` to write the numbers of a step (dynamics,
    terminal weight) before the solve, and may override :meth:`prediction_model` and
    :meth:`step_linearization`, through which an estimator and a target calculation
    (:class:`~convexmpc.OffsetFreeMPC`) use the controller's own predictor.
    """

    def __init__(self, model: Model, config: ControllerConfig, setup: Setup) -> None:
        self.model = model
        self.config = config
        self.problem = pr = config.problem
        self.settings = config.settings
        self.warm_start_mode = config.warm_start
        self.horizon = pr.horizon
        self._q_definite = is_definite(pr.Q)
        A, B, c, P = setup
        self.qp = SparseMPCQP(pr, A, B, c, P, config.settings)
        self._last: QPResult | None = None
        self._last_U: FloatArray | None = None
        self._last_X: FloatArray | None = None
        self._ref_key: tuple[object, ...] | None = None
        # one comparison per bound for a (x_ref, u_ref) pair of vectors; NaN fails it, and so
        # does inf as long as the bounds are finite (else the full validation runs)
        self._ref_box = (pr.x_min - 1e-9, pr.x_max + 1e-9, pr.u_min - 1e-9, pr.u_max + 1e-9)
        self._ref_box_finite = all(np.isfinite(b).all() for b in self._ref_box)
        self._xr = np.zeros((self.horizon + 1, pr.nx))
        self._ur = np.zeros((self.horizon, pr.nu))

    # ---- setup helpers -------------------------------------------------------------------
    @staticmethod
    def setup_at(
        model: Model, config: ControllerConfig, linearize: Callable[[FloatArray, FloatArray], AffineModel]
    ) -> Setup:
        """``(A, B, c, P)`` of ``linearize`` at the setup point and its steady input.

        The setup point is ``model.nominal_state`` where the model declares one, else the
        middle of the (finite) state bounds; ``P`` is the fixed terminal weight of ``config``,
        else :func:`~convexmpc.control.terminal.terminal_weight_for` the linearisation.
        """
        pr = config.problem
        mid = 0.5 * (np.where(np.isfinite(pr.x_min), pr.x_min, 0.0) + np.where(np.isfinite(pr.x_max), pr.x_max, 0.0))
        x0 = np.asarray(getattr(model, "nominal_state", mid), dtype=np.float64)
        u0 = steady_input(model, x0)
        lin = linearize(x0, u0)
        P = terminal_weight_for(lin.A, lin.B, pr.Q, pr.R) if config.P is None else config.P
        return lin.A, lin.B, lin.c, P

    # ---- hooks ---------------------------------------------------------------------------
    def _prepare(self, x: FloatArray, x_ref: FloatArray, u_ref: FloatArray) -> None:
        """Write step-dependent numbers (dynamics, terminal weight) before the solve."""

    def prediction_model(self) -> Model:
        """The one-step model this controller predicts with (its own model unless a subclass says otherwise)."""
        return self.model

    def step_linearization(self, x: ArrayLike, u_ref: ArrayLike) -> AffineModel | None:
        """The affine model the next :meth:`step` from ``x`` will predict with, if one model serves every stage.

        None for controllers whose prediction is not one affine model chosen at the
        measured state (LMPC's is fixed, see :meth:`prediction_model`; the SQP's changes
        within the step).
        """
        return None

    # ---- public API ------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution: the next step starts cold."""
        self._last = None
        self._last_U = None
        self._last_X = None
        self.qp.cold_start()

    @property
    def disturbance(self) -> FloatArray:
        """The additive disturbance ``d`` in the prediction ``x_{k+1} = f(x_k, u_k) + d`` (a copy)."""
        return self.qp.disturbance

    def set_disturbance(self, d: ArrayLike) -> None:
        """Predict with ``x_{k+1} = f(x_k, u_k) + d`` from now on (offset-free MPC); ``d`` shape ``(nx,)``."""
        self.qp.set_disturbance(as_vector("d", d, self.problem.nx).copy())

    @property
    def terminal_weight(self) -> FloatArray:
        """The terminal weight ``P`` currently in the QP (a copy)."""
        return self.qp.terminal_weight.copy()

    def step(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike) -> Solution:
        """Solve the MPC problem from the measured state ``x``.

        Parameters
        ----------
        x
            Measured state, shape ``(nx,)``; may lie outside the state bounds.
        x_ref
            State reference, shape ``(nx,)`` (constant) or ``(N+1, nx)`` (preview); within
            the state bounds.
        u_ref
            Input reference, shape ``(nu,)`` or ``(N, nu)``; within the input bounds.

        Returns
        -------
        Solution
            The plan; ``u`` is within the input bounds whatever the solver did.
        """
        xv, xr, ur = self._read_inputs(x, x_ref, u_ref)
        self._prepare(xv, xr, ur)
        qp = self.qp
        qp.set_state(xv)
        qp.flush()
        self._start_qp()
        return self._finish(qp.solve(), xv, xr, ur)

    def _start_qp(self) -> None:
        """Warm start of a step's first QP, by ``warm_start``."""
        if self.warm_start_mode == "shift":
            self.qp.warm_start(self._last, shift=True)
        elif self.warm_start_mode == "none":
            self.qp.cold_start(at_solve=True)

    # ---- arguments -------------------------------------------------------------------------
    def _read_inputs(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Validate the step's arguments; references are re-checked only when they change."""
        pr = self.problem
        N = self.horizon
        xv = as_vector("x", x, pr.nx)
        xr_in = np.asarray(x_ref, dtype=np.float64)
        ur_in = np.asarray(u_ref, dtype=np.float64)
        key = (xr_in.shape, xr_in.tobytes(), ur_in.shape, ur_in.tobytes())
        if key != self._ref_key:
            xlo, xhi, ulo, uhi = self._ref_box
            if (
                self._ref_box_finite
                and xr_in.shape == (pr.nx,)
                and ur_in.shape == (pr.nu,)
                and (xr_in >= xlo).all()
                and (xr_in <= xhi).all()
                and (ur_in >= ulo).all()
                and (ur_in <= uhi).all()
            ):  # the usual case (offset-free MPC's new target every step): two vectors inside the box
                xr = np.empty((N + 1, pr.nx))
                xr[:] = xr_in
                ur = np.empty((N, pr.nu))
                ur[:] = ur_in
            else:  # bounds are checked on the given arrays (a constant reference is one vector)
                xr = as_trajectory("x_ref", xr_in, N + 1, pr.nx)
                ur = as_trajectory("u_ref", ur_in, N, pr.nu)
                check_in_box("x_ref", xr_in, pr.x_min, pr.x_max)
                check_in_box("u_ref", ur_in, pr.u_min, pr.u_max)
            self._xr, self._ur = xr, ur
            self._ref_key = key
            self.qp.set_references(xr, ur, constant=xr_in.ndim == 1 and ur_in.ndim == 1)
        return xv, self._xr, self._ur

    def _lyapunov_or_keep(self, A: FloatArray) -> FloatArray:
        """``P - A^T P A = Q`` for this step's ``A``; the weight in use if ``A`` is not Schur stable.

        A model linearised far from its data (a network outside its training range) can
        have an unstable Jacobian; the controller then keeps its previous terminal weight
        rather than fail mid-run.
        """
        try:
            return dlyap_terminal(A, self.problem.Q, q_definite=self._q_definite)
        except BoundsError:
            return self.qp.terminal_weight

    # ---- results ---------------------------------------------------------------------------
    def _finish(self, res: QPResult, x: FloatArray, xr: FloatArray, ur: FloatArray) -> Solution:
        pr = self.problem
        qp = self.qp
        if res.acceptable:
            X, U = qp.split(res.x)
            X = X.copy()
            X[0] = x
            U = np.clip(U, pr.u_min, pr.u_max)
            status = SolveStatus.SOLVED if res.solved else SolveStatus.SOLVED_INACCURATE
            self._last = res
            self._last_U, self._last_X = U, X
            slack = float(np.maximum(qp.slacks(res.x), 0.0).max(initial=0.0))
            obj = 2.0 * res.objective + qp.objective_constant  # OSQP minimises half the cost without its constant
        else:
            X, U = self._fallback_plan(x, ur)
            status = SolveStatus.FALLBACK
            self._last = None
            qp.cold_start()
            slack = float(pr.violation(X).max(initial=0.0))
            obj = pr.cost(X, U, xr, ur, qp.terminal_weight).value
        return Solution(
            u=U[0].copy(),
            X=X,
            U=U,
            status=status,
            iterations=res.iterations,
            solve_time=res.solve_time,
            qp_status=res.description,
            objective=obj,
            max_slack=slack,
        )

    def _fallback_plan(self, x: FloatArray, ur: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Plan used when the QP fails: the previous plan shifted by one step, else the reference input.

        Inputs are clipped to the bounds; the predicted states are the model's response
        to them from the measured state (so the reported objective is that plan's cost).
        """
        pr = self.problem
        N = self.horizon
        if self._last_U is not None:
            U = np.concatenate([self._last_U[1:], self._last_U[-1:]], axis=0)
        else:
            U = np.array(ur, dtype=np.float64)
        U = np.clip(U, pr.u_min, pr.u_max)
        d = self.qp.disturbance
        X = np.empty((N + 1, pr.nx))
        X[0] = x
        for k in range(N):
            X[k + 1] = self.model.step(X[k], U[k]) + d
        self._last_U, self._last_X = U, X
        return X, U
