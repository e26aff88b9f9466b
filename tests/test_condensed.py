"""The condensed QP and DAQP (``backend="daqp"``, issue #17) against the CVXPY oracle and the sparse form.

The cases of ``test_general_problem.py`` (outputs, targets, rates, polytopes, soft rows,
terminal sets and equalities, per-state soft bounds, on the tank, a CSTR and a double
integrator) run on the condensed form: LMPC's and LTV-MPC's plans equal the oracle's QP
solution, a converged SQP plan is a fixed point of it.  Then the parts only the condensed
form has to get right: the multipliers recovered by the adjoint recursion (the SQP's merit
function and KKT test use them), the objective, previews, measured disturbances, online
changes, offset-free MPC, infeasibility, saving, and the ``"auto"`` rule.
"""

from __future__ import annotations

import pickle
import warnings
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from plants_for_tests import LinearSystem
from test_general_problem import CASES, TANK, TANK_REF, _check_against_oracle, _make

from convexmpc import LMPC, LTVMPC, NLMPC, ConfigurationError, OffsetFreeMPC, SolveStatus
from convexmpc.control.condensed_qp import CondensedMPCQP, CondensedResult
from convexmpc.control.constraints import LinearConstraint
from convexmpc.control.options import choose_backend
from convexmpc.control.persistence import load_controller
from convexmpc.control.sparse_qp import SparseMPCQP
from convexmpc.model.protocol import step_and_jacobians


def _daqp(options: dict[str, Any]) -> dict[str, Any]:
    return {**options, "backend": "daqp"}


@pytest.mark.parametrize("name", sorted(CASES))
def test_condensed_lmpc_equals_the_cvxpy_formulation(name: str) -> None:
    model, options, x0, yr, ur = CASES[name]
    ctrl = _make(LMPC, model, _daqp(options))
    assert isinstance(ctrl.qp, CondensedMPCQP)
    lin = ctrl.linear_model
    x = np.array(x0)
    for _k in range(2):  # the first step (no last input yet) and a later one (rate terms at stage 0)
        sol = ctrl.step(x, yr, ur)
        _check_against_oracle(ctrl, sol, x, lin.A, lin.B, lin.c)
        x = model.step(x, sol.u)


@pytest.mark.parametrize("name", sorted(CASES))
def test_condensed_ltv_mpc_equals_the_cvxpy_formulation(name: str) -> None:
    model, options, x0, yr, ur = CASES[name]
    ctrl = _make(LTVMPC, model, _daqp(options))
    x = np.array(x0)
    for _ in range(2):
        sol = ctrl.step(x, yr, ur)
        lin = ctrl.linear_model
        _check_against_oracle(ctrl, sol, x, lin.A, lin.B, lin.c)
        x = model.step(x, sol.u)


@pytest.mark.parametrize("name", sorted(CASES))
def test_condensed_sqp_plan_is_a_fixed_point_of_the_cvxpy_formulation(name: str) -> None:
    model, options, x0, yr, ur = CASES[name]
    ctrl = _make(NLMPC, model, _daqp(options))
    x = np.array(x0)
    for _ in range(2):
        sol = ctrl.step(x, yr, ur)
        assert sol.status is SolveStatus.SOLVED
        f, A, B = step_and_jacobians(model, sol.X[:-1], sol.U)
        c = f - np.einsum("kij,kj->ki", A, sol.X[:-1]) - np.einsum("kij,kj->ki", B, sol.U)
        _check_against_oracle(ctrl, sol, x, A, B, c, tol=2e-5)
        x = model.step(x, sol.u)


