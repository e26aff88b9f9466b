"""LTV-MPC and the SQP core (NLMPC, SQPController) against independent oracles.

Oracles used below, none of them our own numbers:

- the KKT conditions of the nonlinear program, with the constraint Jacobians taken by
  central finite differences of ``model.step`` (never ``model.jacobians``);
- the same nonlinear program written here from scratch and solved by scipy's SLSQP
  (single shooting, finite-difference sensitivities) and by CasADi + Ipopt (multiple
  shooting on the Torricelli RK4 written out symbolically from the paper's Table 1);
- a freshly built LMPC (the QP set up from scratch) for LTV-MPC's in-place updates, and
  ``control.dlyap`` for the terminal weights;
- closed-loop behaviour on the Torricelli plant itself (an exact model: the steady-state
  error of a converged NLMPC must vanish) and on a Van der Pol oscillator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import minimize

from convexmpc import (
    LMPC,
    LTVMPC,
    NLMPC,
    ConfigurationError,
    Schedule,
    SolveStatus,
    SQPController,
    SQPSettings,
    simulate,
)
from convexmpc.errors import BoundsError
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from plants import QuadrupleTank

N = 5
NX, NU = 4, 2
Q_W = np.eye(NX)  # paper weights, written out again (the NLP oracle must not borrow them)
R_W = 0.01 * np.eye(NU)
PLANT = QuadrupleTank()
X_MIN = np.array([0.2, 0.2, 0.2, 0.2])  # Table 1
X_MAX = np.array([1.36, 1.36, 1.30, 1.30])
U_MIN = np.array([0.0, 0.0])
U_MAX = np.array([3.26, 4.0])
FD_H = 1e-6


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def fd_jacobians(step, x: np.ndarray, u: np.ndarray, h: float = FD_H) -> tuple[np.ndarray, np.ndarray]:
    """Central finite differences of ``step`` at one point (no use of model.jacobians)."""
    nx, nu = x.size, u.size
    ex = np.eye(nx) * h
    eu = np.eye(nu) * h
    xs = np.concatenate([x + ex, x - ex, np.tile(x, (2 * nu, 1))])
    us = np.concatenate([np.tile(u, (2 * nx, 1)), u + eu, u - eu])
    f = np.array([step(xi, ui) for xi, ui in zip(xs, us, strict=True)])
    A = ((f[:nx] - f[nx : 2 * nx]) / (2 * h)).T
    B = ((f[2 * nx : 2 * nx + nu] - f[2 * nx + nu :]) / (2 * h)).T
    return A, B


def nlp_cost(X: np.ndarray, U: np.ndarray, xr: np.ndarray, ur: np.ndarray, P: np.ndarray) -> float:
    """Paper eq. (2): sum_k |x_k - xr|_Q^2 + |u_k - ur|_R^2 + |x_N - xr|_P^2, Q = I, R = 0.01 I."""
    dx = X - xr
    du = U - ur
    stages = sum(dx[k] @ Q_W @ dx[k] + du[k] @ R_W @ du[k] for k in range(N))
    return float(stages + dx[N] @ P @ dx[N])


def random_cases(seed: int, n: int, lo: float = 0.22, hi: float = 1.3) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` (x, x_ref, u_ref): x and the reference both steady states of random (h1, h2)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        try:
            x, _ = PLANT.steady_state(*(float(v) for v in rng.uniform(lo, hi, 2)))
            xr, ur = PLANT.steady_state(*(float(v) for v in rng.uniform(lo, hi, 2)))
        except BoundsError:
            continue
        out.append((x, xr, ur))
    return out


def case(x: tuple[float, ...], h12: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xr, ur = PLANT.steady_state(*h12)
    return np.array(x, dtype=float), xr, ur


# Hand-picked cases: saturated pumps; a tank draining onto its lower bound with one pump
# at zero; a small step with nothing active.
SATURATED = case((0.25, 0.25, 0.25, 0.25), (0.9, 0.75))
STATE_BOUND = case((0.21, 0.8, 0.21, 0.6), (0.25, 0.3))
NOTHING_ACTIVE = case((0.6, 0.6, 0.6, 0.6), (0.62, 0.6))
KKT_CASES = [*random_cases(11, 5), SATURATED, STATE_BOUND, NOTHING_ACTIVE]


class Recorder:
    """Controller wrapper for simulate() that keeps every Solution."""

    def __init__(self, ctrl) -> None:
        self.ctrl = ctrl
        self.solutions: list = []

    def step(self, x, x_ref, u_ref):
        sol = self.ctrl.step(x, x_ref, u_ref)
        self.solutions.append(sol)
        return sol

    def reset(self) -> None:
        self.ctrl.reset()
        self.solutions.clear()


# --------------------------------------------------------------------------------------
# 1. KKT conditions of the nonlinear program at a converged NLMPC step
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("x, xr, ur", KKT_CASES)
def test_nlmpc_step_satisfies_nlp_kkt(x: np.ndarray, xr: np.ndarray, ur: np.ndarray) -> None:
    ctrl = NLMPC(PLANT)
    assert ctrl.multipliers() is None  # documented: None before the first step
    sol = ctrl.step(x, xr, ur)
    assert sol.status is SolveStatus.SOLVED
    X, U = sol.X, sol.U
    P = ctrl.terminal_weight
    mult = ctrl.multipliers()
    assert mult is not None
    assert mult.initial.shape == (NX,) and mult.dynamics.shape == (N, NX)
    assert mult.states.shape == (N + 1, NX) and mult.inputs.shape == (N, NU)

    # primal feasibility
    np.testing.assert_array_equal(X[0], x)
    for k in range(N):
        np.testing.assert_allclose(X[k + 1], PLANT.step(X[k], U[k]), rtol=0, atol=1e-7)
    assert (X[1:] >= X_MIN - 1e-7).all() and (X[1:] <= X_MAX + 1e-7).all()
    assert (U >= U_MIN).all() and (U <= U_MAX).all()

    # stationarity of L = J + l0'(x0 - xm) + sum l_{k+1}'(f(x_k, u_k) - x_{k+1}) + nu'z
    gx = 2.0 * (X - xr) @ Q_W
    gx[N] = 2.0 * P @ (X[N] - xr)
    gu = 2.0 * (U - ur) @ R_W
    rx = gx + mult.states
    ru = gu + mult.inputs
    rx[0] += mult.initial
    terms = [np.abs(gx).max(), np.abs(gu).max(), np.abs(mult.dynamics).max()]
    for k in range(N):
        A, B = fd_jacobians(PLANT.step, X[k], U[k])
        rx[k] += A.T @ mult.dynamics[k]
        rx[k + 1] -= mult.dynamics[k]
        ru[k] += B.T @ mult.dynamics[k]
        terms.append(np.abs(B.T @ mult.dynamics[k]).max())
    scale = max(terms)
    assert scale > 0
    assert np.abs(rx).max() <= 1e-5 * scale, f"state stationarity residual {np.abs(rx).max():.3g}, scale {scale:.3g}"
    assert np.abs(ru).max() <= 1e-5 * scale, f"input stationarity residual {np.abs(ru).max():.3g}, scale {scale:.3g}"

    # complementarity and sign of the bound multipliers: positive on an active upper
    # bound, negative on an active lower bound, zero where the bound is inactive
    tiny = 1e-8 * scale
    act = 1e-6
    for val, mult_b, lo, hi in ((X[1:], mult.states[1:], X_MIN, X_MAX), (U, mult.inputs, U_MIN, U_MAX)):
        at_hi = val >= hi - act
        at_lo = val <= lo + act
        assert at_hi[mult_b > tiny].all(), "positive bound multiplier on an inactive upper bound"
        assert at_lo[mult_b < -tiny].all(), "negative bound multiplier on an inactive lower bound"
        assert (np.abs(mult_b[~(at_hi | at_lo)]) <= tiny).all()
    assert np.abs(mult.states[0]).max() <= tiny, "x_0 has no bounds: its bound multiplier must be zero"


def test_kkt_cases_exercise_active_bounds() -> None:
    """The hand-picked cases do what they are there for (active input and state bounds)."""
    ctrl = NLMPC(PLANT)
    for (x, xr, ur), want_u, want_x in ((SATURATED, True, False), (STATE_BOUND, True, True), (NOTHING_ACTIVE, False, False)):
        ctrl.reset()
        sol = ctrl.step(x, xr, ur)
        m = ctrl.multipliers()
        u_active = bool(((sol.U <= U_MIN + 1e-9) | (sol.U >= U_MAX - 1e-9)).any()) and bool(np.abs(m.inputs).max() > 0)
        x_active = bool(((sol.X[1:] <= X_MIN + 1e-9) | (sol.X[1:] >= X_MAX - 1e-9)).any()) and bool(np.abs(m.states).max() > 0)
        assert u_active == want_u
        assert x_active == want_x


# --------------------------------------------------------------------------------------
# 2. the same NLP solved by independent NLP solvers
# --------------------------------------------------------------------------------------
def _rollout(x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """States of the single-shooting rollout, batched: U (B, N, nu) -> X (B, N+1, nx)."""
    X = np.empty((U.shape[0], N + 1, NX))
    X[:, 0] = x0
    for k in range(N):
        X[:, k + 1] = PLANT.step(X[:, k], U[:, k])
    return X


def _rollout_sens(x0: np.ndarray, u: np.ndarray, h: float = FD_H) -> tuple[np.ndarray, np.ndarray]:
    """Rollout and its sensitivity dX/dU (N+1, nx, N*nu) by central differences."""
    nv = N * NU
    E = np.eye(nv) * h
    Us = np.concatenate([u[None], u + E, u - E]).reshape(2 * nv + 1, N, NU)
    Xs = _rollout(x0, Us)
    dX = (Xs[1 : nv + 1] - Xs[nv + 1 :]) / (2 * h)  # (nv, N+1, nx)
    return Xs[0], np.moveaxis(dX, 0, -1)


def solve_slsqp(x0, xr, ur, P, u_start) -> np.ndarray:
    """Single shooting over U with x_{k+1} = plant.step; state bounds (k >= 1) as inequalities."""
    W = [Q_W] * N + [P]
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def sens(u):
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = _rollout_sens(x0, u)
        return cache[key]

    def fun(u):
        X, _ = sens(u)
        return nlp_cost(X, u.reshape(N, NU), xr, ur, P)

    def grad(u):
        X, S = sens(u)
        g = 2.0 * ((u.reshape(N, NU) - ur) @ R_W).ravel()
        for k in range(N + 1):
            g += 2.0 * (W[k] @ (X[k] - xr)) @ S[k]
        return g

    def cons(u):
        X, _ = sens(u)
        return np.concatenate([(X[1:] - X_MIN).ravel(), (X_MAX - X[1:]).ravel()])

    def cons_jac(u):
        _, S = sens(u)
        J = S[1:].reshape(N * NX, N * NU)
        return np.concatenate([J, -J])

    res = minimize(
        fun,
        np.asarray(u_start, dtype=float).ravel(),
        jac=grad,
        method="SLSQP",
        bounds=list(zip(np.tile(U_MIN, N), np.tile(U_MAX, N), strict=True)),
        constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
        options={"ftol": 1e-12, "maxiter": 1000},
    )
    assert res.success, res.message
    return res.x.reshape(N, NU)


NLP_CASES = random_cases(2024, 8)
NEUTRAL_U = np.tile(0.5 * (U_MIN + U_MAX), (N, 1))


@pytest.mark.parametrize("x, xr, ur", NLP_CASES)
def test_nlmpc_matches_slsqp(x: np.ndarray, xr: np.ndarray, ur: np.ndarray) -> None:
    ctrl = NLMPC(PLANT)
    sol = ctrl.step(x, xr, ur)
    assert sol.status is SolveStatus.SOLVED
    P = ctrl.terminal_weight
    rng = np.random.default_rng(7)
    perturbed = np.clip(sol.U + rng.normal(0.0, 0.3, sol.U.shape), U_MIN, U_MAX)
    for start in (perturbed, NEUTRAL_U):
        U_ref = solve_slsqp(x, xr, ur, P, start)
        np.testing.assert_allclose(sol.u, U_ref[0], rtol=0, atol=1e-4)
        # and NLMPC's plan is not worse than the reference optimum
        X_ref = _rollout(x, U_ref[None])[0]
        assert sol.objective <= nlp_cost(X_ref, U_ref, xr, ur, P) * (1 + 1e-7) + 1e-12


def _casadi_solver(P: np.ndarray):
    """Multiple-shooting NLP with the Torricelli RK4 (paper eqs. 10-13, Table 1) in CasADi."""
    ca = pytest.importorskip("casadi")
    S, a, ga, gb, g, dt = 0.06, (1.31e-4, 1.51e-4, 9.27e-5, 8.82e-5), 0.3, 0.4, 9.81, 5.0

    def f(h, q):
        r = [a[i] * ca.sqrt(2 * g * h[i]) for i in range(4)]
        qa, qb = q[0] / 3600.0, q[1] / 3600.0
        return ca.vertcat(
            (-r[0] + r[2] + ga * qa) / S,
            (-r[1] + r[3] + gb * qb) / S,
            (-r[2] + (1 - gb) * qb) / S,
            (-r[3] + (1 - ga) * qa) / S,
        )

    xs, us = ca.MX.sym("x", 4), ca.MX.sym("u", 2)
    k1 = f(xs, us)
    k2 = f(xs + dt / 2 * k1, us)
    k3 = f(xs + dt / 2 * k2, us)
    k4 = f(xs + dt * k3, us)
    F = ca.Function("F", [xs, us], [xs + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])

    x0p, xrp, urp = ca.MX.sym("x0", 4), ca.MX.sym("xr", 4), ca.MX.sym("ur", 2)
    Xv = [ca.MX.sym(f"x{k}", 4) for k in range(1, N + 1)]
    Uv = [ca.MX.sym(f"u{k}", 2) for k in range(N)]
    Xall = [x0p, *Xv]
    J = 0
    gcon = []
    for k in range(N):
        J += ca.sumsqr(Xall[k] - xrp) + 0.01 * ca.sumsqr(Uv[k] - urp)
        gcon.append(Xall[k + 1] - F(Xall[k], Uv[k]))
    dN = Xall[N] - xrp
    J += ca.mtimes([dN.T, ca.DM(P), dN])
    w = ca.vertcat(*Xv, *Uv)
    nlp = {"x": w, "p": ca.vertcat(x0p, xrp, urp), "f": J, "g": ca.vertcat(*gcon)}
    opts = {"ipopt.tol": 1e-12, "ipopt.max_iter": 3000, "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
    solver = ca.nlpsol("qtp", "ipopt", nlp, opts)
    lbw = np.concatenate([np.tile(X_MIN, N), np.tile(U_MIN, N)])
    ubw = np.concatenate([np.tile(X_MAX, N), np.tile(U_MAX, N)])
    return solver, F, lbw, ubw


@pytest.mark.parametrize("x, xr, ur", NLP_CASES)
def test_nlmpc_matches_casadi_ipopt(x: np.ndarray, xr: np.ndarray, ur: np.ndarray) -> None:
    pytest.importorskip("casadi")
    ctrl = NLMPC(PLANT)
    sol = ctrl.step(x, xr, ur)
    assert sol.status is SolveStatus.SOLVED
    solver, F, lbw, ubw = _casadi_solver(ctrl.terminal_weight)
    # the symbolic RK4 is the plant's step (so the NLPs are the same)
    np.testing.assert_allclose(np.asarray(F(x, sol.u)).ravel(), PLANT.step(x, sol.u), rtol=0, atol=1e-12)
    rng = np.random.default_rng(3)
    starts = [
        (
            np.clip(sol.X[1:] + rng.normal(0, 0.02, (N, NX)), X_MIN, X_MAX),
            np.clip(sol.U + rng.normal(0, 0.3, (N, NU)), U_MIN, U_MAX),
        ),
        (np.clip(np.tile(x, (N, 1)), X_MIN, X_MAX), NEUTRAL_U),
    ]
    for Xs, Us in starts:
        res = solver(x0=np.concatenate([Xs.ravel(), Us.ravel()]), p=np.concatenate([x, xr, ur]), lbx=lbw, ubx=ubw, lbg=0, ubg=0)
        assert solver.stats()["success"], solver.stats()["return_status"]
        wopt = np.asarray(res["x"]).ravel()
        u0 = wopt[N * NX : N * NX + NU]
        np.testing.assert_allclose(sol.u, u0, rtol=0, atol=1e-4)


SOFT_CASES = [
    case((0.1, 0.6, 0.6, 0.6), (0.65, 0.65)),  # tank 1 cannot rise 0.1 m in 5 s
    case((0.6, 0.6, 1.35, 1.35), (0.3, 0.3)),  # tanks 3, 4 cannot drain 5 cm in 5 s
    case((1.45, 1.45, 0.5, 0.5), (0.9, 0.75)),
    case((0.25, 0.25, 0.25, 0.25), (0.5, 0.75)),  # inside: the soft NLP equals the hard one
]


def _casadi_soft_solver(P: np.ndarray, l1: np.ndarray, quad: np.ndarray):
    """The NLP with soft state bounds written out in CasADi: slacks s_k >= 0, x_min - s <= x <= x_max + s."""
    ca = pytest.importorskip("casadi")
    solver_hard, F, _, _ = _casadi_solver(P)
    del solver_hard
    x0p, xrp, urp = ca.MX.sym("x0", 4), ca.MX.sym("xr", 4), ca.MX.sym("ur", 2)
    Xv = [ca.MX.sym(f"x{k}", 4) for k in range(1, N + 1)]
    Uv = [ca.MX.sym(f"u{k}", 2) for k in range(N)]
    Sv = [ca.MX.sym(f"s{k}", 4) for k in range(1, N + 1)]
    Xall = [x0p, *Xv]
    J = 0
    g = []
    for k in range(N):
        J += ca.sumsqr(Xall[k] - xrp) + 0.01 * ca.sumsqr(Uv[k] - urp) + ca.dot(ca.DM(l1), Sv[k]) + ca.dot(ca.DM(quad), Sv[k] ** 2)
        g.append(Xall[k + 1] - F(Xall[k], Uv[k]))
    for k in range(N):
        g.append(Xv[k] + Sv[k])  # >= x_min
        g.append(Xv[k] - Sv[k])  # <= x_max
    dN = Xall[N] - xrp
    J += ca.mtimes([dN.T, ca.DM(P), dN])
    w = ca.vertcat(*Xv, *Uv, *Sv)
    opts = {"ipopt.tol": 1e-12, "ipopt.max_iter": 3000, "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
    solver = ca.nlpsol("qtp_soft", "ipopt", {"x": w, "p": ca.vertcat(x0p, xrp, urp), "f": J, "g": ca.vertcat(*g)}, opts)
    inf = np.inf
    lbw = np.concatenate([np.full(N * NX, -inf), np.tile(U_MIN, N), np.zeros(N * NX)])
    ubw = np.concatenate([np.full(N * NX, inf), np.tile(U_MAX, N), np.full(N * NX, inf)])
    lbg = np.concatenate([np.zeros(N * NX), *[np.concatenate([X_MIN, np.full(NX, -inf)]) for _ in range(N)]])
    ubg = np.concatenate([np.zeros(N * NX), *[np.concatenate([np.full(NX, inf), X_MAX]) for _ in range(N)]])
    return solver, lbw, ubw, lbg, ubg


@pytest.mark.parametrize("x, xr, ur", SOFT_CASES)
def test_nlmpc_soft_bounds_match_casadi_ipopt(x: np.ndarray, xr: np.ndarray, ur: np.ndarray) -> None:
    """NLMPC's default soft state bounds equal the soft NLP solved by Ipopt, also from states the hard NLP cannot handle."""
    pytest.importorskip("casadi")
    from convexmpc.control.problem import SoftConstraints

    soft = SoftConstraints()
    ctrl = NLMPC(PLANT)  # soft by default
    assert ctrl.problem.soft == soft
    sol = ctrl.step(x, xr, ur)
    assert sol.status is SolveStatus.SOLVED
    assert (sol.U >= U_MIN - 1e-9).all() and (sol.U <= U_MAX + 1e-9).all()
    # the absolute per-state weights: l1 / scale and quadratic / scale^2 (scale: the width of each state's bounds)
    scale = X_MAX - X_MIN
    np.testing.assert_allclose(ctrl.problem.state_l1, soft.l1 / scale, rtol=1e-15)
    solver, lbw, ubw, lbg, ubg = _casadi_soft_solver(ctrl.terminal_weight, soft.l1 / scale, soft.quadratic / scale**2)
    viol = np.maximum(0.0, np.maximum(X_MIN - sol.X[1:], sol.X[1:] - X_MAX))
    w0 = np.concatenate([sol.X[1:].ravel(), sol.U.ravel(), viol.ravel()])
    res = solver(x0=w0 + 1e-3, p=np.concatenate([x, xr, ur]), lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
    assert solver.stats()["success"], solver.stats()["return_status"]
    wopt = np.asarray(res["x"]).ravel()
    u0 = wopt[N * NX : N * NX + NU]
    s_opt = wopt[N * NX + N * NU :]
    np.testing.assert_allclose(sol.u, u0, rtol=0, atol=1e-4)
    assert sol.max_slack == pytest.approx(s_opt.max(), abs=1e-5)
    inside = bool(((x >= X_MIN) & (x <= X_MAX)).all())
    assert (sol.max_slack < 1e-7) if inside else (sol.max_slack > 1e-3)
    if not inside:  # the hard NLP has no solution here: the hard controller falls back
        assert NLMPC(PLANT, soft=None).step(x, xr, ur).status is SolveStatus.FALLBACK


# --------------------------------------------------------------------------------------
# 3. convergence from cold starts and far away; RTI
# --------------------------------------------------------------------------------------
FAR_CASES = [case((0.25,) * 4, (0.9, 0.75)), case((1.25,) * 4, (0.3, 0.3)), case((0.2, 1.36, 0.2, 1.3), (0.8, 0.6))]


@pytest.mark.parametrize("x, xr, ur", FAR_CASES)
def test_nlmpc_converges_from_cold_start_far_away(x: np.ndarray, xr: np.ndarray, ur: np.ndarray) -> None:
    ctrl = NLMPC(PLANT)
    ctrl.step(NOTHING_ACTIVE[0], NOTHING_ACTIVE[1], NOTHING_ACTIVE[2])  # leave a plan behind ...
    ctrl.reset()  # ... and forget it
    sol = ctrl.step(x, xr, ur)
    max_iter = ctrl.sqp_settings.max_iter
    assert sol.status is SolveStatus.SOLVED
    assert 1 < sol.sqp_iterations < max_iter
    # the plan is dynamically consistent (a converged NLP point, not a QP iterate)
    for k in range(N):
        np.testing.assert_allclose(sol.X[k + 1], PLANT.step(sol.X[k], sol.U[k]), rtol=0, atol=1e-7)

    full = NLMPC(PLANT, sqp=SQPSettings(line_search=False))
    sol_full = full.step(x, xr, ur)
    print(
        f"x={x.tolist()} ref={xr[:2].tolist()}: line search {sol.status} in {sol.sqp_iterations} QPs; "
        f"full steps {sol_full.status} in {sol_full.sqp_iterations} QPs, |du0|={np.abs(sol_full.u - sol.u).max():.2e}"
    )


@pytest.mark.parametrize("line_search", [True, False])
@pytest.mark.parametrize("x, xr, ur", FAR_CASES[:2])
def test_cap_equal_to_qps_needed_keeps_status(x: np.ndarray, xr: np.ndarray, ur: np.ndarray, line_search: bool) -> None:
    """A run that converged in n QPs converges the same way when max_iter is exactly n."""
    free = NLMPC(PLANT, sqp=SQPSettings(line_search=line_search)).step(x, xr, ur)
    assert free.status is SolveStatus.SOLVED
    n = free.sqp_iterations
    capped = NLMPC(PLANT, sqp=SQPSettings(line_search=line_search, max_iter=n)).step(x, xr, ur)
    assert capped.sqp_iterations == n
    np.testing.assert_array_equal(capped.U, free.U)  # the very same iterates ...
    assert capped.status is SolveStatus.SOLVED  # ... so the same verdict


@pytest.fixture(scope="module")
def schedule() -> Schedule:
    return paper_schedule(PLANT)


@pytest.fixture(scope="module")
def closed_loops(schedule: Schedule) -> dict:
    """Closed loops on the Torricelli plant over the paper schedule (computed once)."""
    out = {}
    for name, ctrl in (
        ("nlmpc", NLMPC(PLANT)),
        ("rti", NLMPC(PLANT, sqp=SQPSettings.rti())),
        ("ltv_state", LTVMPC(PLANT, relinearize="state")),
        ("ltv_trajectory", LTVMPC(PLANT, relinearize="trajectory")),
    ):
        rec = Recorder(ctrl)
        traj = simulate(PLANT, rec, schedule, PAPER_X0)
        out[name] = (traj, list(rec.solutions), steady_state_error(traj, schedule))
    return out


def _assert_inputs_in_bounds(traj) -> None:
    assert (traj.u >= U_MIN).all() and (traj.u <= U_MAX).all()


def test_rti_tracks_paper_schedule_with_one_qp_per_step(closed_loops: dict) -> None:
    traj, sols, err = closed_loops["rti"]
    print(f"RTI sse_mm = {err.sse_mm:.3g}")
    assert err.sse_mm < 0.01
    assert len(sols) == traj.u.shape[0] == 2400
    assert all(s.sqp_iterations == 1 for s in sols)
    assert traj.fallbacks == 0
    _assert_inputs_in_bounds(traj)


# --------------------------------------------------------------------------------------
# 4. NLMPC and LTV-MPC on the Torricelli plant over the paper schedule
# --------------------------------------------------------------------------------------
def test_nlmpc_tracks_paper_schedule(closed_loops: dict, schedule: Schedule) -> None:
    traj, sols, err = closed_loops["nlmpc"]
    print(f"NLMPC sse_mm = {err.sse_mm:.3g}, per segment {np.round(err.per_segment_mm, 6).tolist()}")
    assert err.sse_mm < 0.01
    # every segment reached: each tank within 0.01 mm of its set-point at the segment's end
    for seg in schedule.segments:
        i = round(seg.t_end / PLANT.dt)
        np.testing.assert_allclose(traj.x[i], seg.x_ref, rtol=0, atol=1e-5)
    assert traj.fallbacks == 0
    assert all(s.status is not SolveStatus.FALLBACK for s in sols)
    _assert_inputs_in_bounds(traj)


@pytest.mark.parametrize("mode", ["state", "trajectory"])
def test_ltvmpc_tracks_paper_schedule(closed_loops: dict, schedule: Schedule, mode: str) -> None:
    traj, sols, err = closed_loops[f"ltv_{mode}"]
    print(f"LTV-MPC ({mode}) sse_mm = {err.sse_mm:.6g}, per segment {np.round(err.per_segment_mm, 6).tolist()}")
    assert math.isfinite(err.sse_mm)
    assert np.isfinite(traj.x).all()
    # each set-point reached within 10 mm (every tank, over the last 600 s of its segment)
    assert err.per_segment_tank_mm.max() < 10.0
    for seg in schedule.segments:
        i = round(seg.t_end / PLANT.dt)
        assert np.abs(traj.x[i] - seg.x_ref).max() < 10e-3
    _assert_inputs_in_bounds(traj)
    assert all(s.sqp_iterations == 1 for s in sols)


# --------------------------------------------------------------------------------------
# 5. LTV-MPC's in-place update equals a QP built from scratch; terminal weights
# --------------------------------------------------------------------------------------
def _dlyap_oracle(A: np.ndarray) -> np.ndarray:
    control = pytest.importorskip("control")
    return np.asarray(control.dlyap(A.T, Q_W))  # A' P A - P + Q = 0


def test_ltv_update_equals_fresh_lmpc() -> None:
    ltv = LTVMPC(PLANT, relinearize="state")
    refs = [PLANT.steady_state(0.65, 0.65), PLANT.steady_state(0.3, 0.3), PLANT.steady_state(0.9, 0.75)]
    x = np.array(PAPER_X0)
    u_prev = None
    for j in range(18):
        xr, ur = refs[j // 6]
        sol = ltv.step(x, xr, ur)
        lm = ltv.linear_model
        # linearised at the measured state and the last applied input (paper)
        np.testing.assert_array_equal(lm.x_lin, x)
        np.testing.assert_array_equal(lm.u_lin, ur if u_prev is None else u_prev)
        P = ltv.terminal_weight
        np.testing.assert_allclose(P, _dlyap_oracle(lm.A), rtol=1e-10, atol=1e-10 * np.abs(P).max())
        fresh = LMPC(PLANT, P=P, x_lin=lm.x_lin, u_lin=lm.u_lin)
        ref_sol = fresh.step(x, xr, ur)
        np.testing.assert_allclose(fresh.linear_model.A, lm.A, rtol=0, atol=1e-14)
        np.testing.assert_allclose(sol.U, ref_sol.U, rtol=0, atol=1e-6)
        np.testing.assert_allclose(sol.X, ref_sol.X, rtol=0, atol=1e-6)
        np.testing.assert_allclose(sol.objective, ref_sol.objective, rtol=1e-6, atol=1e-9)
        u_prev = sol.u
        x = PLANT.step(x, sol.u)


def test_ltv_trajectory_terminal_weight_is_dlyap_of_first_stage() -> None:
    ltv = LTVMPC(PLANT, relinearize="trajectory")
    xr, ur = PLANT.steady_state(0.5, 0.75)
    x = np.array(PAPER_X0)
    for _ in range(6):
        sol = ltv.step(x, xr, ur)
        P = ltv.terminal_weight
        np.testing.assert_allclose(P, _dlyap_oracle(ltv.linear_model.A), rtol=1e-10, atol=1e-10 * np.abs(P).max())
        x = PLANT.step(x, sol.u)


def test_nlmpc_terminal_weight_is_dlyap_at_state_and_first_guess_input() -> None:
    """NLMPC's P solves P - A'PA = Q for A = d step/dx at the state and the shifted plan's first input."""
    ctrl = NLMPC(PLANT)
    xr, ur = PLANT.steady_state(0.5, 0.75)
    x = np.array(PAPER_X0)
    u_guess = np.clip(ur, U_MIN, U_MAX)  # cold start: the reference input
    for _ in range(5):
        sol = ctrl.step(x, xr, ur)
        A, _ = fd_jacobians(PLANT.step, x, u_guess)
        P = ctrl.terminal_weight
        np.testing.assert_allclose(P, _dlyap_oracle(A), rtol=1e-6)
        u_guess = sol.U[1]
        x = PLANT.step(x, sol.u)


# --------------------------------------------------------------------------------------
# 6. model-agnostic SQP
# --------------------------------------------------------------------------------------
class StepOnlyTank:
    """The quadruple tank seen through the bare protocol: no step_and_jacobians,
    no continuous dynamics, no nominal_state, no steady-state helpers."""

    __slots__ = ("_plant", "dt", "nu", "nx", "u_max", "u_min", "x_max", "x_min")

    def __init__(self, plant: QuadrupleTank) -> None:
        self._plant = plant
        self.nx, self.nu, self.dt = plant.nx, plant.nu, plant.dt
        self.x_min, self.x_max = plant.x_min.copy(), plant.x_max.copy()
        self.u_min, self.u_max = plant.u_min.copy(), plant.u_max.copy()

    def step(self, x, u):
        return self._plant.step(x, u)

    def jacobians(self, x, u):
        return self._plant.jacobians(x, u)


def test_sqp_controller_on_step_only_model_equals_nlmpc() -> None:
    bare = StepOnlyTank(PLANT)
    for attr in ("step_and_jacobians", "derivatives", "continuous_jacobians", "nominal_state", "steady_input_lstsq"):
        assert not hasattr(bare, attr)
    generic = SQPController(bare)
    nl = NLMPC(PLANT)
    for x, xr, ur in [KKT_CASES[0], SATURATED, STATE_BOUND]:
        generic.reset()
        nl.reset()
        for _ in range(4):  # a few closed-loop steps (warm starts from shifted plans)
            a = generic.step(x, xr, ur)
            b = nl.step(x, xr, ur)
            assert a.status is b.status is SolveStatus.SOLVED
            np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-6)
            np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-6)
            np.testing.assert_allclose(a.X, b.X, rtol=0, atol=1e-6)
            x = PLANT.step(x, b.u)


