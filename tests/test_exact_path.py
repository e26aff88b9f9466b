"""The exact path of a QP OSQP did not finish: DAQP on dense matrices for a small QP, else Clarabel and the polish.

Oracles: Clarabel followed by the active-set polish (an interior point, then the KKT system
of its active set), OSQP polished to tight tolerances, and the QP's optimality conditions.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from convexmpc import LMPC, NLMPC, OSQPSettings
from convexmpc.qp.checks import INVALID_DATA
from convexmpc.qp.osqp_backend import MAX_ITER, SMALL_QP_MAX_ITER
from convexmpc.qp.refine import (
    DENSE_EXACT_VARIABLES,
    kkt_residuals,
    polish_active_set,
    solve_clarabel,
    solve_dense,
    solve_exact,
)
from plants import QuadrupleTank

QP = tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]


def _random_qp(rng: np.random.Generator, n: int, m_eq: int, m_in: int) -> QP:
    """A strictly convex QP in OSQP form: equalities, two-sided and one-sided rows, and a box on every variable."""
    M = rng.standard_normal((n, n))
    P = sp.triu(M @ M.T + 0.1 * np.eye(n), format="csc")
    q = 10.0 * rng.standard_normal(n)
    x_feas = rng.uniform(-0.5, 0.5, n)  # the rows hold at this point: the QP is feasible
    E = rng.standard_normal((m_eq, n))
    G = rng.standard_normal((m_in, n))
    g = G @ x_feas
    lo_in = np.where(rng.random(m_in) < 0.5, g - rng.uniform(0.0, 0.3, m_in), -np.inf)
    hi_in = g + rng.uniform(0.0, 0.3, m_in)
    A = sp.csc_matrix(np.vstack([E, G, np.eye(n)]))
    l = np.concatenate([E @ x_feas, lo_in, -np.ones(n)])
    u = np.concatenate([E @ x_feas, hi_in, np.ones(n)])
    return P, q, A, l, u


def _reference(P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = solve_clarabel(P, q, A, l, u)
    assert ref.status == "solved"
    polished = polish_active_set(P, q, A, l, u, ref.x, ref.y)
    assert polished is not None
    return polished


@pytest.mark.parametrize("seed", range(12))
def test_dense_daqp_equals_clarabel_and_the_polish(seed: int) -> None:
    rng = np.random.default_rng(seed)
    P, q, A, l, u = _random_qp(rng, n=int(rng.integers(4, 40)), m_eq=int(rng.integers(0, 4)), m_in=int(rng.integers(1, 30)))
    res = solve_dense(P, q, A, l, u)
    assert res.status == "solved" and res.exact
    x_ref, y_ref = _reference(P, q, A, l, u)
    np.testing.assert_allclose(res.x, x_ref, atol=1e-8 * (1 + np.abs(x_ref).max()))
    np.testing.assert_allclose(res.y, y_ref, atol=1e-7 * (1 + np.abs(y_ref).max()))  # OSQP's sign convention
    primal, dual, comp = kkt_residuals(P, q, A, l, u, res.x, res.y)
    assert max(primal, comp) <= 1e-9 and dual <= 1e-9 * max(1.0, np.abs(q).max())
    full = (P + sp.triu(P, 1).T).toarray()
    assert res.objective == pytest.approx(0.5 * res.x @ full @ res.x + q @ res.x, rel=1e-12, abs=1e-12)


def test_kkt_residuals_see_each_condition_fail() -> None:
    rng = np.random.default_rng(3)
    P, q, A, l, u = _random_qp(rng, 6, 1, 4)
    x, y = _reference(P, q, A, l, u)
    assert max(kkt_residuals(P, q, A, l, u, x, y)) <= 1e-9 * max(1.0, np.abs(q).max())
    primal, _, _ = kkt_residuals(P, q, A, l, u, x + 10.0, y)  # outside the box
    assert primal >= 9.0
    _, dual, _ = kkt_residuals(P, q, A, l, u, x, np.zeros_like(y))  # multipliers dropped
    assert dual > 1e-3
    active = np.flatnonzero(np.abs(y) > 1e-6)
    flipped = y.copy()
    inactive = np.flatnonzero((np.abs(y) < 1e-12) & np.isfinite(u) & (u - A @ x > 1e-3))
    flipped[inactive[0]] = 1.0  # a multiplier on a row that is not at its bound
    _, _, comp = kkt_residuals(P, q, A, l, u, x, flipped)
    assert comp > 1e-3 and active.size > 0


def test_a_singular_cost_is_solved_exactly() -> None:
    # z2 has no cost at all (DAQP regularises a singular cost; its answer is kept only if it is the optimum)
    P = sp.triu(sp.csc_matrix(np.diag([1.0, 0.0])), format="csc")
    q = np.array([-1.0, 1.0])
    A = sp.csc_matrix(np.eye(2))
    l, u = np.array([-2.0, -1.0]), np.array([2.0, 1.0])
    res = solve_exact(P, q, A, l, u)
    assert res.exact and res.refined
    np.testing.assert_allclose(res.x, [1.0, -1.0], atol=1e-9)
    assert max(kkt_residuals(P, q, A, l, u, res.x, res.y)) <= 1e-9


def test_an_infeasible_qp_reports_it() -> None:
    # z1 + z2 >= 3 in the box [-1, 1]^2: DAQP finds no answer, Clarabel's status says why
    P = sp.triu(sp.eye(2), format="csc")
    A = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    l, u = np.array([3.0, -1.0, -1.0]), np.array([np.inf, 1.0, 1.0])
    dense = solve_dense(P, np.zeros(2), A, l, u)
    assert not dense.acceptable and "infeasible" in dense.status
    res = solve_exact(P, np.zeros(2), A, l, u)
    assert not res.refined and "infeasible" in res.status


def test_a_daqp_answer_that_fails_its_check_is_not_taken() -> None:
    rng = np.random.default_rng(7)
    P, q, A, l, u = _random_qp(rng, 8, 1, 5)
    strict = solve_dense(P, q, A, l, u, tol=-1.0)  # no answer can pass
    assert strict.status == "solved inaccurate" and not strict.exact and strict.acceptable


def test_a_degenerate_vertex_is_exact_either_way() -> None:
    # three rows active at (1, 1), one of them redundant
    P = sp.triu(sp.eye(2), format="csc")
    q = np.array([-2.0, -2.0])
    A = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    l, u = np.full(3, -np.inf), np.array([1.0, 1.0, 2.0])
    res = solve_exact(P, q, A, l, u)
    assert res.exact and res.refined
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(P @ res.x + q + A.T @ res.y, 0.0, atol=1e-12)
    assert (res.y >= -1e-12).all()


def test_invalid_data_reaches_no_solver() -> None:
    P = sp.triu(sp.eye(2), format="csc")
    A = sp.csc_matrix(np.eye(2))
    res = solve_dense(P, np.array([np.nan, 0.0]), A, -np.ones(2), np.ones(2))
    assert res.status.startswith(INVALID_DATA) and not res.acceptable
    res = solve_exact(P, np.zeros(2), A, np.array([2.0, -1.0]), np.ones(2))
    assert res.status.startswith(INVALID_DATA) and not res.refined


def test_a_large_qp_goes_to_clarabel() -> None:
    rng = np.random.default_rng(11)
    n = DENSE_EXACT_VARIABLES + 1
    P = sp.triu(sp.diags(rng.uniform(0.5, 2.0, n)), format="csc")
    q = rng.standard_normal(n)
    A = sp.csc_matrix(sp.eye(n))
    res = solve_exact(P, q, A, -0.2 * np.ones(n), 0.2 * np.ones(n))
    assert res.refined_by == "clarabel" and res.exact
    np.testing.assert_allclose(res.x, np.clip(-q / P.diagonal(), -0.2, 0.2), atol=1e-9)


def test_admm_limit_by_size_and_refinement() -> None:
    s = OSQPSettings()
    assert s.for_size(DENSE_EXACT_VARIABLES).max_iter == SMALL_QP_MAX_ITER
    assert s.for_size(DENSE_EXACT_VARIABLES + 1).max_iter == MAX_ITER
    assert OSQPSettings(refine=False).for_size(10).max_iter == MAX_ITER  # no exact path: ADMM gets its full budget
    assert OSQPSettings(max_iter=77).for_size(10).max_iter == 77
    assert OSQPSettings(max_iter=77).for_size(10**5).max_iter == 77
    assert s.to_osqp(10)["max_iter"] == SMALL_QP_MAX_ITER


def test_a_controller_whose_admm_stops_at_once_gets_the_exact_plan() -> None:
    """NLMPC with one ADMM iteration per QP: every QP takes the exact path (DAQP), the inputs are the default's."""
    model = QuadrupleTank()
    xr, ur = model.steady_state(0.5, 0.75)
    default = NLMPC(model, horizon=5)
    # one ADMM iteration at a tolerance a warm start does not meet in one: OSQP never finishes
    one = NLMPC(model, horizon=5, settings=OSQPSettings(max_iter=1, eps_abs=1e-7, eps_rel=1e-7))
    assert one.qp.layout.n <= DENSE_EXACT_VARIABLES
    x = np.array([0.6, 0.6, 0.6, 0.6])
    for _ in range(8):
        a, b = default.step(x, xr, ur), one.step(x, xr, ur)
        assert b.qp_status.endswith("(refined by daqp)")
        np.testing.assert_allclose(b.u, a.u, atol=1e-9)
        x = model.step(x, a.u)


