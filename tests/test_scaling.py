"""Variable scaling of the QP: the scaled backend solves the same QP, the option is checked, and it
makes the badly scaled reactor routine (closed loop against CasADi+Ipopt)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.sparse as sp
from plants_for_tests import scaled_reactor, scaled_reactor_steady_state

from convexmpc import LMPC, NLMPC, SolveStatus, VariableScaling, load_controller
from convexmpc.errors import ConfigurationError, DimensionError
from convexmpc.qp.osqp_backend import OSQPBackend, OSQPSettings
from convexmpc.qp.refine import solve_clarabel
from convexmpc.qp.scaling import ScaledBackend, row_scale
from plants import QuadrupleTank

RNG = np.random.default_rng(1604)


def _random_qp(n: int = 8, m: int = 6, rng: np.random.Generator = RNG):
    """A random QP whose variables differ in size by up to 1e6 (``d``: their typical magnitudes)."""
    d = 10.0 ** rng.uniform(-2, 4, n)  # variables of very different sizes
    M = rng.normal(size=(n, n))
    P = sp.csc_matrix(np.triu(np.diag(1 / d) @ (M @ M.T + np.eye(n)) @ np.diag(1 / d)))
    q = rng.normal(size=n) / d
    A = sp.csc_matrix(np.vstack([np.eye(n), rng.normal(size=(m - n, n)) / d if m > n else np.zeros((0, n))]))
    z0 = rng.normal(size=n) * d
    lo = A @ z0 - np.abs(rng.normal(size=A.shape[0])) * (np.abs(A) @ d) * 0.3
    hi = A @ z0 + np.abs(rng.normal(size=A.shape[0])) * (np.abs(A) @ d) * 0.3
    hi[0] = np.inf
    return P, q, A, lo, hi, d


def test_scaled_backend_returns_the_unscaled_solution_and_multipliers() -> None:
    P, q, A, lo, hi, d = _random_qp(8, 12)
    settings = OSQPSettings(eps_abs=1e-10, eps_rel=1e-10, max_iter=100000)
    plain = OSQPBackend(P, q, A, lo, hi, settings).solve()
    scaled = ScaledBackend(lambda *a: OSQPBackend(*a, settings), P, q, A, lo, hi, d).solve()
    assert plain.status == scaled.status == "solved"
    np.testing.assert_allclose(scaled.x, plain.x, rtol=1e-6, atol=1e-8 * np.abs(plain.x).max())
    np.testing.assert_allclose(scaled.y, plain.y, rtol=1e-5, atol=1e-7 * np.abs(plain.y).max())
    assert scaled.objective == pytest.approx(plain.objective, rel=1e-7)
    # the KKT conditions of the original QP at the returned point
    Pf = P + sp.triu(P, 1).T
    np.testing.assert_allclose(Pf @ scaled.x + q + A.T @ scaled.y, 0.0, atol=1e-6 * np.abs(q).max())


@pytest.mark.parametrize("seed", [1604, 1, 2, 3, 4])
def test_scaled_backend_updates_and_warm_starts_in_unscaled_units(seed: int) -> None:
    rng = np.random.default_rng(seed)
    P, q, A, lo, hi, d = _random_qp(6, 9, rng)
    settings = OSQPSettings(eps_abs=1e-10, eps_rel=1e-10, max_iter=100000)
    sb = ScaledBackend(lambda *a: OSQPBackend(*a, settings), P, q, A, lo, hi, d)
    first = sb.solve()
    q2 = q + rng.normal(size=q.size) / d
    sb.update(q=q2, Px=P.data * 2.0)
    sb.warm_start(first.x, first.y)
    got = sb.solve()
    P2 = sp.csc_matrix((P.data * 2.0, P.indices, P.indptr), shape=P.shape)
    rebuilt = ScaledBackend(lambda *a: OSQPBackend(*a, settings), P2, q2, A, lo, hi, d).solve()
    # the oracle is an interior-point solve: unscaled OSQP itself can stop 1e-5 off on these data
    ref = solve_clarabel(P2, q2, A, lo, hi)
    assert got.status == rebuilt.status == "solved" and ref.status == "solved"
    np.testing.assert_allclose(got.x, rebuilt.x, rtol=1e-7, atol=1e-9 * np.abs(ref.x).max())  # update = rebuild
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-6, atol=1e-8 * np.abs(ref.x).max())
    # refused data are held by the inner backend, as without scaling
    sb.update(q=np.full(q.size, np.nan))
    assert sb.invalid is not None and sb.solve().status.startswith("invalid data")


def test_row_scale_is_one_over_the_largest_scaled_coefficient() -> None:
    A = sp.csc_matrix(np.array([[2.0, 0.0], [0.0, 0.0], [1.0, -4.0]]))
    np.testing.assert_allclose(row_scale(A, np.array([1.0, 10.0])), [0.5, 1.0, 1.0 / 40.0])


def test_variable_scaling_validation_and_auto_rule() -> None:
    with pytest.raises(ConfigurationError, match=r"scaling\.x"):
        VariableScaling(x=[1.0, 0.0], u=[1.0])
    with pytest.raises(ConfigurationError, match=r"scaling\.u"):
        VariableScaling(x=[1.0], u=[np.inf])
    s = VariableScaling.auto([0, -np.inf], [10, np.inf], [5, -8500], [100, 0], x_op=[0.5, 387.0])
    np.testing.assert_allclose(s.x, [1.0, 387.0])  # max(|x_op|, width/10); unbounded: |x_op|
    np.testing.assert_allclose(s.u, [52.5, 4250.0])
    tank = QuadrupleTank()
    with pytest.raises(DimensionError, match="scaling"):
        LMPC(tank, scaling=VariableScaling(x=[1.0] * 3, u=[1.0, 1.0]))
    with pytest.raises(ConfigurationError, match="scaling"):
        LMPC(tank, scaling="manual")


@pytest.mark.parametrize("cls", [LMPC, NLMPC])
def test_scaling_does_not_change_the_plan_on_the_tank(cls, tmp_path) -> None:
    tank = QuadrupleTank()
    x0 = np.array([0.6, 0.6, 0.6, 0.6])
    xr, ur = tank.steady_state(0.5, 0.7, check_bounds=False)
    plain = cls(tank).step(x0, xr, ur)
    sc = cls(tank, scaling=VariableScaling(x=[0.1, 0.1, 0.1, 0.1], u=[3.0, 3.0]))
    scaled = sc.step(x0, xr, ur)
    assert plain.status is scaled.status is SolveStatus.SOLVED
    np.testing.assert_allclose(scaled.U, plain.U, atol=1e-4)
    # the scaling is part of the saved and pickled description
    path = tmp_path / "c.json"
    sc.save(str(path))
    for again in (load_controller(path, tank), pickle.loads(pickle.dumps(sc))):
        again.reset()
        np.testing.assert_allclose(again.step(x0, xr, ur).U, scaled.U, atol=1e-12)


def test_badly_scaled_reactor_converges_on_every_step_and_matches_ipopt() -> None:
    """Inputs of order 10 and 10^4 next to states of order 1 and 400, exponential kinetics, T_max far
    above the operating range: with scaling="auto" every SQP step solves and the loop is Ipopt's."""
    pytest.importorskip("casadi")
    from nlp_oracle import NLPOracle, closed_loop
    from plants_for_tests import scaled_reactor_casadi_ode

    m = scaled_reactor(t_max=1000.0, nominal=False)
    Q = np.diag([1.0, 1.0, 0.01, 0.01])
    x0, _ = scaled_reactor_steady_state((10.0, -500.0))
    ctrl = NLMPC(m, horizon=20, Q=Q, R=np.diag([0.01, 1e-6]), P=10.0 * Q, scaling="auto", x_setup=x0)
    refs = [scaled_reactor_steady_state((14.19, -1113.5))] * 6 + [scaled_reactor_steady_state((25.0, -4000.0))] * 6
    orc = NLPOracle.for_controller(ctrl, scaled_reactor_casadi_ode())
    loop = closed_loop(orc, m, x0, refs)
    x = x0
    for k, (xr, ur) in enumerate(refs):
        sol = ctrl.step(x, xr, ur)
        assert sol.status is SolveStatus.SOLVED, (k, sol.status)
        np.testing.assert_allclose(sol.u, loop.u[k], rtol=1e-5, atol=1e-4)
        x = m.step(x, sol.u)
    np.testing.assert_allclose(x, loop.x[-1], rtol=1e-7, atol=1e-6)
