"""The exact-Hessian SQP: second derivatives against finite differences and AD, the convexified
QP, the fixed point against Gauss-Newton and CasADi+Ipopt, and the honest stops."""

from __future__ import annotations

import time
import warnings

import numpy as np
import pytest
from plants_for_tests import _cstr_f, _cstr_jac, cstr, cstr_steady_state

from convexmpc import NLMPC, ConvergenceWarning, SolveStatus, SQPSettings
from convexmpc.errors import ConfigurationError
from convexmpc.model.rk4 import RK4Model
from convexmpc.model.second_order import fd_weighted_hessians, rk4_weighted_hessians, stack_hessians, weighted_hessians
from plants import QuadrupleTank

RNG = np.random.default_rng(1616)


def _fd_of_step(model, x, u, w):
    """Central differences of the step's weighted gradient (A^T w, B^T w), from the model's Jacobians."""
    return fd_weighted_hessians(model.jacobians, x, u, w)


def test_tank_analytic_hessians_match_finite_differences() -> None:
    tank = QuadrupleTank()
    x = RNG.uniform(0.2, 1.2, (6, 4))
    u = RNG.uniform(0.5, 3.0, (6, 2))
    w = RNG.normal(size=(6, 4))
    got = stack_hessians(tank.weighted_hessians(x, u, w))
    ref = stack_hessians(_fd_of_step(tank, x, u, w))
    assert np.abs(got).max() > 1e-3  # the tank's step is curved (square roots)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())
    np.testing.assert_allclose(got, np.swapaxes(got, -1, -2), atol=1e-15)


def test_rk4_node_rule_matches_finite_differences_of_the_step() -> None:
    """The exact RK4 second-order adjoint on the CSTR (with and without the right-hand side's Hessians)."""
    m = cstr()
    x = np.column_stack([RNG.uniform(0.1, 0.95, 5), RNG.uniform(310.0, 400.0, 5)])
    u = RNG.uniform(260.0, 340.0, (5, 1))
    w = RNG.normal(size=(5, 2))
    ref = stack_hessians(_fd_of_step(m, x, u, w))
    via_fd_f = stack_hessians(rk4_weighted_hessians(_cstr_f, _cstr_jac, None, x, u, w, m.dt, m.substeps))
    scale = np.abs(ref).max()
    np.testing.assert_allclose(via_fd_f, ref, rtol=1e-5, atol=1e-7 * scale)
    # the model's own entry point gives the same blocks
    own = stack_hessians(weighted_hessians(m, x, u, w))
    np.testing.assert_allclose(own, via_fd_f, rtol=1e-7, atol=1e-9 * scale)


def test_rk4_model_with_analytic_f_hessians_matches_the_fallback() -> None:
    """A linear-in-u, quadratic-in-x right-hand side: f_hessians analytic vs the finite-difference fallback."""

    def f(x, u):
        return np.stack([x[..., 1] * x[..., 1] + u[..., 0], -x[..., 0] * x[..., 1]], axis=-1)

    def jac(x, u):
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        A = np.zeros((*lead, 2, 2))
        A[..., 0, 1] = 2 * x[..., 1]
        A[..., 1, 0] = -x[..., 1]
        A[..., 1, 1] = -x[..., 0]
        B = np.zeros((*lead, 2, 1))
        B[..., 0, 0] = 1.0
        return A, B

    def hes(x, u, v):
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], v.shape[:-1])
        hxx = np.zeros((*lead, 2, 2))
        hxx[..., 1, 1] = 2 * v[..., 0]
        hxx[..., 0, 1] = hxx[..., 1, 0] = -v[..., 1]
        return hxx, np.zeros((*lead, 2, 1)), np.zeros((*lead, 1, 1))

    kw = dict(x_min=[-5, -5], x_max=[5, 5], u_min=[-1], u_max=[1])
    with_h = RK4Model(f, jac, 2, 1, 0.1, substeps=3, f_hessians=hes, **kw)
    without = RK4Model(f, jac, 2, 1, 0.1, substeps=3, **kw)
    x, u, w = RNG.normal(size=(4, 2)), RNG.normal(size=(4, 1)), RNG.normal(size=(4, 2))
    a = stack_hessians(with_h.weighted_hessians(x, u, w))
    b = stack_hessians(without.weighted_hessians(x, u, w))
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(a, stack_hessians(_fd_of_step(with_h, x, u, w)), rtol=1e-5, atol=1e-7)