class VanDerPol:
    """Forced Van der Pol oscillator, x1' = x2, x2' = mu (1 - x1^2) x2 - x1 + u; RK4 over dt.

    The origin is an unstable focus and the free system settles on a limit cycle of
    amplitude ~2.  Jacobians by central differences of the batched step.
    """

    nx, nu, dt, mu = 2, 1, 0.1, 1.0
    x_min = np.array([-6.0, -6.0])
    x_max = np.array([6.0, 6.0])
    u_min = np.array([-2.0])
    u_max = np.array([2.0])

    def _f(self, x, u):
        x1, x2 = x[..., 0], x[..., 1]
        return np.stack([x2, self.mu * (1 - x1**2) * x2 - x1 + u[..., 0]], axis=-1)

    def step(self, x, u):
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        h = self.dt
        k1 = self._f(x, u)
        k2 = self._f(x + h / 2 * k1, u)
        k3 = self._f(x + h / 2 * k2, u)
        k4 = self._f(x + h * k3, u)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def jacobians(self, x, u, eps=1e-6):
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        x, u = np.broadcast_to(x, (*batch, 2)), np.broadcast_to(u, (*batch, 1))
        A = np.stack([(self.step(x + eps * e, u) - self.step(x - eps * e, u)) / (2 * eps) for e in np.eye(2)], axis=-1)
        B = np.stack([(self.step(x, u + eps * e) - self.step(x, u - eps * e)) / (2 * eps) for e in np.eye(1)], axis=-1)
        return A, B