@pytest.mark.parametrize(
    ("name", "hessian"),
    [
        ("everything", "gauss-newton"),
        ("terminal_equality", "gauss-newton"),
        ("soft_per_state", "gauss-newton"),
        ("di_rate_weight", "gauss-newton"),
        ("everything", "exact"),
        ("cstr_polytope", "exact"),
    ],
)
def test_condensed_solution_and_multipliers_equal_the_sparse_form(name: str, hessian: str) -> None:
    """Primal and dual vectors in the sparse rows: the adjoint recursion gives OSQP's multipliers (polished).

    With the exact Hessian the QP's cost couples ``x_k`` and ``u_k`` (the condensed ``H``
    and ``f`` gain the cross blocks, the adjoint recursion their term).
    """
    from convexmpc.control.sqp import SQPSettings

    model, options, x0, yr, ur = CASES[name]
    options = {**options, "sqp": SQPSettings(hessian=hessian)}  # type: ignore[arg-type]
    sparse, cond = _make(NLMPC, model, options), _make(NLMPC, model, _daqp(options))
    x = np.array(x0)
    for _ in range(3):
        a, b = sparse.step(x, yr, ur), cond.step(x, yr, ur)
        np.testing.assert_allclose(b.U, a.U, rtol=0, atol=1e-7 * (1 + np.abs(a.U).max()))
        assert b.sqp_iterations == a.sqp_iterations
        assert b.objective == pytest.approx(a.objective, rel=1e-7, abs=1e-9)
        ma, mb = sparse.multipliers(), cond.multipliers()
        assert ma is not None and mb is not None
        # the dynamics multipliers (the SQP's) on the tank; elsewhere the active rows can be degenerate
        # (the double integrator's input bounds), and any multipliers of the KKT conditions will do
        if model is TANK:
            np.testing.assert_allclose(mb.dynamics, ma.dynamics, rtol=0, atol=1e-5 * (1 + np.abs(ma.dynamics).max()))
        # the full dual vector makes the sparse QP's Lagrangian stationary, with the right signs on active rows only
        data, last = cond.qp.data(), cond._last
        P = data.P + data.P.T - sp.diags(data.P.diagonal())
        grad = P @ last.x + data.q + data.A.T @ last.y
        assert np.abs(grad).max() <= 1e-7 * (1 + np.abs(data.q).max())
        Az = data.A @ last.x
        scale = 1e-6 * (1 + np.abs(last.y).max())
        assert (Az[last.y > scale] >= data.u[last.y > scale] - 1e-7).all()
        assert (Az[last.y < -scale] <= data.l[last.y < -scale] + 1e-7).all()
        x = model.step(x, a.u)


def test_condensed_closed_loops_equal_the_sparse_ones_with_preview_disturbance_and_rti() -> None:
    xr, _ur = TANK_REF
    preview = np.tile(xr, (11, 1))
    preview[6:, 0] += 0.05
    d = np.array([0.0, 0.0, 0.001, -0.001])
    from convexmpc.control.sqp import SQPSettings

    for cls, kw in ((LMPC, {}), (LTVMPC, {"relinearize": "trajectory"}), (NLMPC, {"sqp": SQPSettings.rti()})):
        a, b = cls(TANK, 10, **kw), cls(TANK, 10, backend="daqp", **kw)
        x = np.full(4, 0.6)
        for _ in range(6):
            sa, sb = a.step(x, preview, d=d), b.step(x, preview, d=d)
            np.testing.assert_allclose(sb.U, sa.U, rtol=0, atol=1e-7)
            assert sb.objective == pytest.approx(sa.objective, rel=1e-7)
            x = TANK.step(x, sa.u)


def test_condensed_online_changes_and_offset_free() -> None:
    xr, ur = TANK_REF
    a, b = LMPC(TANK, du_weight=0.1 * np.eye(2)), LMPC(TANK, du_weight=0.1 * np.eye(2), backend="daqp")
    x = np.full(4, 0.6)
    for ctrl in (a, b):
        ctrl.step(x, xr, ur)
        ctrl.set_weights(Q=np.diag([2.0, 1.0, 0.5, 0.5]), du_weight=0.3 * np.eye(2))
        ctrl.set_bounds(x_max=[1.0, 1.36, 1.3, 1.3], u_max=[2.5, 3.0])
    for _ in range(3):
        sa, sb = a.step(x, xr, ur), b.step(x, xr, ur)
        np.testing.assert_allclose(sb.U, sa.U, rtol=0, atol=1e-7)
        assert (sb.U <= np.array([2.5, 3.0]) + 1e-9).all()
        x = TANK.step(x, sa.u)
    of_a, of_b = OffsetFreeMPC(LTVMPC(TANK)), OffsetFreeMPC(LTVMPC(TANK, backend="daqp"))
    x = np.full(4, 0.6)
    for _ in range(4):
        sa, sb = of_a.step(x, xr, ur), of_b.step(x, xr, ur)
        np.testing.assert_allclose(sb.u, sa.u, rtol=0, atol=1e-7)
        x = TANK.step(x, sa.u) + np.array([0.0, 0.0, 0.002, 0.0])