def test_network_hessians_match_torch_func() -> None:
    torch = pytest.importorskip("torch")
    from torch.func import hessian

    from nn import Architecture, NetworkModel
    from nn.network import FNN

    tank = QuadrupleTank()
    net = FNN(Architecture(nx=4, nu=2, hidden=(12, 12), residual=True), generator=torch.Generator().manual_seed(3))
    model = NetworkModel.like(tank, net)
    x = RNG.uniform(0.2, 1.2, (3, 4))
    u = RNG.uniform(0.5, 3.0, (3, 2))
    w = RNG.normal(size=(3, 4))
    got = stack_hessians(model.weighted_hessians(x, u, w))
    f64 = model._torch  # the float64 network the model evaluates, input (u, x)
    for k in range(3):
        wk = torch.tensor(w[k])

        def g(v, wk=wk):
            return wk @ f64(v[None])[0]

        H = hessian(g)(torch.tensor(np.concatenate([u[k], x[k]]))).numpy()  # order (u, x)
        ref = np.block([[H[2:, 2:], H[2:, :2]], [H[:2, 2:], H[:2, :2]]])  # to (x, u)
        assert np.abs(ref).max() > 1e-6
        np.testing.assert_allclose(got[k], ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())


def test_network_hessians_after_the_jacobians_equal_fresh_ones() -> None:
    """The Hessians reuse the hidden layers of the last Jacobians only at that same point."""
    torch = pytest.importorskip("torch")
    from nn import Architecture, NetworkModel
    from nn.network import FNN

    tank = QuadrupleTank()
    net = FNN(Architecture(nx=4, nu=2, hidden=(8, 8, 8), residual=True), generator=torch.Generator().manual_seed(5))
    x = RNG.uniform(0.2, 1.2, (5, 4))
    u = RNG.uniform(0.5, 3.0, (5, 2))
    w = RNG.normal(size=(5, 4))
    fresh = NetworkModel.like(tank, net).weighted_hessians(x, u, w)
    model = NetworkModel.like(tank, net)
    model.step_and_jacobians(x, u)  # same point: its hidden layers are reused
    for got, ref in zip(model.weighted_hessians(x, u, w), fresh, strict=True):
        np.testing.assert_array_equal(got, ref)
    model.step_and_jacobians(x + 0.01, u)  # another point: nothing reused
    for got, ref in zip(model.weighted_hessians(x, u, w), fresh, strict=True):
        np.testing.assert_array_equal(got, ref)
    model.step_and_jacobians(x[:3], u[:3])  # a shorter batch
    for got, ref in zip(model.weighted_hessians(x, u, w), fresh, strict=True):
        np.testing.assert_array_equal(got, ref)


def _cstr_controller(**sqp):
    m = cstr()
    Q = np.eye(2)
    return m, NLMPC(m, horizon=20, Q=Q, R=[[0.01]], P=10 * Q, sqp=SQPSettings(**sqp))