def test_a_nearly_active_row_is_met_to_the_exact_tolerance() -> None:
    """The tank's LMPC QP with an inactive upper bound moved to 5e-7 below its value at the optimum.

    DAQP's own default primal tolerance (1e-6) would accept the old point; the exact path's
    answer must meet the moved bound to 1e-9 (relative to the row), whichever solver gave it.
    """
    model = QuadrupleTank()
    ctrl = LMPC(model, 5)
    xr, ur = model.steady_state(0.5, 0.75)
    ctrl.step(np.array([0.6, 0.6, 0.6, 0.6]), xr, ur)
    d = ctrl.qp.data()
    x_ref, y_ref = _reference(d.P, d.q, d.A, d.l, d.u)
    r = d.A @ x_ref
    slack = np.where(np.isfinite(d.u) & (d.u < 1e19), d.u - r, -1.0)
    free = np.flatnonzero((slack > 1e-3) & (np.abs(y_ref) < 1e-12) & ~np.isclose(d.l, d.u))
    assert free.size
    u = d.u.copy()
    u[free[0]] = r[free[0]] - 5e-7
    res = solve_exact(d.P, d.q, d.A, d.l, u)
    assert res.exact
    row = max(1.0, abs(u[free[0]]))
    primal, _, comp = kkt_residuals(d.P, d.q, d.A, d.l, u, res.x, res.y)
    assert primal <= 1e-9 * row and comp <= 1e-9 * row