def test_condensed_infeasible_qp_falls_back_and_hard_bounds_hold() -> None:
    model, _options, x0, yr, _ = CASES["di_terminal_equality"]
    short = LMPC(model, 3, outputs=[[1.0, 0.0]], Q=[[1.0]], terminal="equality", soft=None, backend="daqp")
    bad = short.step(x0, yr)  # 3 steps cannot reach 0 from -3
    assert bad.status is SolveStatus.FALLBACK and "infeasible" in bad.qp_status
    assert np.abs(bad.u) <= 1.0 + 1e-12
    ctrl = LMPC(TANK, constraints=[LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.18)], backend="daqp")
    sol = ctrl.step(np.full(4, 0.6), *TANK_REF)
    assert (sol.X[1:, 0] + sol.X[1:, 1]).max() <= 1.18 + 1e-8


def test_backend_option_persistence_and_the_auto_rule(tmp_path: Any) -> None:
    ctrl = LMPC(TANK, backend="daqp")
    path = tmp_path / "c.json"
    ctrl.save(str(path))
    for other in (load_controller(path, TANK), pickle.loads(pickle.dumps(ctrl))):
        assert isinstance(other.qp, CondensedMPCQP)
    assert isinstance(LMPC(TANK).qp, SparseMPCQP) and not isinstance(LMPC(TANK).qp, CondensedMPCQP)
    assert choose_backend(LMPC(TANK).problem) == "daqp"  # the tank: 10 inputs and 20 slacks
    assert choose_backend(LMPC(TANK, 40).problem) == "osqp"
    assert isinstance(LMPC(TANK, backend="auto").qp, CondensedMPCQP)
    # new dynamics every step or SQP iteration: the sparse form, whatever the size
    assert choose_backend(LMPC(TANK).problem, time_varying=True) == "osqp"
    for ctrl in (LTVMPC(TANK, backend="auto"), NLMPC(TANK, backend="auto")):
        assert ctrl.config.backend == "osqp"
        assert not isinstance(ctrl.qp, CondensedMPCQP)
    with pytest.raises(ConfigurationError, match="backend"):
        LMPC(TANK, backend="qpoases")  # type: ignore[typeddict-item]


@pytest.mark.parametrize("case", ["everything", "polytope_soft"])  # slack variables; a soft row (its violation from X)
@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_a_solution_read_later_keeps_its_own_plan_cost_and_slack(backend: str, case: str) -> None:
    """The lazy fields of a Solution are those of its own step, read after later steps changed the QP.

    The condensed form shares its condensed data between solutions until the references
    change; the first solution is read only after a step with other references and another
    state, and must equal a fresh controller's first step read at once.
    """
    model, options, x0, yr, ur = CASES[case]
    other_ref = np.asarray(yr, dtype=float) * 0.9
    ctrl = _make(LMPC, model, {**options, "backend": backend})
    first = ctrl.step(np.array(x0), yr, ur)
    ctrl.step(model.step(np.array(x0), first.u), other_ref, ur)
    fresh = _make(LMPC, model, {**options, "backend": backend}).step(np.array(x0), yr, ur)
    np.testing.assert_array_equal(first.U, fresh.U)
    np.testing.assert_array_equal(first.X, fresh.X)
    assert first.objective == fresh.objective
    assert first.max_slack == fresh.max_slack
    assert first.max_slack == pytest.approx(ctrl.problem.max_violation(first.X, first.U), abs=1e-9)