def _across_the_band(ctrl: NLMPC, steps: int = 1) -> None:
    """Step the CSTR's controller ``steps`` times from its nominal state towards 390 K (unconverged steps allowed).

    The set-point lies across the open-loop unstable band: the Lagrangian's Hessian is
    indefinite there and the convexification clips it.
    """
    x0 = np.array([0.877, 324.5])
    xr, ur = cstr_steady_state(390.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for _ in range(steps):
            ctrl.step(x0, xr, ur)


def _cost_matrix(ctrl: NLMPC) -> np.ndarray:
    """The QP's full symmetric cost matrix (OSQP holds its upper triangle)."""
    P = ctrl.qp.data().P.toarray()
    return np.triu(P) + np.triu(P, 1).T


def test_convexified_qp_is_positive_semidefinite() -> None:
    """Across the unstable band the Lagrangian's Hessian is indefinite; the QP's cost matrix is not."""
    _, ctrl = _cstr_controller(hessian="exact", max_iter=3)
    _across_the_band(ctrl)
    P = _cost_matrix(ctrl)
    lam = np.linalg.eigvalsh(P)
    assert lam.min() >= -1e-9 * lam.max()
    # and the curvature is really there: the x-u cross blocks are non-zero
    nx, nu, N = 2, 1, 20
    n_states = (N + 1) * nx
    cross = P[nx : N * nx, n_states + nu :][:, : (N - 1) * nu]
    assert np.abs(cross).max() > 0


def test_exact_and_gauss_newton_reach_the_same_plan_on_the_tank() -> None:
    tank = QuadrupleTank()
    x0 = np.array([0.6, 0.6, 0.6, 0.6])
    xr, ur = tank.steady_state(0.5, 0.7, check_bounds=False)
    plans = {}
    qps = {}
    for h in ("gauss-newton", "exact"):
        ctrl = NLMPC(tank, horizon=5, sqp=SQPSettings(hessian=h, tol_step=1e-9, tol_kkt=1e-9))
        sol = ctrl.step(x0, xr, ur)
        assert sol.status is SolveStatus.SOLVED
        plans[h], qps[h] = sol.U, sol.sqp_iterations
    np.testing.assert_allclose(plans["exact"], plans["gauss-newton"], atol=1e-6)
    assert qps["exact"] <= qps["gauss-newton"] + 1


def test_exact_sqp_equals_ipopt_across_the_unstable_band() -> None:
    """The set-point jump Gauss-Newton does not converge on: the exact SQP reaches Ipopt's plan."""
    pytest.importorskip("casadi")
    from nlp_oracle import NLPOracle
    from plants_for_tests import cstr_casadi_ode

    _, ctrl = _cstr_controller(hessian="exact")  # the filter line search by default
    orc = NLPOracle.for_controller(ctrl, cstr_casadi_ode())
    x0 = np.array([0.877, 324.5])
    xr, ur = cstr_steady_state(390.0)
    sol = ctrl.step(x0, xr, ur)
    X, U, st = orc.solve(x0, xr, ur)
    assert st.success
    assert sol.status is SolveStatus.SOLVED
    assert sol.sqp_iterations <= 15
    assert sol.objective == pytest.approx(orc.cost(X, U, xr, ur), rel=1e-6)
    np.testing.assert_allclose(sol.U, U, atol=1e-3)


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"hessian": "newton"}, "hessian"),
        ({"max_time": 0.0}, "max_time"),
        ({"max_time": float("inf")}, "max_time"),
        ({"damping": -1.0}, "damping"),
        ({"second_order_correction": 1}, "second_order_correction"),
        ({"reuse_hessian": "yes"}, "reuse_hessian"),
        ({"max_iter": True}, "max_iter"),
    ],
)
def test_sqp_settings_refuse_bad_values(kw, name) -> None:
    with pytest.raises(ConfigurationError, match=name):
        SQPSettings(**kw)


class _SlowCSTR:
    """The CSTR with a step that takes 20 ms: a time budget stops the SQP."""

    def __init__(self) -> None:
        self._m = cstr()
        for k in ("nx", "nu", "dt", "x_min", "x_max", "u_min", "u_max"):
            setattr(self, k, getattr(self._m, k))

    def step(self, x, u):
        time.sleep(0.02)
        return self._m.step(x, u)

    def jacobians(self, x, u):
        return self._m.jacobians(x, u)


def test_max_time_stops_with_the_best_iterate_and_warns_once() -> None:
    m = _SlowCSTR()
    Q = np.eye(2)
    x0 = np.array([0.877, 324.5])
    ctrl = NLMPC(m, horizon=20, Q=Q, R=[[0.01]], P=10 * Q, x_setup=x0, sqp=SQPSettings(max_time=0.15))
    xr, ur = cstr_steady_state(390.0)
    with pytest.warns(ConvergenceWarning):
        sol = ctrl.step(x0, xr, ur)
    assert sol.status is SolveStatus.MAX_TIME
    assert sol.status.unconverged
    assert (sol.U >= m.u_min).all() and (sol.U <= m.u_max).all()
    assert sol.sqp_iterations < 15
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)  # once per run
        assert ctrl.step(m.step(x0, sol.u), xr, ur).status is SolveStatus.MAX_TIME
    ctrl.reset()
    with pytest.warns(ConvergenceWarning):  # re-armed by reset
        ctrl.step(x0, xr, ur)


