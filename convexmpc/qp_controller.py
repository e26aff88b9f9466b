"""Shared machinery of the controllers that solve the sparse MPC QP with OSQP.

:class:`SparseQPController` owns the layout, the data arrays and the OSQP object, and
implements the step protocol: validate, let the subclass write the numbers that changed
(:meth:`SparseQPController._prepare`), warm start from the shifted previous solution,
solve, and turn the QP solution into a :class:`~convexmpc.solution.Solution` whose input
is always within the bounds.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from convexmpc.clarabel_backend import polish_active_set, solve_clarabel
from convexmpc.errors import BoundsError, ConfigurationError
from convexmpc.layout import SparseLayout
from convexmpc.osqp_backend import OSQPBackend, OSQPSettings, QPResult
from convexmpc.problem import MPCProblem, SoftConstraints
from convexmpc.solution import Solution, SolveStatus
from convexmpc.terminal import dlyap_terminal, is_definite
from convexmpc.validation import as_trajectory, as_vector, check_in_box, check_model

__all__ = ["SparseQPController", "WarmStart", "default_weights"]

FloatArray = NDArray[np.float64]
WarmStart = Literal["shift", "previous", "none"]


def default_weights(nx: int, nu: int, Q: ArrayLike | None, R: ArrayLike | None) -> tuple[ArrayLike, ArrayLike]:
    """The paper's weights when none are given: ``Q = I``, ``R = 0.01 I``."""
    return (np.eye(nx) if Q is None else Q), (0.01 * np.eye(nu) if R is None else R)