def test_sqp_controller_stabilises_van_der_pol() -> None:
    model = VanDerPol()
    origin, u0 = np.zeros(2), np.zeros(1)
    A, B = fd_jacobians(model.step, origin, u0)
    assert np.abs(np.linalg.eigvals(A)).max() > 1.0  # unstable: dlyap has no terminal weight
    Q, R = np.eye(2), 0.01 * np.eye(1)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)  # infinite-horizon LQR cost as terminal weight
    ctrl = SQPController(model, horizon=10, Q=Q, R=R, P=P)
    sched = Schedule.constant(origin, u0, duration=15.0)
    x0 = np.array([2.0, 0.0])
    rec = Recorder(ctrl)
    traj = simulate(model, rec, sched, x0)
    assert traj.fallbacks == 0
    assert all(s.status is SolveStatus.SOLVED for s in rec.solutions)
    assert (traj.u >= -2.0).all() and (traj.u <= 2.0).all()
    assert (np.abs(traj.u) >= 2.0 - 1e-9).any()  # the input bound mattered on the way
    assert np.abs(traj.x[-1]).max() < 1e-6
    assert np.abs(traj.x[-20:]).max() < 1e-3
    # without control it does not converge (it is the controller that brings it home)
    x = x0.copy()
    for _ in range(traj.u.shape[0]):
        x = model.step(x, u0)
    assert np.abs(x).max() > 0.5