@pytest.mark.parametrize(("hessian", "max_qps"), [("exact", 15), ("gauss-newton", 20)])
def test_cstr_closed_loop_with_the_filter_matches_ipopt(hessian, max_qps) -> None:
    """Both crossings of the unstable band: every step converges, the loop is Ipopt's.

    The filter is the default line search; with Gauss-Newton this is NLMPC's default SQP,
    which takes 18 QPs on the step after the jump to 390 K (linear convergence) and at most
    15 on every other step.
    """
    pytest.importorskip("casadi")
    from nlp_oracle import NLPOracle, closed_loop
    from plants_for_tests import cstr_casadi_ode

    m, ctrl = _cstr_controller(hessian=hessian)
    assert ctrl.sqp_settings.globalization == "filter"
    orc = NLPOracle.for_controller(ctrl, cstr_casadi_ode())
    x0 = np.array([0.877, 324.5])
    refs = [cstr_steady_state(324.5)] * 3 + [cstr_steady_state(390.0)] * 20 + [cstr_steady_state(324.5)] * 20
    loop = closed_loop(orc, m, x0, refs)
    x = x0
    above_15 = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        for k, (xr, ur) in enumerate(refs):
            sol = ctrl.step(x, xr, ur)
            assert sol.status is SolveStatus.SOLVED, (k, sol.status)
            assert sol.sqp_iterations <= max_qps, (k, sol.sqp_iterations)
            above_15 += sol.sqp_iterations > 15
            assert abs(sol.u[0] - loop.u[k][0]) <= 1e-2, k
            x = m.step(x, sol.u)
            assert abs(x[1] - loop.x[k + 1][1]) <= 1e-3, k
    assert above_15 <= 1


def test_filter_setting_is_checked() -> None:
    with pytest.raises(ConfigurationError, match="globalization"):
        SQPSettings(globalization="trust-region")
    with pytest.raises(ConfigurationError, match="globalization"):
        SQPSettings(globalization=None)  # type: ignore[arg-type]


def test_merit_line_search_stops_honestly_where_the_filter_converges() -> None:
    """Gauss-Newton after the jump to 390 K, warm-started at 324.5 K: the merit function crawls, the filter does not."""
    statuses = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for name in ("merit", "filter"):
            m, ctrl = _cstr_controller(globalization=name, max_iter=60)
            x = np.array([0.877, 324.5])
            seen = []
            for T_ref in (324.5, 324.5, 324.5, 390.0):
                xr, ur = cstr_steady_state(T_ref)
                sol = ctrl.step(x, xr, ur)
                seen.append((sol.status, sol.sqp_iterations))
                x = m.step(x, sol.u)
            statuses[name] = seen
    assert statuses["merit"][-1][0] is SolveStatus.MAX_ITER
    assert statuses["filter"][-1][0] is SolveStatus.SOLVED
    assert statuses["filter"][-1][1] <= 20


@pytest.mark.parametrize("hessian", ["gauss-newton", "exact"])
def test_far_cold_starts_end_at_a_local_optimum_of_the_nlp(hessian) -> None:
    """Cold starts far from the set-point, on each side of the unstable band.

    The plan is a KKT point of the NLP: Ipopt started at it stays there (same cost, same
    plan).  From (0.1, 410 K) towards 324.5 K the NLP has two local optima and the SQP,
    started cold, ends at the other one than Ipopt's own start
    (cost 36488 vs 19484): non-convexity, not a failure; from (0.95, 305 K) both find the same.
    """
    pytest.importorskip("casadi")
    from nlp_oracle import NLPOracle
    from plants_for_tests import cstr_casadi_ode

    _, ctrl = _cstr_controller(hessian=hessian, globalization="filter", max_iter=200)
    orc = NLPOracle.for_controller(ctrl, cstr_casadi_ode())
    for x0, T_ref, same_as_ipopt in ((np.array([0.1, 410.0]), 324.5, False), (np.array([0.95, 305.0]), 390.0, True)):
        ctrl.reset()
        xr, ur = cstr_steady_state(T_ref)
        sol = ctrl.step(x0, xr, ur)
        assert sol.status is SolveStatus.SOLVED, (x0, sol.status)
        Xw, Uw, stw = orc.solve(x0, xr, ur, (sol.X, sol.U))  # Ipopt from the SQP's plan
        assert stw.success
        assert sol.objective == pytest.approx(orc.cost(Xw, Uw, xr, ur), rel=1e-7)
        # the applied input to 1e-4 K; later inputs lie along a flat valley of the cost (equal to 1e-7)
        np.testing.assert_allclose(sol.U[0], Uw[0], atol=1e-4)
        np.testing.assert_allclose(sol.U, Uw, atol=1e-2)
        if same_as_ipopt:
            _, U, st = orc.solve(x0, xr, ur)
            assert st.success
            np.testing.assert_allclose(sol.U, U, atol=1e-3)


