"""The NLMPC problem of :class:`convexmpc.NLMPC`, written with CasADi and solved by Ipopt.

Same optimal control problem, term by term:

- decision variables ``X`` (N+1 x 4) and ``U`` (N x 2), multiple shooting;
- ``x_0 = x`` (a parameter), ``x_{k+1} = F(x_k, u_k)`` with ``F`` one classical RK4 step
  of the Torricelli ODE over ``dt`` (the equations of :mod:`plants.quadruple_tank`, plain
  ``sqrt``: its regularisation below 1 mm never acts within the 0.2 m level bounds);
- cost ``Σ_{k<N} (x_k-xr_k)'Q(x_k-xr_k) + (u_k-ur_k)'R(u_k-ur_k) + (x_N-xr_N)'P(x_N-xr_N)``,
  ``Q = I``, ``R = 0.01 I``;
- ``P`` a parameter, set every step to ``dlyap_terminal(A, Q)`` with ``A`` the RK4 Jacobian
  at the measured state and the first input of the initial guess (the previous plan
  shifted; ``clip(u_ref)`` on the first step), exactly as NLMPC computes it;
- level bounds for ``k >= 1``, input bounds for every ``k``.

The NLP is built once (parameters ``x0``, ``xr``, ``ur``, ``P``); each step Ipopt is
warm-started (primal) from the previous solution shifted by one step.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.solution import Solution, SolveStatus
from convexmpc.control.terminal import dlyap_terminal

__all__ = ["IPOPT_OPTIONS", "CasadiNMPC", "rk4_step"]

FloatArray = NDArray[np.float64]

#: Ipopt options: tight tolerances (so the plan is the NLP optimum), silent.
IPOPT_OPTIONS: dict[str, object] = {
    "ipopt.tol": 1e-10,
    "ipopt.acceptable_tol": 1e-10,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
}

_STATUS = {
    "Solve_Succeeded": SolveStatus.SOLVED,
    "Solved_To_Acceptable_Level": SolveStatus.SOLVED_INACCURATE,
    "Maximum_Iterations_Exceeded": SolveStatus.MAX_ITER,
}


def rk4_step(plant: object, dt: float) -> ca.Function:
    """``F(x, u)``: one RK4 step of the Torricelli ODE over ``dt`` in CasADi symbols."""
    p = plant.params  # type: ignore[attr-defined]
    S, g = p.S, p.g
    a1, a2, a3, a4 = p.a
    ga, gb = p.gamma_a, p.gamma_b
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)

    def f(h: ca.SX) -> ca.SX:
        q1 = a1 * ca.sqrt(2 * g * h[0])
        q2 = a2 * ca.sqrt(2 * g * h[1])
        q3 = a3 * ca.sqrt(2 * g * h[2])
        q4 = a4 * ca.sqrt(2 * g * h[3])
        qa = u[0] / 3600.0
        qb = u[1] / 3600.0
        return ca.vertcat(
            (-q1 + q3 + ga * qa) / S,
            (-q2 + q4 + gb * qb) / S,
            (-q3 + (1 - gb) * qb) / S,
            (-q4 + (1 - ga) * qa) / S,
        )

    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return ca.Function("F", [x, u], [x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)], ["x", "u"], ["x_next"])


class CasadiNMPC:
    """NLMPC of the quadruple tank with CasADi (``nlpsol``) and Ipopt.

    Parameters
    ----------
    plant
        A :class:`plants.QuadrupleTank` (its parameters, ``dt``, bounds and
        ``jacobians`` for the terminal weight).
    horizon
        Prediction horizon N.
    ipopt_options
        Overrides of :data:`IPOPT_OPTIONS`.
    """

    def __init__(self, plant: object, horizon: int = 5, ipopt_options: dict[str, object] | None = None) -> None:
        self.plant = plant
        self.horizon = N = int(horizon)
        nx, nu = 4, 2
        self.nx, self.nu = nx, nu
        self.Q = np.eye(nx)
        self.R = 0.01 * np.eye(nu)
        self.x_min = np.asarray(plant.x_min, dtype=np.float64)  # type: ignore[attr-defined]
        self.x_max = np.asarray(plant.x_max, dtype=np.float64)  # type: ignore[attr-defined]
        self.u_min = np.asarray(plant.u_min, dtype=np.float64)  # type: ignore[attr-defined]
        self.u_max = np.asarray(plant.u_max, dtype=np.float64)  # type: ignore[attr-defined]
        F = rk4_step(plant, float(plant.dt))  # type: ignore[attr-defined]

        # decision vector w = [vec(X) row by row, vec(U) row by row]
        X = ca.SX.sym("X", nx, N + 1)  # column k is x_k
        U = ca.SX.sym("U", nu, N)
        x0 = ca.SX.sym("x0", nx)
        xr = ca.SX.sym("xr", nx, N + 1)
        ur = ca.SX.sym("ur", nu, N)
        P = ca.SX.sym("P", nx, nx)
        Q = ca.DM(self.Q)
        R = ca.DM(self.R)
        J = 0
        g = [X[:, 0] - x0]
        for k in range(N):
            dx = X[:, k] - xr[:, k]
            du = U[:, k] - ur[:, k]
            J += ca.bilin(Q, dx, dx) + ca.bilin(R, du, du)
            g.append(F(X[:, k], U[:, k]) - X[:, k + 1])
        dN = X[:, N] - xr[:, N]
        J += ca.bilin(P, dN, dN)
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        p = ca.vertcat(x0, ca.vec(xr), ca.vec(ur), ca.vec(P))
        opts = dict(IPOPT_OPTIONS)
        opts.update(ipopt_options or {})
        self.solver = ca.nlpsol("casadi_nmpc", "ipopt", {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}, opts)

        inf = np.inf
        lbx_X = np.tile(self.x_min, (N + 1, 1))
        ubx_X = np.tile(self.x_max, (N + 1, 1))
        lbx_X[0], ubx_X[0] = -inf, inf  # x_0 is fixed by the equality x_0 = x
        self._lbx = np.concatenate([lbx_X.ravel(), np.tile(self.u_min, N)])
        self._ubx = np.concatenate([ubx_X.ravel(), np.tile(self.u_max, N)])
        self._g0 = np.zeros((N + 1) * nx)
        self._nX = (N + 1) * nx
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan: the next step starts from the held state and ``clip(u_ref)``."""
        self._last_X: FloatArray | None = None
        self._last_U: FloatArray | None = None

    def _references(self, x_ref: ArrayLike, u_ref: ArrayLike) -> tuple[FloatArray, FloatArray]:
        N = self.horizon
        xr = np.broadcast_to(np.asarray(x_ref, dtype=np.float64), (N + 1, self.nx))
        ur = np.broadcast_to(np.asarray(u_ref, dtype=np.float64), (N, self.nu))
        return xr, ur

    def step(self, x: ArrayLike, x_ref: ArrayLike, u_ref: ArrayLike) -> Solution:
        """Solve the NLP from the measured state ``x`` (references constant or per stage).

        ``Solution.iterations`` are Ipopt iterations, ``solve_time`` the wall time of the
        ``nlpsol`` call (CasADi's argument handling included).
        """
        N, nx, nu = self.horizon, self.nx, self.nu
        xv = np.asarray(x, dtype=np.float64).reshape(nx)
        xr, ur = self._references(x_ref, u_ref)
        if self._last_X is not None and self._last_U is not None:
            Xg = np.concatenate([self._last_X[1:], self._last_X[-1:]], axis=0)
            Ug = np.concatenate([self._last_U[1:], self._last_U[-1:]], axis=0)
        else:
            Xg = np.tile(xv, (N + 1, 1))
            Ug = np.clip(ur, self.u_min, self.u_max)
        Xg[0] = xv
        A, _ = self.plant.jacobians(xv, Ug[0])  # type: ignore[attr-defined]
        P = dlyap_terminal(A, self.Q)
        # CasADi vec() is column-major: columns of X (nx x N+1) are the states, so X.T.ravel()
        p = np.concatenate([xv, xr.ravel(), ur.ravel(), P.T.ravel()])
        w0 = np.concatenate([Xg.ravel(), Ug.ravel()])
        t0 = time.perf_counter()
        res = self.solver(x0=w0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._g0, ubg=self._g0)
        t_solve = time.perf_counter() - t0
        stats = self.solver.stats()
        status = _STATUS.get(stats["return_status"], SolveStatus.FALLBACK)
        w = np.asarray(res["x"]).ravel()
        if status is SolveStatus.FALLBACK:
            X, U = Xg, np.clip(Ug, self.u_min, self.u_max)
        else:
            X = w[: self._nX].reshape(N + 1, nx).copy()
            X[0] = xv
            U = np.clip(w[self._nX :].reshape(N, nu), self.u_min, self.u_max)
        self._last_X, self._last_U = X, U
        return Solution(
            u=U[0].copy(),
            X=X,
            U=U,
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            solve_time=t_solve,
            qp_status=str(stats["return_status"]),
            objective=float(res["f"]),
        )