# --------------------------------------------------------------------------------------
# 7. settings validation
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_iter": 0},
        {"max_iter": -1},
        {"max_iter": 2.0},
        {"max_iter": True},
        {"tol_step": 0},
        {"tol_step": -1e-6},
        {"tol_defect": 0},
        {"tol_step": float("nan")},
        {"armijo": 0.7},
        {"armijo": 0.5},
        {"armijo": 0},
        {"min_alpha": 0},
        {"min_alpha": 1.5},
    ],
)
def test_sqp_settings_rejected(kwargs: dict) -> None:
    with pytest.raises(ConfigurationError):
        SQPSettings(**kwargs)


def test_sqp_settings_valid_and_rti() -> None:
    s = SQPSettings(max_iter=1, tol_step=1e-9, armijo=0.49, min_alpha=1.0)
    assert s.max_iter == 1
    rti = SQPSettings.rti()
    assert rti.max_iter == 1 and rti.line_search is False


@pytest.mark.parametrize("bad", ["x", 3, {"max_iter": 3}])
def test_sqp_controller_rejects_bad_settings(bad) -> None:
    with pytest.raises(ConfigurationError):
        SQPController(PLANT, sqp=bad)
    with pytest.raises(ConfigurationError):
        NLMPC(PLANT, sqp=bad)


