"""The CVXPY oracle (``convexmpc.control.cvxpy_formulation``) checked by brute force.

Nothing here uses the fast path: the checks evaluate constraints and cost by hand, loop by
loop, from the statement of the problem.

- A small random problem with every feature (outputs, rate weight and limits, a soft and a
  hard general constraint with input and state rows on chosen stages, a terminal set, soft
  state bounds with infinite sides): the plan satisfies every constraint, the slacks are the
  least violations, the reported objective is the hand-evaluated cost, and moving towards
  any other feasible plan (or a small feasible perturbation) never lowers it.
- The soft weights: the problem's absolute per-row weights are ``l1 / scale`` and
  ``quadratic / scale**2`` with the scales worked out by hand.
- With every new feature off, the plans of the previous formulation on the quadruple tank
  (a frozen copy below), hard and soft (absolute weights, ``relative=False``), to 1e-8.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cvxpy as cp
import numpy as np
import pytest
import scipy.linalg

from convexmpc import LMPC
from convexmpc.control.constraints import LinearConstraint, SoftConstraints
from convexmpc.control.cvxpy_formulation import CvxpyMPC, CvxpySolution, bound_scales, penalty_weights
from convexmpc.control.problem import MPCProblem, References
from convexmpc.errors import ConfigurationError, DimensionError, SolverError
from plants import QuadrupleTank

FEAS_TOL = 1e-8
ORACLE = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10, "max_iter": 400}

NX, NU, NY, N = 3, 2, 2, 6
SEED = 10  # a draw where every kind of constraint is active (asserted)


# ---------------------------------------------------------------------------------------
# A small problem with every feature
# ---------------------------------------------------------------------------------------
X_MIN = np.array([-1.0, -np.inf, -0.5])
X_MAX = np.array([1.0, 2.0, np.inf])
#: the bound scales of the states, by hand: width 2; one finite side 2; one finite side 0.5 -> 1
X_SCALE = np.array([2.0, 2.0, 1.0])
STATE_SOFT = SoftConstraints(l1=[40.0, 20.0, 30.0], quadratic=2.0)

#: soft rows: [x0 + x1 <= 0.3] (state only) and [-0.2 <= x1 - x2 + u0 - u1 <= 0.2] (input row)
SOFT_ROWS = LinearConstraint(
    E=[[1.0, 1.0, 0.0], [0.0, 1.0, -1.0]],
    F=[[0.0, 0.0], [1.0, -1.0]],
    lower=[-np.inf, -0.2],
    upper=[0.3, 0.2],
    soft=SoftConstraints(l1=[10.0, 5.0], quadratic=[1.0, 3.0]),
    stages=[1, 2, 4],
)
#: their scales by hand: one finite side 0.3 -> 1; width 0.4
SOFT_ROWS_SCALE = {"state": 1.0, "input": 0.4}
#: hard rows: [-1.5 <= u0 + u1 <= 0.4] (input row) and [x0 - x2 >= -0.3] (state only)
HARD_ROWS = LinearConstraint(
    E=[[0.0, 0.0, 0.0], [1.0, 0.0, -1.0]],
    F=[[1.0, 1.0], [0.0, 0.0]],
    lower=[-1.5, -0.3],
    upper=[0.4, np.inf],
    stages=[2, 3, 5],
)
TERMINAL_SET = LinearConstraint(E=[[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]], lower=[-0.1, -np.inf], upper=[0.1, 0.3])


def full_problem(**changes) -> MPCProblem:
    rng = np.random.default_rng(7)
    G = rng.normal(size=(NY, NY))
    H = rng.normal(size=(NU, NU))
    args = dict(
        nx=NX,
        nu=NU,
        horizon=N,
        outputs=rng.normal(size=(NY, NX)),
        Q=G @ G.T + 0.5 * np.eye(NY),
        R=np.diag([0.3, 0.2]),
        du_weight=H @ H.T,
        x_min=X_MIN,
        x_max=X_MAX,
        u_min=[-1.0, -0.8],
        u_max=[1.0, 0.8],
        du_min=[-0.25, -np.inf],
        du_max=[0.25, 0.3],
        soft=STATE_SOFT,
        constraints=[SOFT_ROWS, HARD_ROWS],
        terminal=TERMINAL_SET,
    )
    args.update(changes)
    return MPCProblem(**args)


@dataclass
class Step:
    """The numbers of one step."""

    x0: np.ndarray
    y_ref: np.ndarray  # (N+1, ny)
    u_ref: np.ndarray  # (N, nu)
    A: np.ndarray  # (N, nx, nx)
    B: np.ndarray  # (N, nx, nu)
    c: np.ndarray  # (N, nx)
    P: np.ndarray
    x_terminal: np.ndarray
    u_prev: np.ndarray | None

    def solve(self, ocp: CvxpyMPC, **changes) -> CvxpySolution:
        d = {**self.__dict__, **changes}
        return ocp.solve(
            d["x0"], d["y_ref"], d["u_ref"], d["A"], d["B"], d["c"], d["P"],
            x_terminal=d["x_terminal"], u_prev=d["u_prev"], **ORACLE,
        )  # fmt: skip


def random_step(seed: int, u_prev: bool) -> Step:
    rng = np.random.default_rng(seed)
    A0 = rng.normal(size=(NX, NX))
    A0 *= 0.9 / max(abs(np.linalg.eigvals(A0)))
    A = np.array([A0 + 0.05 * rng.normal(size=(NX, NX)) for _ in range(N)])
    B = np.array([np.array([[1.0, 0.2], [0.1, 0.8], [0.3, -0.5]]) + 0.05 * rng.normal(size=(NX, NU)) for _ in range(N)])
    M = rng.normal(size=(NX, NX))
    return Step(
        x0=np.array([0.9, 0.6, -0.2]),
        y_ref=rng.normal(scale=2.0, size=(N + 1, NY)),
        u_ref=rng.normal(size=(N, NU)),
        A=A,
        B=B,
        c=0.05 * rng.normal(size=(N, NX)),
        P=M @ M.T + np.eye(NX),
        x_terminal=np.array([0.05, 0.1, 0.1]),
        u_prev=np.array([0.9, -0.7]) if u_prev else None,
    )


# ---- the problem evaluated by hand -------------------------------------------------------
def penalty(s: np.ndarray, l1: np.ndarray, q: np.ndarray) -> float:
    return float(sum(l1[i] * s[i] + q[i] * s[i] ** 2 for i in range(s.size)))


def rates(pr: MPCProblem, U: np.ndarray, u_prev: np.ndarray | None) -> list[tuple[int, np.ndarray]]:
    """``(k, u_k - u_{k-1})`` for ``k = 1..N-1``, and ``k = 0`` with ``u_prev``."""
    out = [(0, U[0] - u_prev)] if u_prev is not None else []
    return out + [(k, U[k] - U[k - 1]) for k in range(1, pr.horizon)]


def row_value(g, X: np.ndarray, U: np.ndarray, k: int) -> np.ndarray:
    value = g.E @ X[k]
    if np.any(g.F != 0):
        value = value + g.F @ U[k]
    return value


def hand_cost(pr: MPCProblem, st: Step, X, U, S, S_rows, *, state_l1=None, state_q=None) -> float:
    """The cost of the problem statement, term by term."""
    C = pr.C
    e = X[pr.horizon] - st.x_terminal
    J = e @ st.P @ e
    for k in range(pr.horizon):
        ey = C @ X[k] - st.y_ref[k]
        eu = U[k] - st.u_ref[k]
        J += ey @ pr.Q @ ey + eu @ pr.R @ eu
    if pr.du_weight is not None:
        for _, du in rates(pr, U, st.u_prev):
            J += du @ pr.du_weight @ du
    if pr.soft is not None:
        l1 = STATE_SOFT.l1 / X_SCALE if state_l1 is None else state_l1
        q = STATE_SOFT.quadratic / X_SCALE**2 if state_q is None else state_q
        for k in range(pr.horizon):
            J += penalty(S[k], l1, q)
    for g, s in zip(pr.row_groups, S_rows, strict=True):
        if g.soft:
            for i in range(len(g.stages)):
                J += penalty(s[i], g.l1, g.quadratic)
    return float(J)


def between(value: np.ndarray, lo: np.ndarray, hi: np.ndarray, slack=None, tol: float = FEAS_TOL) -> bool:
    s = np.zeros_like(value) if slack is None else slack
    return bool(np.all(value >= lo - s - tol) and np.all(value <= hi + s + tol))


def infeasibilities(pr: MPCProblem, st: Step, X, U, S, S_rows, tol: float = FEAS_TOL) -> list[str]:
    """The constraints of the problem statement that the plan breaks (empty: feasible)."""
    bad = []
    if not np.allclose(X[0], st.x0, rtol=0, atol=tol):
        bad.append("x_0 = x_m")
    for k in range(pr.horizon):
        if not np.allclose(X[k + 1], st.A[k] @ X[k] + st.B[k] @ U[k] + st.c[k], rtol=0, atol=tol):
            bad.append(f"dynamics {k}")
        if not between(U[k], pr.u_min, pr.u_max, tol=tol):
            bad.append(f"input bounds {k}")
    for k in range(1, pr.horizon + 1):
        if not between(X[k], pr.x_min, pr.x_max, None if S is None else S[k - 1], tol):
            bad.append(f"state bounds {k}")
    if pr.rate_limited:
        for k, du in rates(pr, U, st.u_prev):
            if not between(du, pr.du_min, pr.du_max, tol=tol):
                bad.append(f"rate limits {k}")
    for j, (g, s) in enumerate(zip(pr.row_groups, S_rows, strict=True)):
        for i, k in enumerate(g.stages):
            if not between(row_value(g, X, U, k), g.lower, g.upper, None if s is None else s[i], tol):
                bad.append(f"group {j} stage {k}")
    for s in [S, *S_rows]:
        if s is not None and (s < -tol).any():
            bad.append("slack >= 0")
    if pr.terminal_equality and not np.allclose(X[pr.horizon], st.x_terminal, rtol=0, atol=tol):
        bad.append("x_N = x_s")
    return bad


def least_slacks(pr: MPCProblem, X, U):
    """The least slacks that make the plan feasible for the softened constraints."""
    S = None if pr.soft is None else np.maximum(0.0, np.maximum(pr.x_min - X[1:], X[1:] - pr.x_max))
    S_rows = []
    for g in pr.row_groups:
        if not g.soft:
            S_rows.append(None)
            continue
        values = np.array([row_value(g, X, U, k) for k in g.stages])
        S_rows.append(np.maximum(0.0, np.maximum(g.lower - values, values - g.upper)))
    return S, S_rows


def rollout(st: Step, U: np.ndarray) -> np.ndarray:
    X = [st.x0]
    for k in range(U.shape[0]):
        X.append(st.A[k] @ X[k] + st.B[k] @ U[k] + st.c[k])
    return np.array(X)


# ---------------------------------------------------------------------------------------
# 1. Every feature: feasible, objective = cost by hand, first-order optimal
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def full() -> tuple[MPCProblem, CvxpyMPC]:
    pr = full_problem()
    return pr, CvxpyMPC(pr)


@pytest.mark.parametrize("with_u_prev", [True, False], ids=["u_prev", "no-u_prev"])
def test_every_feature_solution_is_feasible_and_optimal(full, with_u_prev: bool) -> None:
    pr, ocp = full
    st = random_step(SEED, with_u_prev)
    sol = st.solve(ocp)
    assert sol.status == "optimal"
    assert sol.X.shape == (N + 1, NX) and sol.U.shape == (N, NU) and sol.S is not None and sol.S.shape == (N, NX)
    assert len(sol.S_rows) == len(pr.row_groups) == 5  # soft (input, state), hard (input, state), terminal
    for g, s in zip(pr.row_groups, sol.S_rows, strict=True):
        assert (s is None) == (not g.soft)
        if s is not None:
            assert s.shape == (len(g.stages), g.m)

    # feasible, and the slacks are the least that make it so (every weight is positive)
    assert infeasibilities(pr, st, sol.X, sol.U, sol.S, sol.S_rows) == []
    S_min, S_rows_min = least_slacks(pr, sol.X, sol.U)
    np.testing.assert_allclose(sol.S, S_min, rtol=0, atol=1e-8)
    for s, s_min in zip(sol.S_rows, S_rows_min, strict=True):
        if s is not None:
            np.testing.assert_allclose(s, s_min, rtol=0, atol=1e-8)

    # the case exercises the features: softened bounds and rows violated, hard rows,
    # input bounds, rate limits and the terminal set active
    assert sol.S.max() > 1e-3 and max(s.max() for s in sol.S_rows if s is not None) > 1e-3
    active = active_constraints(pr, st, sol, tol=1e-7)
    assert {"input bound", "rate limit", "hard row", "terminal row"} <= active, active

    # the objective reported is the cost of the statement, evaluated by hand
    J = hand_cost(pr, st, sol.X, sol.U, sol.S, sol.S_rows)
    assert sol.objective == pytest.approx(J, rel=1e-9, abs=1e-9)

    # moving towards any other feasible plan never lowers the cost (convexity: that is
    # optimality); the other plans are this problem's solutions for other references
    others = [
        st.solve(
            ocp, y_ref=rng.normal(scale=2.0, size=(N + 1, NY)), u_ref=rng.normal(size=(N, NU)), x_terminal=rng.normal(size=NX)
        )
        for rng in map(np.random.default_rng, range(3))
    ]
    for other in others:
        assert infeasibilities(pr, st, other.X, other.U, other.S, other.S_rows) == []
        for t in (1e-4, 1e-2, 0.3, 1.0):
            X = sol.X + t * (other.X - sol.X)
            U = sol.U + t * (other.U - sol.U)
            S, S_rows = least_slacks(pr, X, U)
            assert infeasibilities(pr, st, X, U, S, S_rows) == []
            assert hand_cost(pr, st, X, U, S, S_rows) >= J - 1e-9 * max(1.0, abs(J)), t

    # small feasible perturbations never lower the cost: along the active hard constraints
    # (the reduced gradient is zero) and away from them into the interior (the multipliers
    # have the right sign)
    rng = np.random.default_rng(11)
    G, inward = active_hard_rows(pr, st, sol.U, tol=1e-7)
    along = scipy.linalg.null_space(G)
    assert 0 < along.shape[1] < sol.U.size  # the check is not vacuous either way
    n_feasible = 0
    for trial in range(60):
        d = along @ rng.normal(size=along.shape[1])
        if trial % 2:  # into the interior of the active constraints
            d = d + np.linalg.lstsq(G, inward * rng.uniform(0.5, 1.0, size=inward.size), rcond=None)[0]
        for t in (1e-4, -1e-4) if trial % 2 == 0 else (1e-4,):
            U = sol.U + t * (d / np.linalg.norm(d)).reshape(sol.U.shape)
            X = rollout(st, U)
            S, S_rows = least_slacks(pr, X, U)
            if infeasibilities(pr, st, X, U, S, S_rows, tol=1e-9) == []:
                n_feasible += 1
                assert hand_cost(pr, st, X, U, S, S_rows) >= J - 1e-9 * max(1.0, abs(J)), (trial, t)
    assert n_feasible >= 40


def hard_rows(pr: MPCProblem, st: Step, U: np.ndarray):
    """The hard constraints as ``lower <= r(U) <= upper`` with ``r`` affine in the inputs (the states rolled out)."""
    X = rollout(st, U)
    r, lo, hi = [U.ravel()], [np.tile(pr.u_min, N)], [np.tile(pr.u_max, N)]
    if pr.rate_limited:
        for _, du in rates(pr, U, st.u_prev):
            r.append(du)
            lo.append(pr.du_min)
            hi.append(pr.du_max)
    for g in pr.row_groups:
        if not g.soft:
            for k in g.stages:
                r.append(row_value(g, X, U, k))
                lo.append(g.lower)
                hi.append(g.upper)
    return np.concatenate(r), np.concatenate(lo), np.concatenate(hi)


def active_hard_rows(pr: MPCProblem, st: Step, U: np.ndarray, tol: float):
    """Gradients (in the flattened inputs) of the active hard rows, and the sign that points inside."""
    r0, lo, hi = hard_rows(pr, st, U)
    basis = np.eye(U.size)
    G = np.array([hard_rows(pr, st, U + basis[i].reshape(U.shape))[0] - r0 for i in range(U.size)]).T  # exact: affine
    at_lo, at_hi = np.abs(r0 - lo) < tol, np.abs(r0 - hi) < tol
    active = at_lo | at_hi
    return G[active], np.where(at_lo, 1.0, -1.0)[active]


def active_constraints(pr: MPCProblem, st: Step, sol: CvxpySolution, tol: float) -> set[str]:
    X, U = sol.X, sol.U

    def at_side(value, lo, hi) -> bool:
        return bool(np.any(np.abs(value - lo) < tol) or np.any(np.abs(value - hi) < tol))

    out = set()
    if any(at_side(U[k], pr.u_min, pr.u_max) for k in range(N)):
        out.add("input bound")
    if pr.rate_limited and any(at_side(du, pr.du_min, pr.du_max) for _, du in rates(pr, U, st.u_prev)):
        out.add("rate limit")
    for g in pr.row_groups:
        if not g.soft and any(at_side(row_value(g, X, U, k), g.lower, g.upper) for k in g.stages):
            out.add("terminal row" if g.stages == (pr.horizon,) else "hard row")
    return out


def test_rate_terms_at_stage_zero_only_with_u_prev(full) -> None:
    """Without ``u_prev`` the k = 0 rate is neither weighted nor limited; with it, both."""
    pr, ocp = full
    st = random_step(SEED, True)
    free = st.solve(ocp, u_prev=None)
    bound = st.solve(ocp)
    assert np.abs(free.U[0] - st.u_prev).max() > pr.du_max.max() + 1e-3  # the limit would cut
    assert between(bound.U[0] - st.u_prev, pr.du_min, pr.du_max)
    assert bound.objective > free.objective
    # the k = 0 term is in the objective: the same plan costs more by exactly it
    du = bound.U[0] - st.u_prev
    J_free = hand_cost(pr, replace(st, u_prev=None), bound.X, bound.U, bound.S, bound.S_rows)
    assert bound.objective == pytest.approx(J_free + du @ pr.du_weight @ du, rel=1e-9)


def test_structures_built_once_each(full) -> None:
    pr, ocp = full
    st = random_step(4, True)
    st.solve(ocp)
    with_prev = ocp.cvx_problem
    st.solve(ocp, u_prev=None)
    without = ocp.cvx_problem
    assert without is not with_prev
    st.solve(ocp)
    assert ocp.cvx_problem is with_prev
    st.solve(ocp, u_prev=None)
    assert ocp.cvx_problem is without
    assert with_prev.is_dpp() and without.is_dpp()
    # u_prev changes nothing when there are no rate terms
    plain = CvxpyMPC(replace(pr, du_weight=None, du_min=None, du_max=None))
    st.solve(plain)
    first = plain.cvx_problem
    st.solve(plain, u_prev=None)
    assert plain.cvx_problem is first


# ---------------------------------------------------------------------------------------
# 2. The soft weights, worked out by hand
# ---------------------------------------------------------------------------------------
def test_soft_weights_are_relative_to_the_bound_scales() -> None:
    pr = full_problem()
    np.testing.assert_array_equal(bound_scales(X_MIN, X_MAX), X_SCALE)
    np.testing.assert_allclose(bound_scales([0.0, -np.inf, 3.0, 2.0], [0.0, np.inf, np.inf, 2.0]), [1.0, 1.0, 3.0, 2.0])
    l1, q = penalty_weights(STATE_SOFT, X_MIN, X_MAX)
    np.testing.assert_allclose(l1, np.array([40.0, 20.0, 30.0]) / X_SCALE, rtol=1e-15)
    np.testing.assert_allclose(q, 2.0 / X_SCALE**2, rtol=1e-15)
    np.testing.assert_allclose(CvxpyMPC(pr).state_l1, l1, rtol=1e-15)
    # the description agrees (its state weights, and each group's absolute row weights)
    np.testing.assert_allclose(pr.state_l1, l1, rtol=1e-14)
    np.testing.assert_allclose(pr.state_quadratic, q, rtol=1e-14)
    soft_input, soft_state, hard_input, hard_state, terminal = pr.row_groups
    assert soft_input.uses_input and not soft_state.uses_input
    assert soft_input.stages == soft_state.stages == (1, 2, 4)
    assert hard_input.stages == hard_state.stages == (2, 3, 5) and terminal.stages == (N,)
    assert not (hard_input.soft or hard_state.soft or terminal.soft)
    s_in, s_x = SOFT_ROWS_SCALE["input"], SOFT_ROWS_SCALE["state"]
    np.testing.assert_allclose(soft_input.l1, [5.0 / s_in], rtol=1e-14)
    np.testing.assert_allclose(soft_input.quadratic, [3.0 / s_in**2], rtol=1e-14)
    np.testing.assert_allclose(soft_state.l1, [10.0 / s_x], rtol=1e-14)
    np.testing.assert_allclose(soft_state.quadratic, [1.0 / s_x**2], rtol=1e-14)
    l1, q = penalty_weights(SOFT_ROWS.soft, SOFT_ROWS.lower, SOFT_ROWS.upper)  # rows: [state, input]
    for g, row in ((soft_input, 1), (soft_state, 0)):
        np.testing.assert_allclose(g.l1, [l1[row]], rtol=1e-14)
        np.testing.assert_allclose(g.quadratic, [q[row]], rtol=1e-14)
    # absolute weights: as given
    l1, q = penalty_weights(SoftConstraints(l1=7.0, quadratic=[1.0, 2.0, 3.0], relative=False), X_MIN, X_MAX)
    np.testing.assert_array_equal(l1, [7.0, 7.0, 7.0])
    np.testing.assert_array_equal(q, [1.0, 2.0, 3.0])


def test_objective_agrees_with_the_problem_description(full) -> None:
    """``MPCProblem.cost`` (the description's own evaluation, used by the controllers) gives the same number."""
    pr, ocp = full
    st = random_step(SEED, True)
    sol = st.solve(ocp)
    refs = References(y=st.y_ref, u=st.u_ref, x_terminal=st.x_terminal, u_prev=st.u_prev)
    slacks = np.concatenate([sol.S.ravel(), *(s.ravel() for s in sol.S_rows if s is not None)])
    assert pr.cost(sol.X, sol.U, refs, st.P, slacks).value == pytest.approx(sol.objective, rel=1e-9)


def test_objective_with_state_outputs_and_a_terminal_target_off_the_last_reference() -> None:
    """With the states as outputs, the terminal cost is on ``x_N - x_terminal``, not on ``y_ref[N]``."""
    pr = full_problem(outputs=None, Q=np.diag([1.0, 2.0, 0.5]))
    ocp = CvxpyMPC(pr)
    st = random_step(SEED, True)
    y_ref = np.random.default_rng(3).normal(size=(N + 1, NX))
    sol = st.solve(ocp, y_ref=y_ref)
    refs = References(y=y_ref, u=st.u_ref, x_terminal=st.x_terminal, u_prev=st.u_prev)
    np.testing.assert_array_equal(refs.states, np.vstack([y_ref[:N], st.x_terminal]))
    assert not np.allclose(y_ref[N], st.x_terminal)
    slacks = np.concatenate([sol.S.ravel(), *(s.ravel() for s in sol.S_rows if s is not None)])
    assert pr.cost(sol.X, sol.U, refs, st.P, slacks).value == pytest.approx(sol.objective, rel=1e-9)


# ---------------------------------------------------------------------------------------
# 3. Terminal equality, outputs, arguments
# ---------------------------------------------------------------------------------------
def test_terminal_equality() -> None:
    pr = full_problem(terminal="equality", constraints=[], soft=None, x_min=-10.0, x_max=10.0, u_min=-5.0, u_max=5.0)
    ocp = CvxpyMPC(pr)
    st = random_step(5, True)
    sol = st.solve(ocp)
    assert sol.status == "optimal" and sol.S is None and sol.S_rows == ()
    np.testing.assert_allclose(sol.X[N], st.x_terminal, rtol=0, atol=1e-9)
    assert infeasibilities(pr, st, sol.X, sol.U, None, []) == []
    assert sol.objective == pytest.approx(hand_cost(pr, st, sol.X, sol.U, None, []), rel=1e-9)


@pytest.mark.parametrize("u_prev", [None, [0.15]], ids=["no-u_prev", "u_prev"])
def test_horizon_one(u_prev) -> None:
    """N = 1: no rate between stages, only the one at k = 0 from u_prev."""
    row = LinearConstraint(E=[[1.0, 0.0]], F=[[1.0]], upper=0.05, soft=10.0)
    pr = MPCProblem(
        nx=2, nu=1, horizon=1, Q=np.eye(2), R=[1.0], x_min=-1.0, x_max=1.0, u_min=-1.0, u_max=1.0,
        du_weight=[2.0], du_min=-0.1, du_max=0.1, constraints=[row], terminal="equality",
    )  # fmt: skip
    A, B = np.array([[[1.0, 0.1], [0.0, 1.0]]]), np.array([[[0.0], [0.1]]])
    st = Step(np.zeros(2), np.array([[0.0, 0.0], [0.0, 0.01]]), np.zeros((1, 1)), A, B, np.zeros((1, 2)), np.eye(2),
              np.array([0.0, 0.01]), None if u_prev is None else np.array(u_prev))  # fmt: skip
    sol = st.solve(CvxpyMPC(pr))
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.U, [[0.1]], atol=1e-9)  # the terminal equality fixes it
    assert sol.S_rows[0] == pytest.approx(0.05, abs=1e-8)  # x_0 + u_0 = 0.1 > 0.05: softened
    assert infeasibilities(pr, st, sol.X, sol.U, None, sol.S_rows) == []
    assert sol.objective == pytest.approx(hand_cost(pr, st, sol.X, sol.U, None, sol.S_rows), rel=1e-9)