class SparseQPController:
    """Base class: one sparse QP, set up once, updated in place every step.

    Subclasses implement :meth:`_initial_dynamics` (the ``A_k, B_k, c_k`` and terminal
    weight used at setup) and may override :meth:`_prepare` to write new numbers before
    each solve.
    """

    def __init__(
        self,
        model: object,
        horizon: int,
        Q: ArrayLike | None,
        R: ArrayLike | None,
        settings: OSQPSettings | None,
        warm_start: WarmStart,
        soft: SoftConstraints | None = None,
    ) -> None:
        check_model(model)
        if warm_start not in ("shift", "previous", "none"):
            raise ConfigurationError(f"warm_start: expected 'shift', 'previous' or 'none', got {warm_start!r}")
        self.model = model
        nx, nu = int(model.nx), int(model.nu)  # type: ignore[attr-defined]
        Qd, Rd = default_weights(nx, nu, Q, R)
        self.problem = MPCProblem(
            nx=nx,
            nu=nu,
            horizon=horizon,
            Q=Qd,  # type: ignore[arg-type]
            R=Rd,  # type: ignore[arg-type]
            x_min=model.x_min,  # type: ignore[attr-defined]
            x_max=model.x_max,  # type: ignore[attr-defined]
            u_min=model.u_min,  # type: ignore[attr-defined]
            u_max=model.u_max,  # type: ignore[attr-defined]
            soft=soft,
        )
        self.layout = SparseLayout.build(self.problem)
        self._q_definite = is_definite(self.problem.Q)
        if settings is not None and not isinstance(settings, OSQPSettings):
            raise ConfigurationError(f"settings: expected an OSQPSettings instance or None, got {type(settings).__name__}")
        self.settings = settings or OSQPSettings()
        self.warm_start_mode: WarmStart = warm_start
        self.horizon = self.problem.horizon
        A, B, c, P = self._initial_dynamics()
        self._Ax = self.layout.A_pattern.data.copy()
        self.layout.write_dynamics(self._Ax, A, B)
        self._c = np.array(np.broadcast_to(c, (self.horizon, nx)))
        self._d = np.zeros(nx)  # additive disturbance of the prediction model (offset-free MPC)
        self._P_terminal = self.problem.check_terminal(P)
        self._Px = self.layout.cost_data(self._P_terminal)
        self._q = np.zeros(self.layout.n)
        # the slacks' penalty (constant) and zero references; constant references later go through the views
        self.layout.linear_cost(self._q, np.zeros((self.horizon + 1, nx)), np.zeros((self.horizon, nu)), self._P_terminal)
        self._q_stage_x, self._q_stage_u = self.layout.stage_cost_views(self._q)
        x_guess = np.clip(np.zeros(nx), self.problem.x_min, self.problem.x_max)
        self._l, self._u = self.layout.bounds(x_guess, self._c)
        A_mat = self.layout.A_pattern.copy()
        A_mat.data = self._Ax.copy()
        P_mat = self.layout.P_pattern.copy()
        P_mat.data = self._Px.copy()
        self._backend = OSQPBackend(P_mat, self._q, A_mat, self._l, self._u, self.settings)
        self._last: QPResult | None = None
        self._last_U: FloatArray | None = None
        self._last_X: FloatArray | None = None
        self._ref_key: tuple[object, ...] | None = None
        self._ref_const = True
        pr = self.problem
        # one comparison per bound for a (x_ref, u_ref) pair of vectors; NaN fails it, and so
        # does inf as long as the bounds are finite (else the full validation runs)
        self._ref_box = (pr.x_min - 1e-9, pr.x_max + 1e-9, pr.u_min - 1e-9, pr.u_max + 1e-9)
        self._ref_box_finite = all(np.isfinite(b).all() for b in self._ref_box)
        self._xr = np.zeros((self.horizon + 1, nx))
        self._ur = np.zeros((self.horizon, nu))
        self._cost_const = 0.0
        self._cost_const_stages = 0.0
        self._q_dirty = True
        self._qN_dirty = True
        self._lu_dirty = self._Px_dirty = self._Ax_dirty = False

    # ---- hooks -----------------------------------------------------------------------
    def _initial_dynamics(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Return ``(A, B, c, P)`` to set the QP up with (shapes (nx,nx) or (N,nx,nx), ...)."""
        raise NotImplementedError

    def _prepare(self, x: FloatArray, x_ref: FloatArray, u_ref: FloatArray) -> None:
        """Write step-dependent numbers (dynamics, terminal weight) before the solve."""

    # ---- public API --------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution: the next step starts cold."""
        self._last = None
        self._last_U = None
        self._last_X = None
        self._backend.cold_start()

    @property
    def disturbance(self) -> FloatArray:
        """The additive disturbance ``d`` in the prediction ``x_{k+1} = f(x_k, u_k) + d`` (a copy)."""
        return self._d.copy()

    def set_disturbance(self, d: ArrayLike) -> None:
        """Predict with ``x_{k+1} = f(x_k, u_k) + d`` from now on (offset-free MPC); ``d`` shape ``(nx,)``."""
        self._d = as_vector("d", d, self.problem.nx).copy()
        self._write_offsets(None)

    @property
    def terminal_weight(self) -> FloatArray:
        """The terminal weight ``P`` currently in the QP (a copy)."""
        return self._P_terminal.copy()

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
        self._write_state(xv)
        self._flush()
        if self.warm_start_mode == "shift" and self._last is not None:
            self._backend.warm_start(self._last.x[self.layout.shift_z], self._last.y[self.layout.shift_y])
        elif self.warm_start_mode == "none":
            self._backend.cold_start()
        res = self._solve_qp()
        return self._finish(res, xv, xr, ur)

    def _solve_qp(self) -> QPResult:
        """OSQP solve, refined by Clarabel when OSQP gives no polished solution (see OSQPSettings.refine)."""
        res = self._backend.solve()
        if res.exact or not self.settings.refine:
            return res
        P = self.layout.P_pattern.copy()
        P.data = self._Px.copy()
        A = self.layout.A_pattern.copy()
        A.data = self._Ax.copy()
        ref = solve_clarabel(P, self._q, A, self._l, self._u)
        if ref.status == "solved" and np.isfinite(ref.x).all():
            polished = polish_active_set(P, self._q, A, self._l, self._u, ref.x, ref.y)
            xs, ys = polished if polished is not None else (ref.x, ref.y)
            self._backend.warm_start(xs, ys)
            obj = float(0.5 * xs @ ((P + sp.triu(P, 1).T) @ xs) + self._q @ xs)
            return QPResult(
                x=xs,
                y=ys,
                status="solved",
                iterations=res.iterations + ref.iterations,
                solve_time=res.solve_time + ref.solve_time,
                objective=obj,
                polished=polished is not None,
                refined=True,
            )
        # both failed: report OSQP's status (infeasible, ...) with the refinement's if more telling
        return res if res.status != "solved" else ref

    # ---- writing numbers (subclasses call these; _flush sends what changed) ------------------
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
            self._ref_const = xr_in.ndim == 1 and ur_in.ndim == 1
            self._ref_key = key
            self._q_dirty = True
        return xv, self._xr, self._ur

    def _write_state(self, x: FloatArray) -> None:
        nx = self.problem.nx
        self._l[:nx] = x
        self._u[:nx] = x
        self._lu_dirty = True

    def _set_dynamics(self, A: FloatArray, B: FloatArray, c: FloatArray) -> None:
        """Write ``A_k``, ``B_k`` (one for all stages or one per stage) and offsets ``c_k``."""
        self.layout.write_dynamics(self._Ax, A, B)
        self._Ax_dirty = True
        self._write_offsets(c)

    def _cost(
        self, X: FloatArray, U: FloatArray, xr: FloatArray, ur: FloatArray, S: FloatArray | None = None
    ) -> tuple[float, FloatArray, FloatArray, FloatArray]:
        """Cost J (with the slack penalty of soft bounds) and half its gradients in X, U and S.

        ``S`` are the slacks (N, nx); None takes the plan's own bound violation.
        """
        pr = self.problem
        N = self.horizon
        dx = X - xr
        du = U - ur
        gx = dx @ pr.Q
        gx[N] = self._P_terminal @ dx[N]
        gu = du @ pr.R
        J = float((gx * dx).sum() + (gu * du).sum())
        soft = pr.soft
        if soft is None:
            return J, gx, gu, np.zeros((0, pr.nx))
        if S is None:
            S = pr.violation(X)
        J += soft.l1 * float(S.sum()) + soft.quadratic * float((S * S).sum())
        return J, gx, gu, 0.5 * soft.l1 + soft.quadratic * S

    def _setup_point(self) -> FloatArray:
        """State of the setup linearisation: ``model.nominal_state``, else the middle of the (finite) state bounds."""
        pr = self.problem
        mid = 0.5 * (np.where(np.isfinite(pr.x_min), pr.x_min, 0.0) + np.where(np.isfinite(pr.x_max), pr.x_max, 0.0))
        return np.asarray(getattr(self.model, "nominal_state", mid), dtype=np.float64)

    def _lyapunov_or_keep(self, A: FloatArray) -> FloatArray:
        """``P - A^T P A = Q`` for this step's ``A``; the weight in use if ``A`` is not Schur stable.

        A model linearised far from its data (a network outside its training range) can
        have an unstable Jacobian; the controller then keeps its previous terminal weight
        rather than fail mid-run.
        """
        try:
            return dlyap_terminal(A, self.problem.Q, q_definite=self._q_definite)
        except BoundsError:
            return self._P_terminal

    def _set_terminal(self, P: FloatArray) -> None:
        """Write a new terminal weight (values of the ``P`` matrix and the terminal part of ``q``)."""
        self._P_terminal = P
        self._Px[self.layout.P_idx] = P[self.layout.triu_x]
        self._Px_dirty = True
        self._qN_dirty = True

    def _write_offsets(self, c: FloatArray | None) -> None:
        """Write the offsets ``c_k`` (None keeps them) plus the disturbance into ``l, u``."""
        nx, N = self.problem.nx, self.horizon
        if c is not None:
            self._c[:] = c
        dyn = (self._c + self._d).reshape(-1)
        self._l[nx : nx + N * nx] = -dyn
        self._u[nx : nx + N * nx] = -dyn
        self._lu_dirty = True

    def _flush(self) -> None:
        """Send the changed numbers to OSQP (vectors, then matrix values: one refactorisation)."""
        pr = self.problem
        N = self.horizon
        backend = self._backend
        nx = pr.nx
        if self._q_dirty:  # references changed: the whole linear cost
            xr, ur = self._xr, self._ur
            # constant of the cost (stage part), to report the paper's objective from OSQP's
            if self._ref_const:  # one vector each, held over the horizon: write -Q x_r, -R u_r into views of q
                x0r, u0r = xr[0], ur[0]
                qx, qu = pr.Q @ x0r, pr.R @ u0r
                self._q_stage_x[:] = -qx
                self._q_stage_u[:] = -qu
                self._cost_const_stages = N * float(x0r @ qx + u0r @ qu)
            else:
                self.layout.linear_cost(self._q, xr, ur, self._P_terminal)
                self._cost_const_stages = float(((xr[:N] @ pr.Q) * xr[:N]).sum() + ((ur @ pr.R) * ur).sum())
            self._qN_dirty = True
        if self._qN_dirty:  # terminal weight (or references) changed: the terminal block only
            xN = self._xr[N]
            pxN = self._P_terminal @ xN
            self._q[N * nx : (N + 1) * nx] = -pxN
            self._cost_const = self._cost_const_stages + float(xN @ pxN)
            self._q_dirty = True
        if self._q_dirty or self._lu_dirty:
            backend.update(
                q=self._q if self._q_dirty else None,
                l=self._l if self._lu_dirty else None,
                u=self._u if self._lu_dirty else None,
            )
        if self._Px_dirty or self._Ax_dirty:
            backend.update(Px=self._Px if self._Px_dirty else None, Ax=self._Ax if self._Ax_dirty else None)
        self._q_dirty = self._qN_dirty = self._lu_dirty = self._Px_dirty = self._Ax_dirty = False

    # ---- results -----------------------------------------------------------------------
    def _finish(self, res: QPResult, x: FloatArray, xr: FloatArray, ur: FloatArray) -> Solution:
        pr = self.problem
        if res.acceptable:
            X, U = self.layout.split(res.x)
            X = X.copy()
            X[0] = x
            U = np.clip(U, pr.u_min, pr.u_max)
            status = SolveStatus.SOLVED if res.solved else SolveStatus.SOLVED_INACCURATE
            self._last = res
            self._last_U, self._last_X = U, X
            slack = float(np.maximum(self.layout.slacks(res.x), 0.0).max(initial=0.0))
        else:
            X, U = self._fallback_plan(x, ur)
            status = SolveStatus.FALLBACK
            self._last = None
            self._backend.cold_start()
            slack = float(pr.violation(X).max(initial=0.0))
        if status is SolveStatus.FALLBACK:
            obj = self._cost(X, U, xr, ur)[0]
        else:
            # OSQP minimises half the cost without its constant term
            obj = 2.0 * res.objective + self._cost_const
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
        X = np.empty((N + 1, pr.nx))
        X[0] = x
        for k in range(N):
            X[k + 1] = self.model.step(X[k], U[k]) + self._d  # type: ignore[attr-defined]
        self._last_U, self._last_X = U, X
        return X, U