# --------------------------------------------------------------------------------------
# 8. the Solution contract
# --------------------------------------------------------------------------------------
CONTRACT_CTRLS = {
    "nlmpc": lambda: NLMPC(PLANT),
    "rti": lambda: NLMPC(PLANT, sqp=SQPSettings.rti()),
    "ltv_state": lambda: LTVMPC(PLANT, relinearize="state"),
    "ltv_trajectory": lambda: LTVMPC(PLANT, relinearize="trajectory"),
}


@pytest.mark.parametrize("name", sorted(CONTRACT_CTRLS))
def test_solution_contract(name: str) -> None:
    ctrl = CONTRACT_CTRLS[name]()
    for x, xr, ur in [*random_cases(5, 3), SATURATED, STATE_BOUND]:
        for _ in range(3):
            sol = ctrl.step(x, xr, ur)
            assert sol.u.shape == (NU,) and sol.X.shape == (N + 1, NX) and sol.U.shape == (N, NU)
            assert sol.status is not SolveStatus.FALLBACK
            assert (sol.U >= U_MIN).all() and (sol.U <= U_MAX).all()
            np.testing.assert_array_equal(sol.U[0], sol.u)
            np.testing.assert_array_equal(sol.X[0], x)
            assert sol.sqp_iterations >= 1
            J = nlp_cost(sol.X, sol.U, xr, ur, ctrl.terminal_weight)
            np.testing.assert_allclose(sol.objective, J, rtol=1e-9, atol=1e-12)
            x = PLANT.step(x, sol.u)