def test_arguments() -> None:
    pr = full_problem()
    ocp = CvxpyMPC(pr)
    st = random_step(SEED, False)
    with pytest.raises(ConfigurationError, match="x_terminal"):
        ocp.set_parameters(st.x0, st.y_ref, st.u_ref, st.A, st.B, st.c, st.P)  # outputs are not the identity
    with pytest.raises(DimensionError, match="A"):
        ocp.set_parameters(st.x0, st.y_ref, st.u_ref, st.A[:2], st.B, st.c, st.P, x_terminal=st.x_terminal)
    with pytest.raises(DimensionError, match="y_ref"):
        ocp.set_parameters(st.x0, st.y_ref[:, :1], st.u_ref, st.A, st.B, st.c, st.P, x_terminal=st.x_terminal)
    # identity outputs: x_terminal defaults to the reference's last row
    ident = CvxpyMPC(full_problem(outputs=None, Q=np.eye(NX)))
    x_ref = np.linspace(0.0, 0.3, N + 1)[:, None] * np.ones(NX)
    ident.set_parameters(st.x0, x_ref, st.u_ref, st.A[0], st.B[0], st.c[0], st.P)
    np.testing.assert_array_equal(ident.x_s.value, x_ref[N])


def test_infeasible_hard_problem_raises_with_status() -> None:
    pr = full_problem(soft=None, x_min=[-0.01, -np.inf, -0.5], x_max=[0.01, 2.0, np.inf])
    ocp = CvxpyMPC(pr)
    with pytest.raises(SolverError):
        random_step(SEED, True).solve(ocp)
    assert ocp.cvx_problem.status in ("infeasible", "infeasible_inaccurate")


