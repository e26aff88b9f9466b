"""The CasADi + Ipopt oracle of tests/nlp_oracle.py and the test plants' CasADi twins, checked on their own."""

from __future__ import annotations

import numpy as np
import pytest

ca = pytest.importorskip("casadi")

from nlp_oracle import NLPOracle, closed_loop, rk4_function  # noqa: E402
from plants_for_tests import (  # noqa: E402
    _cstr_f,
    _vdv_f,
    _vdv_jac,
    cstr,
    cstr_casadi_ode,
    cstr_steady_state,
    scaled_reactor,
    scaled_reactor_casadi_ode,
    scaled_reactor_steady_state,
)

from convexmpc import NLMPC, SolveStatus  # noqa: E402

RNG = np.random.default_rng(16)


def _cstr_points(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.column_stack([RNG.uniform(0.05, 1.0, n), RNG.uniform(300.0, 420.0, n)]), RNG.uniform(250.0, 350.0, (n, 1))


def _vdv_points(n: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.column_stack(
        [RNG.uniform(0.1, 5.0, n), RNG.uniform(0.1, 2.0, n), RNG.uniform(340.0, 420.0, n), RNG.uniform(340.0, 410.0, n)]
    )
    return x, np.column_stack([RNG.uniform(5.0, 100.0, n), RNG.uniform(-8500.0, 0.0, n)])


@pytest.mark.parametrize(
    "ode, f, points",
    [(cstr_casadi_ode, _cstr_f, _cstr_points), (scaled_reactor_casadi_ode, _vdv_f, _vdv_points)],
    ids=["cstr", "scaled_reactor"],
)
def test_casadi_twins_equal_the_numpy_right_hand_sides(ode, f, points) -> None:
    F = ode()
    X, U = points(20)
    got = np.asarray(F.map(len(X))(X.T, U.T)).T
    np.testing.assert_allclose(got, f(X, U), rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize(
    "model, ode, points", [(cstr, cstr_casadi_ode, _cstr_points), (scaled_reactor, scaled_reactor_casadi_ode, _vdv_points)]
)
def test_oracle_rk4_is_the_models_step(model, ode, points) -> None:
    m = model()
    F = rk4_function(ode(), m.nx, m.nu, m.dt, m.substeps)
    X, U = points(20)
    got = np.asarray(F.map(len(X))(X.T, U.T)).T
    np.testing.assert_allclose(got, m.step(X, U), rtol=1e-14, atol=1e-11)


def test_scaled_reactor_jacobians_match_finite_differences_and_casadi() -> None:
    X, U = _vdv_points(12)
    A, B = _vdv_jac(X, U)
    # central differences, step relative to each variable's magnitude
    for i in range(4):
        h = 1e-6 * max(1.0, np.abs(X[:, i]).max())
        e = np.zeros(4)
        e[i] = h
        fd = (_vdv_f(X + e, U) - _vdv_f(X - e, U)) / (2 * h)
        np.testing.assert_allclose(A[:, :, i], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    for j in range(2):
        h = 1e-6 * max(1.0, np.abs(U[:, j]).max())
        e = np.zeros(2)
        e[j] = h
        fd = (_vdv_f(X, U + e) - _vdv_f(X, U - e)) / (2 * h)
        np.testing.assert_allclose(B[:, :, j], fd, rtol=1e-6, atol=1e-9)
    # and exactly against CasADi's algorithmic differentiation of the twin
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    f = scaled_reactor_casadi_ode()(x, u)
    J = ca.Function("J", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)])
    for k in range(len(X)):
        a, b = J(X[k], U[k])
        np.testing.assert_allclose(A[k], np.asarray(a), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(B[k], np.asarray(b), rtol=1e-12, atol=1e-12)


def test_scaled_reactor_rk4_jacobians_match_finite_differences() -> None:
    m = scaled_reactor()
    x, u = scaled_reactor_steady_state((14.19, -1113.5))
    np.testing.assert_allclose(x, [2.14, 1.09, 387.34, 386.06], atol=6e-3)  # Klatt-Engell's design point
    np.testing.assert_allclose(_vdv_f(x, u), 0.0, atol=1e-9)
    A, B = m.jacobians(x, u)
    for i in range(4):
        h = 1e-6 * max(1.0, abs(x[i]))
        e = np.zeros(4)
        e[i] = h
        np.testing.assert_allclose(A[:, i], (m.step(x + e, u) - m.step(x - e, u)) / (2 * h), rtol=1e-6, atol=1e-7)
    for j in range(2):
        h = 1e-6 * max(1.0, abs(u[j]))
        e = np.zeros(2)
        e[j] = h
        np.testing.assert_allclose(B[:, j], (m.step(x, u + e) - m.step(x, u - e)) / (2 * h), rtol=1e-6, atol=1e-10)


def test_scaled_reactor_bound_midpoint_is_not_a_sensible_state() -> None:
    """The trap the plant is made for: an RK4 step from the middle of the state bounds is not finite."""
    m = scaled_reactor(nominal=False)
    assert not hasattr(m, "nominal_state")
    mid = 0.5 * (np.asarray(m.x_min) + np.asarray(m.x_max))
    with np.errstate(all="ignore"):
        assert not np.isfinite(m.step(mid, 0.5 * (np.asarray(m.u_min) + np.asarray(m.u_max)))).all()


def _cstr_oracle(**kw):
    m = cstr()
    Q = np.eye(2)
    return m, NLPOracle.for_model(m, cstr_casadi_ode(), 20, Q, 0.01, 10 * Q, **kw)


def test_oracle_solution_satisfies_the_models_dynamics() -> None:
    """Across the unstable band (324.5 -> 390 K): Ipopt's plan is a trajectory of cstr().step to 1e-9, inside the bounds."""
    m, orc = _cstr_oracle()
    x0 = np.array([0.877, 324.5])
    xr, ur = cstr_steady_state(390.0)
    X, U, st = orc.solve(x0, xr, ur)
    assert st.success, st.return_status
    assert st.max_defect <= 1e-9
    np.testing.assert_array_equal(X[0], x0)
    np.testing.assert_allclose(X[1:], m.step(X[:-1], U), rtol=0, atol=1e-9)
    assert (U >= m.u_min).all() and (U <= m.u_max).all()
    assert (X[1:] >= m.x_min).all() and (X[1:] <= m.x_max).all()
    assert st.objective == pytest.approx(orc.cost(X, U, xr, ur), rel=1e-9)
    # a warm start at the solution returns it (an interior point method still needs its ~10 iterations)
    _, U2, st2 = orc.solve(x0, xr, ur, (X, U))
    assert st2.success
    np.testing.assert_allclose(U2, U, atol=1e-7)


def test_oracle_equals_converged_nlmpc_and_its_closed_loop() -> None:
    """A small set-point change the Gauss-Newton SQP converges on: the same NLP gives the same plan and loop."""
    m = cstr()
    Q = np.eye(2)
    ctrl = NLMPC(m, horizon=20, Q=Q, R=[[0.01]], P=10 * Q)
    orc = NLPOracle.for_controller(ctrl, cstr_casadi_ode())
    assert orc.soft  # NLMPC's default soft state bounds are mirrored
    x0 = np.array([0.877, 324.5])
    xr, ur = cstr_steady_state(327.0)
    sol = ctrl.step(x0, xr, ur)
    assert sol.status is SolveStatus.SOLVED
    X, U, st = orc.solve(x0, xr, ur)
    assert st.success
    np.testing.assert_allclose(sol.U, U, atol=1e-5)
    np.testing.assert_allclose(sol.X, X, atol=1e-6)
    assert sol.objective == pytest.approx(orc.cost(X, U, xr, ur), rel=1e-6)
    refs = [(xr, ur)] * 8
    ctrl.reset()
    loop = closed_loop(orc, m, x0, refs)
    x = x0
    for k, (a, b) in enumerate(refs):
        u = ctrl.step(x, a, b).u
        np.testing.assert_allclose(u, loop.u[k], atol=1e-5)
        x = m.step(x, u)
    np.testing.assert_allclose(x, loop.x[-1], atol=1e-6)