class DoubleIntegrator:
    """x+ = A x + B u exactly (a linear model: its linearisation is the model)."""

    nx, nu, dt = 2, 1, 0.1
    x_min = np.array([-10.0, -10.0])
    x_max = np.array([10.0, 10.0])
    u_min = np.array([-1.0])
    u_max = np.array([1.0])
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])

    def step(self, x, u):
        return np.asarray(x, dtype=float) @ self.A.T + np.asarray(u, dtype=float) @ self.B.T

    def jacobians(self, x, u):
        batch = np.broadcast_shapes(np.shape(x)[:-1], np.shape(u)[:-1])
        return np.broadcast_to(self.A, (*batch, 2, 2)).copy(), np.broadcast_to(self.B, (*batch, 2, 1)).copy()


def test_full_step_at_a_kkt_point_is_taken_without_the_merit(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a linear model the first QP's full step is the NLP's solution: one QP, and no cost evaluated for a line search."""
    ctrl = SQPController(DoubleIntegrator(), horizon=10, Q=np.eye(2), R=0.1 * np.eye(1))
    lmpc = LMPC(DoubleIntegrator(), horizon=10, Q=np.eye(2), R=0.1 * np.eye(1), x_lin=np.zeros(2), u_lin=np.zeros(1))
    calls = []
    real = type(ctrl.problem).cost
    monkeypatch.setattr(type(ctrl.problem), "cost", lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    x, xr, ur = np.array([2.0, -0.5]), np.zeros(2), np.zeros(1)
    for _ in range(3):
        sol = ctrl.step(x, xr, ur)
        assert sol.status is SolveStatus.SOLVED and sol.sqp_iterations == 1
        np.testing.assert_allclose(sol.U, lmpc.step(x, xr, ur).U, rtol=0, atol=1e-5)
        x = DoubleIntegrator().step(x, sol.u)
    assert calls == []
    assert np.isfinite(sol.objective)  # the plan's cost is evaluated when read
    assert calls == [1]