# ---------------------------------------------------------------------------------------
# 4. Every new feature off: the previous formulation's plans on the quadruple tank
# ---------------------------------------------------------------------------------------
def previous_formulation(pr: MPCProblem, x0, x_ref, u_ref, A, B, c, P):
    """A frozen copy of the formulation before the general problem (absolute soft weights)."""
    nx, nu, N = pr.nx, pr.nu, pr.horizon
    X, U, e = cp.Variable((N + 1, nx)), cp.Variable((N, nu)), cp.Variable(nx)
    x_ref = np.broadcast_to(x_ref, (N + 1, nx))
    u_ref = np.broadcast_to(u_ref, (N, nu))

    def factor(M):
        w, v = np.linalg.eigh(0.5 * (M + M.T))
        return v * np.sqrt(np.maximum(w, 0.0))

    cost = cp.sum_squares(factor(P).T @ e) + cp.sum_squares((X[:N] - x_ref[:N]) @ factor(pr.Q))
    cost += cp.sum_squares((U - u_ref) @ factor(pr.R))
    cons = [X[0] == x0, e == X[N] - x_ref[N]]
    cons += [X[k + 1] == A @ X[k] + B @ U[k] + c for k in range(N)]
    S = None
    if pr.soft is not None:
        S = cp.Variable((N, nx), nonneg=True)
        cost += pr.soft.l1 * cp.sum(S) + pr.soft.quadratic * cp.sum_squares(S)
    for k in range(1, N + 1):
        s = 0.0 if S is None else S[k - 1]
        cons += [X[k] >= pr.x_min - s, X[k] <= pr.x_max + s]
    cons += [U >= np.tile(pr.u_min, (N, 1)), U <= np.tile(pr.u_max, (N, 1))]
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver="CLARABEL", **ORACLE)
    return prob.status, X.value, U.value, prob.value


