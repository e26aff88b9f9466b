r"""An independent CasADi + Ipopt oracle for the NLP that :class:`convexmpc.NLMPC` solves.

The nonlinear program (the docstring of :mod:`convexmpc.control.sqp`), written out term
by term with CasADi and solved by Ipopt to ``tol = 1e-10``:

- decision variables ``X`` ``(N+1, nx)`` and ``U`` ``(N, nu)`` (multiple shooting), plus
  slacks ``S`` ``(N, nx)`` when the state bounds are soft;
- ``x_0 = x`` (a parameter), ``x_{k+1} = F(x_k, u_k)`` with ``F`` classical Runge-Kutta 4
  with ``substeps`` sub-steps of the CasADi ODE ``f(x, u)`` under the constant input --
  the scheme of :meth:`convexmpc.model.RK4Model.step` (and :meth:`plants.QuadrupleTank.step`)
  operation for operation;
- cost ``Σ_{k<N} (y_k-yr_k)'Q(y_k-yr_k) + (u_k-ur_k)'R(u_k-ur_k) + (x_N-xr_N)'P(x_N-xr_N)``
  with ``y = C x`` (``C = I`` by default), a fixed terminal weight ``P``; with outputs the
  terminal reference is a separate parameter ``x_terminal`` (NLMPC uses its steady target);
- state bounds for ``k >= 1``, input bounds for every ``k``; hard, or soft as NLMPC's
  :class:`~convexmpc.SoftConstraints` (``x_min - s_k <= x_k <= x_max + s_k``, ``s_k >= 0``,
  cost ``+ l1's_k + s_k' diag(q) s_k`` with the absolute weights ``problem.state_l1`` and
  ``problem.state_quadratic``).

It shares no code with convexmpc's SQP: only the model's parameters are the same.  The
primal warm start is the previous solution shifted by one stage (the last stage
repeated), as NLMPC's ``warm_start="shift"``; without one, ``x`` held and ``clip(u_ref)``.

:func:`closed_loop` runs the oracle in closed loop on a model's own ``step`` so that its
trajectory can be compared step by step with NLMPC's on the same model.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["IPOPT_OPTIONS", "NLPOracle", "OracleStats", "closed_loop", "rk4_function"]

FloatArray = NDArray[np.float64]

#: Ipopt options: tight tolerances (the plan is the NLP optimum), silent.
IPOPT_OPTIONS: dict[str, object] = {
    "ipopt.tol": 1e-10,
    "ipopt.acceptable_tol": 1e-10,
    "ipopt.acceptable_iter": 0,
    "ipopt.max_iter": 3000,
    "ipopt.bound_relax_factor": 0.0,  # the default 1e-8 lets slacks go negative: a cost below the optimum
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
}


def rk4_function(ode: ca.Function, nx: int, nu: int, dt: float, substeps: int = 1) -> ca.Function:
    """``F(x, u)``: ``substeps`` classical RK4 steps of ``ode`` over ``dt`` (as :meth:`RK4Model.step`)."""
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = ode(xk, u)
        k2 = ode(xk + 0.5 * h * k1, u)
        k3 = ode(xk + 0.5 * h * k2, u)
        k4 = ode(xk + h * k3, u)
        xk = xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])


@dataclass
class OracleStats:
    """What one Ipopt solve reports."""

    iterations: int
    wall_time: float  # seconds in the nlpsol call (CasADi argument handling included)
    return_status: str
    success: bool
    objective: float
    max_defect: float  # largest |x_{k+1} - F(x_k, u_k)| at the solution
    extra: dict[str, Any] = field(default_factory=dict)


class NLPOracle:
    """The NLMPC nonlinear program in CasADi, solved by Ipopt.

    Parameters
    ----------
    ode
        ``f(x, u) -> dx/dt`` as a :class:`casadi.Function` (column vectors ``nx``, ``nu``).
    nx, nu, dt, substeps
        Dimensions, sampling period and RK4 sub-steps (those of the convexmpc model).
    horizon
        N.
    Q, R, P
        Stage weights (``Q`` on the outputs, ``(ny, ny)``; diagonals allowed) and the
        terminal weight ``(nx, nx)`` (an NLP parameter: :meth:`solve` may override it).
    x_min, x_max, u_min, u_max
        Bounds (``±inf`` allowed for the states).
    outputs
        ``C`` ``(ny, nx)``; None for every state.
    soft
        None for hard state bounds, or ``(l1, quadratic)`` absolute per-state weights.
    ipopt_options
        Overrides of :data:`IPOPT_OPTIONS`.
    """

    def __init__(
        self,
        ode: ca.Function,
        nx: int,
        nu: int,
        dt: float,
        horizon: int,
        Q: ArrayLike,
        R: ArrayLike,
        P: ArrayLike,
        x_min: ArrayLike,
        x_max: ArrayLike,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        substeps: int = 1,
        outputs: ArrayLike | None = None,
        soft: tuple[ArrayLike, ArrayLike] | None = None,
        ipopt_options: dict[str, object] | None = None,
    ) -> None:
        self.nx, self.nu, self.horizon = nx, nu, N = int(nx), int(nu), int(horizon)
        self.dt, self.substeps = float(dt), int(substeps)
        self.C = np.eye(nx) if outputs is None else np.atleast_2d(np.asarray(outputs, dtype=np.float64))
        self.identity_outputs = outputs is None
        ny = self.ny = self.C.shape[0]
        self.Q = _weight(Q, ny)
        self.R = _weight(R, nu)
        self.P = _weight(P, nx)
        self.x_min = np.broadcast_to(np.asarray(x_min, dtype=np.float64), (nx,)).copy()
        self.x_max = np.broadcast_to(np.asarray(x_max, dtype=np.float64), (nx,)).copy()
        self.u_min = np.broadcast_to(np.asarray(u_min, dtype=np.float64), (nu,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (nu,)).copy()
        self.F = rk4_function(ode, nx, nu, dt, substeps)
        self.soft = soft is not None

        X = ca.SX.sym("X", nx, N + 1)  # column k is x_k
        U = ca.SX.sym("U", nu, N)
        x0 = ca.SX.sym("x0", nx)
        yr = ca.SX.sym("yr", ny, N)
        xN = ca.SX.sym("xN", nx)
        ur = ca.SX.sym("ur", nu, N)
        Pp = ca.SX.sym("P", nx, nx)  # a parameter (default self.P), so a per-step weight can be mirrored
        Qd, Rd, Cd = ca.DM(self.Q), ca.DM(self.R), ca.DM(self.C)
        J = 0
        g = [X[:, 0] - x0]
        for k in range(N):
            ey = ca.mtimes(Cd, X[:, k]) - yr[:, k]
            eu = U[:, k] - ur[:, k]
            J += ca.bilin(Qd, ey, ey) + ca.bilin(Rd, eu, eu)
            g.append(self.F(X[:, k], U[:, k]) - X[:, k + 1])
        eN = X[:, N] - xN
        J += ca.bilin(Pp, eN, eN)
        w = [ca.vec(X), ca.vec(U)]
        lbg = [np.zeros((N + 1) * nx)]
        ubg = [np.zeros((N + 1) * nx)]
        inf = np.inf
        lbx_X = np.tile(self.x_min, (N + 1, 1))
        ubx_X = np.tile(self.x_max, (N + 1, 1))
        lbx_X[0], ubx_X[0] = -inf, inf  # x_0 is fixed by the equality x_0 = x
        lbw = [lbx_X.ravel(), np.tile(self.u_min, N)]
        ubw = [ubx_X.ravel(), np.tile(self.u_max, N)]
        if soft is not None:
            l1 = np.broadcast_to(np.asarray(soft[0], dtype=np.float64), (nx,))
            qd = np.broadcast_to(np.asarray(soft[1], dtype=np.float64), (nx,))
            self.soft_l1, self.soft_q = l1.copy(), qd.copy()
            S = ca.SX.sym("S", nx, N)  # column k-1 softens x_k
            for k in range(N):
                s = S[:, k]
                J += ca.dot(ca.DM(l1), s) + ca.dot(ca.DM(qd), s * s)
                g.append(X[:, k + 1] + s)  # >= x_min
                g.append(X[:, k + 1] - s)  # <= x_max
                lbg += [self.x_min, np.full(nx, -inf)]
                ubg += [np.full(nx, inf), self.x_max]
            w.append(ca.vec(S))
            lbw = [np.full((N + 1) * nx, -inf), np.tile(self.u_min, N), np.zeros(N * nx)]
            ubw = [np.full((N + 1) * nx, inf), np.tile(self.u_max, N), np.full(N * nx, inf)]
        p = ca.vertcat(x0, ca.vec(yr), xN, ca.vec(ur), ca.vec(Pp))
        opts = dict(IPOPT_OPTIONS)
        opts.update(ipopt_options or {})
        self.solver = ca.nlpsol("nlp_oracle", "ipopt", {"x": ca.vertcat(*w), "p": p, "f": J, "g": ca.vertcat(*g)}, opts)
        self._lbw, self._ubw = np.concatenate(lbw), np.concatenate(ubw)
        self._lbg, self._ubg = np.concatenate(lbg), np.concatenate(ubg)
        self._nX, self._nU = (N + 1) * nx, N * nu
        self.reset()

    # ---- construction from a convexmpc model and controller ---------------------------------
    @classmethod
    def for_model(
        cls,
        model: Any,
        ode: ca.Function,
        horizon: int,
        Q: ArrayLike,
        R: ArrayLike,
        P: ArrayLike,
        *,
        substeps: int | None = None,
        **kwargs: Any,
    ) -> NLPOracle:
        """The oracle for ``model`` (its ``dt``, ``substeps`` and bounds unless given in ``kwargs``)."""
        bounds = {name: kwargs.pop(name, getattr(model, name)) for name in ("x_min", "x_max", "u_min", "u_max")}
        return cls(
            ode,
            int(model.nx),
            int(model.nu),
            float(model.dt),
            horizon,
            Q,
            R,
            P,
            substeps=int(getattr(model, "substeps", 1) if substeps is None else substeps),
            **bounds,
            **kwargs,
        )

    @classmethod
    def for_controller(cls, ctrl: Any, ode: ca.Function, **kwargs: Any) -> NLPOracle:
        """The oracle of an NLMPC ``ctrl`` built with a fixed ``P=``: same weights, bounds and softening."""
        pr = ctrl.problem
        P = ctrl.terminal_weight
        soft = (pr.state_l1, pr.state_quadratic) if pr.soft is not None else None
        return cls.for_model(
            ctrl.model,
            ode,
            pr.horizon,
            pr.Q,
            pr.R,
            P,
            x_min=pr.x_min,
            x_max=pr.x_max,
            u_min=pr.u_min,
            u_max=pr.u_max,
            outputs=None if pr.identity_outputs else pr.C,
            soft=soft,
            **kwargs,
        )

    # ---- solving --------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution (the next :meth:`step` starts cold)."""
        self._last: tuple[FloatArray, FloatArray] | None = None

    def _refs(self, xr: ArrayLike, ur: ArrayLike, x_terminal: ArrayLike | None) -> tuple[FloatArray, FloatArray, FloatArray]:
        N = self.horizon
        yr = np.asarray(xr, dtype=np.float64)
        if yr.ndim == 1:
            yr = np.broadcast_to(yr, (N + 1 if self.identity_outputs else N, yr.size))
        if x_terminal is None:
            if not self.identity_outputs:
                raise ValueError("x_terminal: required with outputs (the terminal cost is on the state)")
            x_terminal = yr[N] if yr.shape[0] > N else yr[-1]
        urr = np.broadcast_to(np.asarray(ur, dtype=np.float64), (N, self.nu))
        return np.ascontiguousarray(yr[:N]), np.asarray(x_terminal, dtype=np.float64).reshape(self.nx), urr

    def solve(
        self,
        x: ArrayLike,
        xr: ArrayLike,
        ur: ArrayLike,
        warm: tuple[FloatArray, FloatArray] | None = None,
        *,
        x_terminal: ArrayLike | None = None,
        P: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray, OracleStats]:
        """Solve from ``x`` for references ``xr`` (``(nx,)`` / ``(N+1, nx)``; outputs ``(ny,)`` / ``(N, ny)``) and ``ur``.

        ``warm = (X, U)`` is used as Ipopt's primal start as given (``X[0]`` replaced by
        ``x``); None: ``x`` held and ``clip(u_ref)``.  ``P`` overrides the terminal weight
        for this solve.  Returns ``(X, U, stats)``.
        """
        N, nx, nu = self.horizon, self.nx, self.nu
        xv = np.asarray(x, dtype=np.float64).reshape(nx)
        yr, xN, urr = self._refs(xr, ur, x_terminal)
        if warm is None:
            Xg = np.tile(xv, (N + 1, 1))
            Ug = np.clip(urr, self.u_min, self.u_max)
        else:
            Xg = np.array(warm[0], dtype=np.float64).reshape(N + 1, nx)
            Ug = np.array(warm[1], dtype=np.float64).reshape(N, nu)
        Xg[0] = xv
        w0 = [Xg.ravel(), Ug.ravel()]
        if self.soft:
            w0.append(np.maximum(0.0, np.maximum(self.x_min - Xg[1:], Xg[1:] - self.x_max)).ravel())
        # CasADi's vec() is column-major: column k of the (nx, N+1) X is x_k, so X.ravel() row-major
        Pm = self.P if P is None else _weight(P, nx)
        p = np.concatenate([xv, yr.ravel(), xN, urr.ravel(), Pm.T.ravel()])
        t0 = time.perf_counter()
        res = self.solver(x0=np.concatenate(w0), p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        wall = time.perf_counter() - t0
        st = self.solver.stats()
        wv = np.asarray(res["x"]).ravel()
        X = wv[: self._nX].reshape(N + 1, nx).copy()
        U = wv[self._nX : self._nX + self._nU].reshape(N, nu).copy()
        Xn = np.asarray(self.F.map(N)(X[:-1].T, U.T)).T
        stats = OracleStats(
            iterations=int(st.get("iter_count", -1)),
            wall_time=wall,
            return_status=str(st["return_status"]),
            success=bool(st["success"]),
            objective=float(res["f"]),
            max_defect=float(np.abs(Xn - X[1:]).max()),
            extra={"max_slack": float(wv[self._nX + self._nU :].max(initial=0.0))},
        )
        return X, U, stats

    def step(
        self, x: ArrayLike, xr: ArrayLike, ur: ArrayLike, *, x_terminal: ArrayLike | None = None, P: ArrayLike | None = None
    ) -> tuple[FloatArray, FloatArray, OracleStats]:
        """:meth:`solve` warm-started from the previous :meth:`step`'s solution shifted one stage."""
        warm = None
        if self._last is not None:
            Xl, Ul = self._last
            warm = (np.concatenate([Xl[1:], Xl[-1:]]), np.concatenate([Ul[1:], Ul[-1:]]))
        X, U, stats = self.solve(x, xr, ur, warm, x_terminal=x_terminal, P=P)
        self._last = (X, U)
        return X, U, stats

    def cost(
        self,
        X: FloatArray,
        U: FloatArray,
        xr: ArrayLike,
        ur: ArrayLike,
        *,
        x_terminal: ArrayLike | None = None,
        P: ArrayLike | None = None,
    ) -> float:
        """The NLP cost of a plan (the slack part at the plan's least slacks)."""
        N = self.horizon
        yr, xN, urr = self._refs(xr, ur, x_terminal)
        ey = X[:N] @ self.C.T - yr
        eu = U - urr
        eN = X[N] - xN
        Pm = self.P if P is None else _weight(P, self.nx)
        J = float(np.einsum("ki,ij,kj->", ey, self.Q, ey) + np.einsum("ki,ij,kj->", eu, self.R, eu) + eN @ Pm @ eN)
        if self.soft:
            s = np.maximum(0.0, np.maximum(self.x_min - X[1:], X[1:] - self.x_max))
            J += float((s @ self.soft_l1).sum() + (s * s @ self.soft_q).sum())
        return J

    def defect(self, X: FloatArray, U: FloatArray) -> float:
        """Largest dynamics defect ``|x_{k+1} - F(x_k, u_k)|`` of a plan (with this oracle's ``F``)."""
        Xn = np.asarray(self.F.map(self.horizon)(np.asarray(X)[:-1].T, np.asarray(U).T)).T
        return float(np.abs(Xn - np.asarray(X)[1:]).max())


@dataclass
class OracleLoop:
    """A closed loop of the oracle: states ``x`` ``(n+1, nx)``, inputs ``u`` ``(n, nu)``, per-step stats."""

    x: FloatArray
    u: FloatArray
    stats: list[OracleStats]


def closed_loop(
    oracle: NLPOracle,
    model: Any,
    x0: ArrayLike,
    refs_per_step: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    step: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
) -> OracleLoop:
    """Run the oracle in closed loop on ``model.step`` (or ``step``), one ``(x_ref, u_ref)`` per step.

    The oracle is reset first and warm-started by shifting afterwards; the applied input is
    ``U[0]`` clipped to the input bounds (Ipopt keeps it inside already, to its tolerance).
    """
    f = step or model.step
    oracle.reset()
    x = np.asarray(x0, dtype=np.float64).copy()
    xs = [x]
    us = []
    stats = []
    for xr, ur in refs_per_step:
        _, U, st = oracle.step(x, xr, ur)
        u = np.clip(U[0], oracle.u_min, oracle.u_max)
        us.append(u)
        stats.append(st)
        x = np.asarray(f(x, u), dtype=np.float64)
        xs.append(x)
    return OracleLoop(np.array(xs), np.array(us), stats)


def _weight(W: ArrayLike, n: int) -> FloatArray:
    arr = np.asarray(W, dtype=np.float64)
    if arr.ndim <= 1:
        arr = np.diag(np.broadcast_to(arr, (n,)))
    if arr.shape != (n, n):
        raise ValueError(f"weight: expected ({n}, {n}) or a diagonal, got {arr.shape}")
    return 0.5 * (arr + arr.T)