def test_daqp_carries_its_working_set_from_step_to_step() -> None:
    """Warm (the default) and cold (``warm_start="none"``) DAQP give the same plans; the carried working set saves iterations."""
    model, options, x0, yr, ur = CASES["polytope_hard"]
    warm = _make(LMPC, model, _daqp(options))
    cold = _make(LMPC, model, {**_daqp(options), "warm_start": "none"})
    x = np.array(x0)
    it_warm = it_cold = 0
    for _ in range(30):
        a, b = warm.step(x, yr, ur), cold.step(x, yr, ur)
        np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-10)
        it_warm += a.iterations
        it_cold += b.iterations
        x = model.step(x, a.u)
    # cold, DAQP adds the active constraints one by one every step; warm, it starts from them
    assert it_warm < 0.5 * it_cold, (it_warm, it_cold)


def _unstable(rho: float = 1.1) -> LinearSystem:
    """``x+ = A x + B u`` with a Jordan block of spectral radius ``rho``: the condensed Hessian grows like ``rho^(2N)``."""
    return LinearSystem(np.array([[rho, 1.0], [0.0, rho]]), np.array([[0.0], [1.0]]))


class _Quadratic:
    """Stable at 0 (Jacobian diag(0.9 + 0.3 x)), unstable away from it: the condition depends on the linearisation."""

    nx, nu, dt = 2, 1, 1.0
    x_min, x_max, u_min, u_max = np.full(2, -10.0), np.full(2, 10.0), np.full(1, -1.0), np.full(1, 1.0)

    def step(self, x, u):  # type: ignore[no-untyped-def]
        x, u = np.asarray(x), np.asarray(u)
        first = 0.9 * x[..., 0] + 0.15 * x[..., 0] ** 2 + x[..., 1]
        return np.stack([first, 0.9 * x[..., 1] + 0.15 * x[..., 1] ** 2 + u[..., 0]], -1)

    def jacobians(self, x, u):  # type: ignore[no-untyped-def]
        x = np.asarray(x)
        batch = x.shape[:-1]
        A = np.zeros((*batch, 2, 2))
        A[..., 0, 0] = 0.9 + 0.3 * x[..., 0]
        A[..., 0, 1] = 1.0
        A[..., 1, 1] = 0.9 + 0.3 * x[..., 1]
        B = np.zeros((*batch, 2, 1))
        B[..., 1, 0] = 1.0
        return A, B


def test_an_ill_conditioned_condensed_qp_warns_and_is_marked_inaccurate() -> None:
    """An unstable system over a long horizon: DAQP reports solved with a plan far from the optimum; the controller says so."""
    from convexmpc import ConditioningWarning
    from convexmpc.control.condensed_qp import MAX_CONDITION

    model = _unstable()
    x = np.array([3.0, -0.5])
    with pytest.warns(ConditioningWarning, match="condition number") as record:
        bad = LMPC(model, 100, backend="daqp", x_lin=np.zeros(2))
    assert record[0].filename == __file__  # attributed to the caller, not to the library
    assert bad.qp.condition > MAX_CONDITION
    sol = bad.step(x, np.zeros(2), np.zeros(1))
    assert sol.status is SolveStatus.SOLVED_INACCURATE and sol.qp_status == "solved inaccurate"
    assert model.u_min[0] <= sol.u[0] <= model.u_max[0]
    # the same system over a short horizon is well-conditioned: no warning, trusted plans
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConditioningWarning)
        good = LMPC(model, 10, backend="daqp", x_lin=np.zeros(2))
    assert good.qp.condition < 1e5
    assert good.step(x, np.zeros(2), np.zeros(1)).status is SolveStatus.SOLVED
    assert LMPC(TANK, 50, backend="daqp").qp.condition < 1e2


def test_the_sqp_on_an_ill_conditioned_condensed_qp_is_not_reported_solved() -> None:
    """NLMPC's SQP converges on DAQP's untrustworthy plans: its status says SOLVED_INACCURATE, as LMPC's does."""
    from convexmpc import ConditioningWarning

    with pytest.warns(ConditioningWarning):
        ctrl = NLMPC(_unstable(), 100, backend="daqp", x_setup=np.zeros(2))
    sol = ctrl.step(np.array([3.0, -0.5]), np.zeros(2), np.zeros(1))
    assert sol.status is SolveStatus.SOLVED_INACCURATE