@pytest.mark.parametrize("soft", [SoftConstraints(relative=False), None], ids=["soft-absolute", "hard"])
def test_features_off_reproduce_the_previous_plans(soft) -> None:
    plant = QuadrupleTank()
    ctrl = LMPC(plant)
    pr = replace(ctrl.problem, soft=soft)
    assert pr.du_weight is None and not pr.rate_limited and pr.row_groups == () and pr.terminal is None
    assert pr.identity_outputs
    ocp = CvxpyMPC(pr)
    lin, P = ctrl.linear_model, ctrl.terminal_weight
    refs = [plant.steady_state(0.9, 0.75), plant.steady_state(0.4, 0.5)]
    ramp = np.linspace(0.0, 1.0, pr.horizon + 1)[:, None]  # a preview between two steady states
    refs.append((refs[0][0] + ramp * (refs[1][0] - refs[0][0]), np.tile(refs[1][1], (pr.horizon, 1))))
    states = [np.array([0.4, 0.9, 0.3, 1.1]), np.array([0.6, 0.6, 0.6, 0.6])]
    if soft is not None:
        states.append(np.array([0.1, 0.3, 0.3, 1.2]))  # below the bounds: the slacks take it
    n_slack = 0
    for x in states:
        for x_ref, u_ref in refs:
            status, X, U, J = previous_formulation(pr, x, x_ref, u_ref, lin.A, lin.B, lin.c, P)
            assert status == "optimal"
            sol = ocp.solve(x, x_ref, u_ref, lin.A, lin.B, lin.c, P, **ORACLE)
            assert sol.status == "optimal"
            np.testing.assert_allclose(sol.X, X, rtol=0, atol=1e-8)
            np.testing.assert_allclose(sol.U, U, rtol=0, atol=1e-8)
            assert sol.objective == pytest.approx(J, rel=1e-8, abs=1e-10)
            n_slack += sol.S is not None and sol.S.max() > 1e-3
    assert n_slack == (3 if soft is not None else 0)