class _TiedSteadyStates:
    """``x0+ = 0.5 x0 + 0.5 tanh(u0 + u1)``, ``x1+ = 0.5 x1 + 0.5 u1``: the steady ``x0`` depends on ``u0 + u1`` only."""

    nx, nu, dt = 2, 2, 1.0
    x_min, x_max = np.full(2, -5.0), np.full(2, 5.0)
    u_min, u_max = np.full(2, -3.0), np.full(2, 3.0)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x, u = np.asarray(x), np.asarray(u)
        return np.stack([0.5 * x[..., 0] + 0.5 * np.tanh(u[..., 0] + u[..., 1]), 0.5 * x[..., 1] + 0.5 * u[..., 1]], axis=-1)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = 0.5 / np.cosh(np.asarray(u)[..., 0] + np.asarray(u)[..., 1]) ** 2
        A = np.broadcast_to(np.diag([0.5, 0.5]), (*np.shape(x)[:-1], 2, 2)).copy()
        B = np.zeros((*np.shape(x)[:-1], 2, 2))
        B[..., 0, 0] = s
        B[..., 0, 1] = s
        B[..., 1, 1] = 0.5
        return A, B


def test_the_slsqp_stage_breaks_ties_toward_the_given_input() -> None:
    """One controlled variable, two inputs: among the steady states with x0 = 0.5 the one nearest u_t."""
    from convexmpc.targets.setpoint import _closest_steady_state_nlp
    from convexmpc.targets.steady import Controlled, box_of

    model = _TiedSteadyStates()
    lo, hi = box_of(model)
    u_t = np.array([0.5, 3.0])
    got = _closest_steady_state_nlp(
        model, Controlled.of([0], 2), np.array([0.5]), np.zeros(2), (np.zeros(2), np.zeros(2)), lo, hi, tie=(u_t, np.eye(2))
    )
    assert got is not None
    x, u = got
    c = np.arctanh(0.5)  # u0 + u1 of every steady state with x0 = 0.5
    expected = u_t - 0.5 * (u_t.sum() - c)  # the projection of u_t on that line (inside the bounds)
    np.testing.assert_allclose(u, expected, atol=1e-7)
    np.testing.assert_allclose(x, [0.5, expected[1]], atol=1e-7)
    np.testing.assert_allclose(model.step(x, u), x, atol=1e-10)