def test_tank_far_cold_start_both_hessians_agree() -> None:
    tank = QuadrupleTank()
    x0 = np.array([1.3, 0.25, 0.2, 1.25])  # far from the set-point, near the bounds
    xr, ur = tank.steady_state(0.5, 0.75)
    plans = []
    for h in ("gauss-newton", "exact"):
        sol = NLMPC(tank, sqp=SQPSettings(hessian=h, tol_step=1e-9, tol_kkt=1e-9)).step(x0, xr, ur)
        assert sol.status is SolveStatus.SOLVED
        plans.append(sol.U)
    np.testing.assert_allclose(plans[1], plans[0], atol=1e-6)


def test_exact_hessian_after_set_weights_equals_a_rebuild() -> None:
    """The convexification uses the new stage weights after ``set_weights`` (not those of the first step).

    On the CSTR across the unstable band the clipping is active, so the clipped blocks
    depend on the weights.
    """
    m = cstr()
    x0 = np.array([0.877, 324.5])
    xr, ur = cstr_steady_state(390.0)
    settings = SQPSettings(hessian="exact", max_iter=4)
    Q1, Q2 = np.eye(2), np.diag([20.0, 0.2])
    updated = NLMPC(m, horizon=20, Q=Q1, R=[[0.01]], P=10 * Q1, sqp=settings)
    rebuilt = NLMPC(m, horizon=20, Q=Q2, R=[[0.5]], P=10 * Q1, sqp=settings)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        updated.step(x0, xr, ur)
        updated.set_weights(Q=Q2, R=[[0.5]])
        updated.reset()
        a, b = updated.step(x0, xr, ur), rebuilt.step(x0, xr, ur)
    np.testing.assert_allclose(updated.qp.data().P.toarray(), rebuilt.qp.data().P.toarray(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.U, b.U, rtol=1e-9, atol=1e-9)


def test_the_psd_proof_of_the_convexification_is_sound() -> None:
    """``_above_floor`` says True only for blocks whose eigenvalues are all above the clipping floor."""
    from convexmpc.control.sparse_qp import _above_floor

    rng = np.random.default_rng(7)
    nx, n = 4, 6
    seen = {True: 0, False: 0}
    for scale in (0.01, 0.3, 1.0, 3.0):
        for _ in range(200):
            G = rng.standard_normal((5, n, n))
            M = np.eye(n) + scale * (G + np.swapaxes(G, -1, -2))
            M[0, :nx, :] = 0.0
            M[0, :, :nx] = 0.0
            ok = _above_floor(M, nx)
            lam = np.concatenate([np.linalg.eigvalsh(M[1:]).ravel(), np.linalg.eigvalsh(M[0, nx:, nx:])])
            floor = 1e-8 * max(1.0, float(np.abs(lam).max()))
            if ok:
                assert lam.min() > floor
            else:
                assert lam.min() < 1e-7 * max(1.0, float(np.abs(M).sum(axis=-1).max()))
            seen[ok] += 1
    assert seen[True] > 50 and seen[False] > 50  # both answers exercised
    # diagonally dominant blocks are proved by the discs alone (no factorisation needed)
    assert _above_floor(np.broadcast_to(np.diag([2.0, 2, 2, 2, 0.01, 0.01]), (5, n, n)).copy(), nx)


class _CountingHessians:
    """A model that counts the evaluations of its second derivatives (everything else delegated)."""

    def __init__(self, inner: object) -> None:
        self._inner = inner
        self.calls = 0

    def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
        return getattr(self._inner, name)

    def weighted_hessians(self, x, u, w):  # type: ignore[no-untyped-def]
        self.calls += 1
        return self._inner.weighted_hessians(x, u, w)


def _tank_loop(sqp: SQPSettings, steps: int = 40) -> tuple[np.ndarray, list[int], int]:
    """NLMPC with the exact Hessian on the tank through a set-point change: first inputs, QPs per step, Hessian evaluations."""
    tank = QuadrupleTank()
    model = _CountingHessians(tank)
    ctrl = NLMPC(model, horizon=5, sqp=sqp)  # type: ignore[arg-type]
    x = np.array([0.6, 0.6, 0.6, 0.6])
    first, second = tank.steady_state(0.5, 0.7, check_bounds=False), tank.steady_state(0.65, 0.55, check_bounds=False)
    refs = [first] * (steps // 2) + [second] * (steps - steps // 2)
    us, qps = [], []
    for xr, ur in refs:
        sol = ctrl.step(x, xr, ur)
        assert sol.status is SolveStatus.SOLVED
        us.append(sol.u)
        qps.append(sol.sqp_iterations)
        x = tank.step(x, sol.u)
    return np.array(us), qps, model.calls


def test_reused_hessian_changes_the_path_not_the_plan() -> None:
    """The first QP of a step takes the shifted curvature: fewer evaluations, the same converged inputs."""
    tight = {"hessian": "exact", "tol_step": 1e-10, "tol_kkt": 1e-10}
    u_new, qps_new, calls_new = _tank_loop(SQPSettings(**tight))
    u_old, qps_old, calls_old = _tank_loop(SQPSettings(**tight, reuse_hessian=False))
    np.testing.assert_allclose(u_new, u_old, atol=1e-8)
    assert calls_old == sum(qps_old) - 1  # every QP but the first step's (Gauss-Newton: no multipliers yet)
    assert calls_new < calls_old - 15, (calls_new, calls_old)
    # at most N = 5 shifts in a row: at least one evaluation in every 6 steps after the first
    assert calls_new >= (len(qps_new) - 1) // 6
    assert sum(qps_new) <= sum(qps_old) + 4, (qps_new, qps_old)


def test_the_real_time_iteration_evaluates_its_hessian_every_step() -> None:
    """One QP per step: the curvature is never reused, whatever ``reuse_hessian`` says."""
    assert SQPSettings.rti().reuse_hessian is False
    _, qps, calls = _tank_loop(SQPSettings(hessian="exact", max_iter=1, line_search=False), steps=12)
    assert qps == [1] * 12 and calls == 11


def test_shifted_curvature_stays_convex_and_expires() -> None:
    """``shift_curvature`` moves the convexified blocks one stage, keeps them PSD, and is refused when stale."""
    _, ctrl = _cstr_controller(hessian="exact", max_iter=3)
    _across_the_band(ctrl, 2)  # the clipping is active
    qp = ctrl.qp
    nx, N = 2, 20
    C_old = qp._curv_last[0].copy()
    z = qp.data().q * 0.0
    C = qp.shift_curvature(z, N)
    assert C is not None
    np.testing.assert_array_equal(C[1:-1], C_old[2:])
    np.testing.assert_array_equal(C[-1], C_old[-1])
    np.testing.assert_array_equal(C[0, nx:, nx:], C_old[1, nx:, nx:])
    assert not C[0, :nx].any() and not C[0, :, :nx].any()
    base = qp._stage_block
    for k in range(N):
        M = (base + C[k])[nx:, nx:] if k == 0 else base + C[k]
        lam = np.linalg.eigvalsh(M)
        assert lam.min() >= -1e-12 * max(1.0, np.abs(lam).max()), k
    lam = np.linalg.eigvalsh(_cost_matrix(ctrl))
    assert lam.min() >= -1e-9 * lam.max()
    for _ in range(N - 1):
        assert qp.shift_curvature(z, N) is not None
    assert qp.shift_curvature(z, N) is None  # N shifts in a row: every stage a copy of the repeated one
    ctrl.reset()
    _across_the_band(ctrl, 2)
    assert ctrl.qp.shift_curvature(z, N) is not None
    ctrl.set_weights(Q=np.diag([20.0, 0.2]))  # convexified against other stage weights: not reused
    assert ctrl.qp.shift_curvature(z, N) is None
    ctrl.qp.clear_curvature()
    assert ctrl.qp.shift_curvature(z, N) is None


def test_the_convergence_warning_points_at_the_callers_line() -> None:
    """Through the offset-free wrapper too, the warning names this file (a per-module filter works)."""
    from convexmpc import OffsetFreeMPC

    _, ctrl = _cstr_controller(max_iter=2)
    wrapped = OffsetFreeMPC(ctrl)
    x0 = np.array([0.877, 324.5])
    xr, ur = cstr_steady_state(390.0)
    with pytest.warns(ConvergenceWarning) as record:
        sol = wrapped.step(x0, xr, ur)
    assert sol.status is SolveStatus.MAX_ITER
    assert record[0].filename == __file__