def test_the_condition_follows_new_dynamics_and_weights() -> None:
    """Recomputed whenever the condensed matrices are rebuilt: at LTV-MPC's new linearisation, after set_weights."""
    from convexmpc import ConditioningWarning
    from convexmpc.control.condensed_qp import MAX_CONDITION

    ltv = LTVMPC(_Quadratic(), 60, backend="daqp", x_setup=np.zeros(2))  # stable at the setup point: no warning
    assert ltv.qp.condition < MAX_CONDITION
    x = np.array([1.0, 1.0])
    with pytest.warns(ConditioningWarning):
        sol = ltv.step(x, x, np.zeros(1))  # linearised where the model is unstable
    assert ltv.qp.condition > MAX_CONDITION and sol.status is SolveStatus.SOLVED_INACCURATE
    with pytest.warns(ConditioningWarning):
        lmpc = LMPC(_unstable(), 60, backend="daqp", x_lin=np.zeros(2))
    assert lmpc.step(np.array([3.0, -0.5]), np.zeros(2), np.zeros(1)).status is SolveStatus.SOLVED_INACCURATE
    lmpc.set_weights(Q=1e-4 * np.eye(2), R=[[1e4]])  # the input weight dominates: well-conditioned again
    assert lmpc.step(np.array([3.0, -0.5]), np.zeros(2), np.zeros(1)).status is SolveStatus.SOLVED
    assert lmpc.qp.condition < MAX_CONDITION


def test_auto_does_not_condense_an_ill_conditioned_qp() -> None:
    """``backend="auto"`` would condense this small QP by size; its condition sends it to the sparse form, quietly."""
    from convexmpc import ConditioningWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", ConditioningWarning)
        auto = LMPC(_unstable(1.5), 20, backend="auto", x_lin=np.zeros(2))
    assert choose_backend(auto.problem) == "daqp"
    assert auto.config.backend == "osqp" and isinstance(auto.qp, SparseMPCQP) and not isinstance(auto.qp, CondensedMPCQP)
    assert auto.step(np.array([3.0, -0.5]), np.zeros(2), np.zeros(1)).status is SolveStatus.SOLVED
    assert LMPC(TANK, backend="auto").config.backend == "daqp"


def test_a_failed_daqp_setup_falls_back_and_recovers() -> None:
    """DAQP refuses a Hessian its factorisation finds indefinite: no raw error, a fallback, and a new setup on new matrices."""
    from convexmpc import ConditioningWarning
    from convexmpc.qp.daqp_backend import DAQPBackend

    no_rows, bounds = np.zeros((0, 2)), np.ones(2)
    backend = DAQPBackend(np.array([[1.0, 2.0], [2.0, 1.0]]), np.zeros(2), no_rows, -bounds, bounds, np.zeros(0, np.intp))
    assert backend.setup_flag == -5
    v, _, flag, info = backend.solve()
    assert flag == -5 and info["iterations"] == 0 and np.all(v == 0)
    backend.cold_start()
    backend.update(f=np.ones(2))  # vectors alone: still not set up
    assert backend.setup_flag == -5
    backend.update(H=np.eye(2))
    assert backend.setup_flag is None
    v, _, flag, _ = backend.solve()
    assert flag == 1
    np.testing.assert_allclose(v, [-1.0, -1.0])
    # in a controller: the condensed Hessian of rho = 3 over 60 steps is beyond double precision
    with pytest.warns(ConditioningWarning):
        ctrl = LMPC(_unstable(3.0), 60, backend="daqp", x_lin=np.zeros(2))
    sol = ctrl.step(np.array([3.0, -0.5]), np.zeros(2), np.zeros(1))
    assert sol.status is SolveStatus.FALLBACK and sol.qp_status == "non-convex problem"
    assert -1.0 <= sol.u[0] <= 1.0


def test_a_condensed_result_with_non_finite_inputs_is_not_acceptable() -> None:
    ctrl = LMPC(TANK, backend="daqp")
    ctrl.step(TANK_REF[0], TANK_REF[0], TANK_REF[1])
    res = ctrl._last
    assert isinstance(res, CondensedResult) and res.acceptable
    bad = CondensedResult(np.full_like(res.v, np.nan), res._data, res._xm, res._fval, res._flag, res._lam, "solved", 1, 0.0)
    assert not bad.acceptable
