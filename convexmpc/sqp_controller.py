"""The SQP controller (see :mod:`convexmpc.sqp` for the method) and NLMPC."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.osqp_backend import OSQPSettings, QPResult
from convexmpc.problem import SoftConstraints
from convexmpc.qp_controller import SparseQPController, WarmStart
from convexmpc.solution import Solution, SolveStatus
from convexmpc.sqp import Multipliers, SQPSettings
from convexmpc.terminal import terminal_weight_for
from plants.linearization import steady_input
from plants.protocol import step_and_jacobians

__all__ = ["NLMPC", "SQPController"]

FloatArray = NDArray[np.float64]


class SQPController(SparseQPController):
    """Nonlinear MPC by Gauss-Newton SQP on the sparse QP (model-agnostic).

    Parameters
    ----------
    model
        Any :class:`plants.protocol.Model`; only ``step`` and ``jacobians`` are used.
    horizon, Q, R
        As :class:`~convexmpc.LMPC` (paper defaults N = 5, Q = I, R = 0.01 I).
    P
        Fixed terminal weight; default None: every control step, ``P - A^T P A = Q`` with
        ``A = d step/dx`` at the measured state and the first input of the initial guess
        (the previous plan shifted), as the paper does for NLMPC.  Where that ``A`` is not
        Schur stable the previous weight is kept (at setup: the Riccati solution).
    sqp
        Iteration settings (:class:`~convexmpc.sqp.SQPSettings`; ``SQPSettings.rti()`` for
        one iteration per control step).
    settings
        OSQP settings of the QP subproblems.
    warm_start
        Warm start of the first QP of a step: ``"shift"`` (default), ``"previous"``,
        ``"none"``; later QPs of the same step start from the previous QP's solution.
    soft
        Soft state bounds (default :class:`~convexmpc.problem.SoftConstraints`: exact
        l1 + quadratic penalty on slack variables); None for hard state bounds.  The
        slacks are iterated with the states and inputs and their penalty is part of the
        merit function.
    """

    def __init__(
        self,
        model: object,
        horizon: int = 5,
        Q: ArrayLike | None = None,
        R: ArrayLike | None = None,
        P: ArrayLike | None = None,
        *,
        sqp: SQPSettings | None = None,
        settings: OSQPSettings | None = None,
        warm_start: WarmStart = "shift",
        soft: SoftConstraints | None = SoftConstraints(),  # noqa: B008 - frozen, immutable default
    ) -> None:
        if sqp is not None and not isinstance(sqp, SQPSettings):
            raise ConfigurationError(f"sqp: expected an SQPSettings instance or None, got {type(sqp).__name__}")
        self.sqp_settings = sqp or SQPSettings()
        self._P_arg = P
        super().__init__(model, horizon, Q, R, settings, warm_start, soft)
        self._P_fixed = None if P is None else self.problem.check_terminal(P)
        pat = self.layout.P_pattern
        cols = np.repeat(np.arange(pat.shape[1]), np.diff(pat.indptr))
        self._diag_pos = np.flatnonzero(pat.indices == cols)  # data positions of P's diagonal, by column

    # ---- setup -----------------------------------------------------------------------
    def _initial_dynamics(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        pr = self.problem
        x0 = self._setup_point()
        u0 = steady_input(self.model, x0)  # type: ignore[arg-type]
        xn, A, B = step_and_jacobians(self.model, x0, u0)  # type: ignore[arg-type]
        c = xn - A @ x0 - B @ u0
        P = terminal_weight_for(A, B, pr.Q, pr.R) if self._P_arg is None else np.asarray(self._P_arg, dtype=np.float64)
        return A, B, c, P

    def multipliers(self) -> Multipliers | None:
        """Multipliers of the last accepted QP (None before the first step or after a fallback)."""
        if self._last is None:
            return None
        nx, nu, N = self.problem.nx, self.problem.nu, self.horizon
        y = 2.0 * self._last.y  # OSQP minimises J / 2
        off = nx + N * nx
        states = y[off : off + (N + 1) * nx].reshape(N + 1, nx).copy()
        ns = self.layout.n_slack
        if ns:  # soft bounds: the upper bound is a row of its own
            states[1:] += y[y.size - ns :].reshape(N, nx)
        return Multipliers(
            initial=y[:nx].copy(),
            dynamics=y[nx:off].reshape(N, nx).copy(),
            states=states,
            inputs=y[off + (N + 1) * nx : off + (N + 1) * nx + N * nu].reshape(N, nu).copy(),
        )

    # ---- the step ----------------------------------------------------------------------
    def step(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike) -> Solution:
        """Solve the nonlinear MPC problem from the measured state ``x`` (see :mod:`convexmpc.sqp`).

        Parameters and result as :meth:`convexmpc.LMPC.step`; ``Solution.sqp_iterations``
        counts the QPs solved, ``Solution.iterations`` their OSQP iterations.
        """
        xv, xr, ur = self._read_inputs(x, x_ref, u_ref)
        pr = self.problem
        N = self.horizon
        s = self.sqp_settings
        model = self.model
        # initial guess: the previous plan shifted one step (multiple shooting), else hold x
        if self._last_X is not None and self._last_U is not None:
            Xg = np.concatenate([self._last_X[1:], self._last_X[-1:]], axis=0)
            Ug = np.concatenate([self._last_U[1:], self._last_U[-1:]], axis=0)
        else:
            Xg = np.tile(xv, (N + 1, 1))
            Ug = np.clip(ur, pr.u_min, pr.u_max).copy()
        Xg[0] = xv
        # slacks of soft bounds, feasible for the guess (none for hard bounds)
        Sg = pr.violation(Xg) if pr.soft is not None else np.zeros((0, pr.nx))
        self._write_state(xv)

        total_iter = 0
        total_time = 0.0
        status = SolveStatus.MAX_ITER
        res: QPResult | None = None
        mu = 0.0
        n_qp = 0
        nx = pr.nx
        cost_here: tuple[float, FloatArray, FloatArray, FloatArray] | None = None  # cost, gradients at the iterate
        damping = 0.0  # Levenberg-Marquardt weight of the proximal term (0: plain Gauss-Newton QP)
        damped = False  # the QP in OSQP holds the proximal term
        # linearisation at the current iterate (recomputed only when a backtracked step was taken)
        d = self._d

        def lin_at(X: FloatArray, U: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
            f, Aj, Bj = step_and_jacobians(model, X, U)  # type: ignore[arg-type]
            return f + d, Aj, Bj  # the prediction model is f + d (zero unless offset-free)

        lin: tuple[FloatArray, FloatArray, FloatArray] | None = lin_at(Xg[:-1], Ug)
        for it in range(s.max_iter):
            if lin is None:
                lin = lin_at(Xg[:-1], Ug)
            fk, A, B = lin
            c = fk - d - np.einsum("kij,kj->ki", A, Xg[:-1]) - np.einsum("kij,kj->ki", B, Ug)
            self._set_dynamics(A, B, c)
            if it == 0:
                self._set_terminal(self._P_fixed if self._P_fixed is not None else self._lyapunov_or_keep(A[0]))
            self._flush()
            if damping > 0.0:
                # proximal term damping/2 |z - z_bar|^2 (OSQP units): shorter steps where the
                # Gauss-Newton model over-reaches; it vanishes at a fixed point
                z_bar = np.concatenate([Xg.ravel(), Ug.ravel(), Sg.ravel()])
                Px = self._Px.copy()
                Px[self._diag_pos] += damping
                self._backend.update(Px=Px, q=self._q - damping * z_bar)
                damped = True
            elif damped:
                self._backend.update(Px=self._Px, q=self._q)
                damped = False
            if it == 0:
                if self.warm_start_mode == "shift" and self._last is not None:
                    self._backend.warm_start(self._last.x[self.layout.shift_z], self._last.y[self.layout.shift_y])
                elif self.warm_start_mode == "none":
                    self._backend.cold_start()
            res = self._solve_qp()
            n_qp += 1
            total_iter += res.iterations
            total_time += res.solve_time
            if not res.acceptable:
                if it == 0:  # the first QP failed: the documented fallback of every controller
                    return self._finish(res, xv, xr, ur)
                status = SolveStatus.SOLVED_INACCURATE
                break
            self._last = res
            Xq, Uq = self.layout.split(res.x)
            dX = Xq - Xg
            dX[0] = 0.0
            dU = Uq - Ug
            dS = self.layout.slacks(res.x) - Sg
            last = it == s.max_iter - 1
            if s.max_iter == 1 and not s.line_search:  # real-time iteration: one full step
                Xg, Ug, Sg = Xg + dX, Ug + dU, Sg + dS
                status = SolveStatus.SOLVED if res.solved else SolveStatus.SOLVED_INACCURATE
                break
            # the full step, linearised there: needed by the merit function and by the next QP
            Xt, Ut, St = Xg + dX, Ug + dU, Sg + dS
            lin_t = lin_at(Xt[:-1], Ut)
            alpha = 1.0
            if s.line_search:
                lam = np.abs(res.y[nx : nx + N * nx]).max(initial=0.0) * 2.0
                mu = max(mu, 1.5 * lam + 1e-6)
                defect0 = np.abs(Xg[1:] - fk).sum()
                if cost_here is None:
                    cost_here = self._cost(Xg, Ug, xr, ur, Sg)
                j0, gx, gu, gs = cost_here
                phi0 = j0 + mu * defect0
                dphi = 2.0 * ((gx * dX).sum() + (gu * dU).sum() + (gs * dS).sum()) - mu * defect0
                ft = lin_t[0]
                while True:
                    cost_t = self._cost(Xt, Ut, xr, ur, St)
                    phit = cost_t[0] + mu * np.abs(Xt[1:] - ft).sum()
                    if dphi >= 0 or phit <= phi0 + s.armijo * alpha * dphi or alpha <= s.min_alpha:
                        break
                    alpha *= 0.5
                    Xt, Ut, St = Xg + alpha * dX, Ug + alpha * dU, Sg + alpha * dS
                    ft = model.step(Xt[:-1], Ut) + d  # type: ignore[attr-defined]
                cost_here = cost_t  # the cost and its gradient at the accepted point
            Xg, Ug, Sg = Xt, Ut, St
            used = damping
            damping = damping / 4.0 if alpha == 1.0 else max(4.0 * damping, s.damping)
            if damping < 1e-3 * s.damping:
                damping = 0.0
            if alpha == 1.0 and used == 0.0:
                lin = lin_t
                # KKT of the NLP at the new iterate with the QP's multipliers: the QP's own
                # KKT hold exactly there, so the residual is the change of the Jacobians
                # times the dynamics multipliers, plus the dynamics defect.
                fn, An, Bn = lin_t
                y = 2.0 * res.y[nx : nx + N * nx].reshape(N, nx)
                stat = max(
                    np.abs(np.einsum("kij,ki->kj", An[1:] - A[1:], y[1:])).max(initial=0.0),
                    np.abs(np.einsum("kij,ki->kj", Bn - B, y)).max(),
                )
                defect = np.abs(Xg[1:] - fn).max()
                if defect < s.tol_defect and stat < s.tol_kkt:
                    status = SolveStatus.SOLVED
                    break
            else:
                lin = None
                defect = np.abs(Xg[1:] - ft).max()
            step_norm = alpha * max(np.abs(dX).max(), np.abs(dU).max())
            if step_norm < s.tol_step and defect < s.tol_defect:
                status = SolveStatus.SOLVED
                break
            if last:
                break
        if damped:  # leave the undamped QP in OSQP for the next step
            self._backend.update(Px=self._Px, q=self._q)
        if res is None:  # pragma: no cover - max_iter >= 1 guarantees a solve
            raise ConfigurationError("sqp.max_iter: no QP was solved")
        U = np.clip(Ug, pr.u_min, pr.u_max)
        X = Xg
        self._last_X, self._last_U = X, U
        Sg = np.maximum(Sg, 0.0)
        obj = self._cost(X, U, xr, ur, Sg)[0]
        return Solution(
            u=U[0].copy(),
            X=X,
            U=U,
            status=status,
            iterations=total_iter,
            solve_time=total_time,
            qp_status=res.description,
            objective=obj,
            sqp_iterations=n_qp,
            max_slack=float(pr.violation(X).max(initial=0.0)),
        )


class NLMPC(SQPController):
    """Nonlinear MPC (paper implementation 3): SQP on the model's own discrete step.

    For :class:`plants.QuadrupleTank` that step is the RK4 discretisation of the
    Torricelli ODE with analytic Jacobians of the RK4 map.  Everything else is
    :class:`SQPController`; the network MPC uses the same core with the network as model.
    """
