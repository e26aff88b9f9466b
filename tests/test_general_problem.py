"""The general MPC problem (issue #15) against the CVXPY formulation, on three plants.

Every feature of the problem description — tracked outputs, input-rate weight and limits,
general linear constraints (hard and soft, input and state rows, chosen stages), terminal
equality and terminal sets, per-state soft bounds — is checked against
:class:`convexmpc.control.cvxpy_formulation.CvxpyMPC`, written independently from the maths:
LMPC's plan is the oracle's QP solution; LTV-MPC's is the oracle's QP on its step's
linearisation; a converged SQP plan (NLMPC) is the oracle's QP solution on the linearisation
along that plan (a fixed point).  Then: the online changes equal a rebuild, saving and
loading and pickling give the same plans, and random constraint sets never give an input
outside its bounds or a rate outside its limits.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from plants_for_tests import cstr, double_integrator

from convexmpc import LMPC, LTVMPC, NLMPC, ConfigurationError, SolveStatus
from convexmpc.control.constraints import LinearConstraint, SoftConstraints
from convexmpc.control.cvxpy_formulation import CvxpyMPC
from convexmpc.control.persistence import load_controller
from convexmpc.model.protocol import step_and_jacobians
from plants import QuadrupleTank

ORACLE = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}
TANK = QuadrupleTank()
CSTR = cstr()
DI = double_integrator()


def _oracle(ctrl: Any, x: np.ndarray, A: Any, B: Any, c: Any) -> Any:
    """The oracle's plan for the QP the controller just solved (its references, terminal weight and target)."""
    refs = ctrl.qp.references
    d = ctrl.qp.disturbance if ctrl.qp._d_preview is None else ctrl.qp.disturbance + ctrl.qp._d_preview
    ocp = CvxpyMPC(ctrl.problem)
    return ocp.solve(
        x, refs.y, refs.u, A, B, np.asarray(c) + d, ctrl.terminal_weight, x_terminal=refs.x_terminal, u_prev=refs.u_prev, **ORACLE
    )


def _check_against_oracle(ctrl: Any, sol: Any, x: np.ndarray, A: Any, B: Any, c: Any, tol: float = 1e-5) -> Any:
    assert sol.status in (SolveStatus.SOLVED, SolveStatus.SOLVED_INACCURATE), sol.qp_status
    ref = _oracle(ctrl, x, A, B, c)
    scale = 1.0 + np.abs(ref.U).max()
    np.testing.assert_allclose(sol.U, ref.U, rtol=0, atol=tol * scale)
    np.testing.assert_allclose(sol.X, ref.X, rtol=0, atol=tol * (1.0 + np.abs(ref.X).max()))
    assert sol.objective == pytest.approx(ref.objective, rel=1e-5, abs=1e-7)
    return ref


# ---- the cases: (model, controller options, state, output reference, input reference) ----------------

C_LEVELS = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
TANK_REF = TANK.steady_state(0.5, 0.75)


def _near_rest(u: np.ndarray) -> np.ndarray:
    """The steady state of LMPC's affine model for the input ``u`` (a start from which x_N = x_s is reachable)."""
    lin = LMPC(TANK).linear_model
    return np.linalg.solve(np.eye(4) - lin.A, lin.B @ u + lin.c)


def _tank_cases() -> dict[str, tuple[Any, dict[str, Any], np.ndarray, np.ndarray, np.ndarray | None]]:
    x0 = np.array([0.6, 0.6, 0.6, 0.6])
    xr, ur = TANK_REF
    rows = LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.18)  # h1 + h2 <= 1.18: active (the target has 1.25)
    pump = LinearConstraint(F=[[1.0, -1.0]], lower=-0.4, upper=0.4, stages=[0, 1])  # |qa - qb| <= 0.4 on two stages
    return {
        "outputs": (TANK, {"outputs": C_LEVELS, "Q": np.eye(2)}, x0, xr[:2], ur),
        "outputs_target": (TANK, {"outputs": C_LEVELS, "Q": np.eye(2)}, x0, xr[:2], None),
        "rate_weight": (TANK, {"du_weight": 0.5 * np.eye(2)}, x0, xr, ur),
        "rate_limits": (TANK, {"du_min": -0.2, "du_max": 0.2}, x0, xr, ur),
        "polytope_hard": (TANK, {"constraints": [rows]}, x0, xr, ur),
        "polytope_soft": (TANK, {"constraints": [LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.18, soft=2e3)]}, x0, xr, ur),
        "input_rows": (TANK, {"constraints": [pump]}, x0, xr, ur),
        "terminal_equality": (TANK, {"horizon": 30, "terminal": "equality"}, _near_rest(ur + np.array([0.1, -0.1])), xr, None),
        "terminal_set": (
            TANK,
            {"horizon": 10, "terminal": LinearConstraint(E=np.eye(4)[:2], lower=xr[:2] - 0.01, upper=xr[:2] + 0.01)},
            _near_rest(ur + np.array([0.1, -0.1])),
            xr,
            ur,
        ),
        "soft_per_state": (
            TANK,
            {"soft": SoftConstraints(l1=[1e3, 2e3, 3e3, 4e3], quadratic=[1, 2, 3, 4])},
            np.array([0.1, 0.6, 0.6, 1.35]),
            xr,
            ur,
        ),
        "everything": (
            TANK,
            {
                "outputs": C_LEVELS,
                "Q": np.diag([1.0, 2.0]),
                "du_weight": np.diag([0.1, 0.2]),
                "du_min": -0.5,
                "du_max": 0.5,
                "constraints": [rows, pump],
                "soft": SoftConstraints(l1=[1e3, 1e3, 5e2, 5e2]),
            },
            x0,
            xr[:2],
            None,
        ),
    }


def _cstr_cases() -> dict[str, tuple[Any, dict[str, Any], np.ndarray, np.ndarray, np.ndarray | None]]:
    x0 = np.array([0.9, 320.0])
    T_only = np.array([[0.0, 1.0]])
    return {
        "cstr_outputs_target": (
            CSTR,
            {"outputs": T_only, "Q": [[1.0]], "R": [[0.1]], "horizon": 10},
            x0,
            np.array([324.0]),
            None,
        ),
        "cstr_rate": (
            CSTR,
            {"outputs": T_only, "Q": [[1.0]], "R": [[0.1]], "du_min": -2.0, "du_max": 2.0, "horizon": 10},
            x0,
            np.array([330.0]),
            None,
        ),
        "cstr_polytope": (
            CSTR,
            {
                "outputs": T_only,
                "Q": [[1.0]],
                "R": [[0.1]],
                "horizon": 10,
                "constraints": [LinearConstraint(E=[[0.0, 1.0]], upper=321.0)],
            },
            x0,
            np.array([324.0]),
            None,
        ),
    }


def _di_cases() -> dict[str, tuple[Any, dict[str, Any], np.ndarray, np.ndarray, np.ndarray | None]]:
    x0 = np.array([-3.0, 0.0])
    pos = np.array([[1.0, 0.0]])
    return {
        "di_terminal_equality": (
            DI,
            {"outputs": pos, "Q": [[1.0]], "R": [[0.1]], "horizon": 40, "terminal": "equality"},
            x0,
            np.array([0.0]),
            None,
        ),
        "di_speed_row": (
            DI,
            {
                "outputs": pos,
                "Q": [[1.0]],
                "R": [[0.1]],
                "horizon": 30,
                "constraints": [LinearConstraint(E=[[0.0, 1.0]], lower=-0.5, upper=0.5)],
            },
            x0,
            np.array([0.0]),
            None,
        ),
        "di_rate_weight": (
            DI,
            {"outputs": pos, "Q": [[1.0]], "R": [[0.01]], "du_weight": [[5.0]], "horizon": 20},
            x0,
            np.array([0.0]),
            None,
        ),
    }


CASES = {**_tank_cases(), **_cstr_cases(), **_di_cases()}


def _make(cls: type, model: Any, options: dict[str, Any]) -> Any:
    opts = dict(options)
    horizon = opts.pop("horizon", 5)
    return cls(model, horizon, **opts)


@pytest.mark.parametrize("name", sorted(CASES))
def test_lmpc_equals_the_cvxpy_formulation(name: str) -> None:
    model, options, x0, yr, ur = CASES[name]
    ctrl = _make(LMPC, model, options)
    lin = ctrl.linear_model
    x = np.array(x0)
    for _k in range(4):  # the first step (no last input yet) and later ones (rate terms at stage 0)
        sol = ctrl.step(x, yr, ur)
        _check_against_oracle(ctrl, sol, x, lin.A, lin.B, lin.c)
        if ur is None:  # the target is a steady state of the model, its outputs as close as the bounds allow
            xs, us = sol.x_target, sol.u_target
            np.testing.assert_allclose(lin.A @ xs + lin.B @ us + lin.c, xs, rtol=0, atol=1e-9 * (1 + np.abs(xs).max()))
            if sol.target_exact:
                np.testing.assert_allclose(ctrl.problem.C @ xs, yr, rtol=0, atol=1e-8 * (1 + np.abs(yr).max()))
        x = model.step(x, sol.u)
    if ctrl.problem.rate_limited:
        assert ctrl.last_input is not None


@pytest.mark.parametrize(
    "name", ["outputs", "rate_limits", "polytope_soft", "terminal_set", "everything", "cstr_rate", "di_speed_row"]
)
def test_ltv_mpc_equals_the_cvxpy_formulation_on_its_linearisation(name: str) -> None:
    model, options, x0, yr, ur = CASES[name]
    ctrl = _make(LTVMPC, model, options)
    x = np.array(x0)
    for _ in range(3):
        sol = ctrl.step(x, yr, ur)
        lin = ctrl.linear_model
        _check_against_oracle(ctrl, sol, x, lin.A, lin.B, lin.c)
        x = model.step(x, sol.u)


@pytest.mark.parametrize(
    "name",
    [
        "outputs",
        "outputs_target",
        "rate_weight",
        "rate_limits",
        "polytope_hard",
        "input_rows",
        "everything",
        "cstr_polytope",
        "di_rate_weight",
    ],
)
def test_converged_sqp_plan_is_a_fixed_point_of_the_cvxpy_formulation(name: str) -> None:
    """The SQP linearises the dynamics only: at its solution, the QP on the linearisation along the plan returns the plan."""
    model, options, x0, yr, ur = CASES[name]
    ctrl = _make(NLMPC, model, options)
    x = np.array(x0)
    for _ in range(3):
        sol = ctrl.step(x, yr, ur)
        assert sol.status is SolveStatus.SOLVED
        f, A, B = step_and_jacobians(model, sol.X[:-1], sol.U)
        c = f - np.einsum("kij,kj->ki", A, sol.X[:-1]) - np.einsum("kij,kj->ki", B, sol.U)
        _check_against_oracle(ctrl, sol, x, A, B, c, tol=2e-5)
        for k in range(ctrl.horizon):  # and it is dynamically consistent
            np.testing.assert_allclose(
                sol.X[k + 1], model.step(sol.X[k], sol.U[k]), rtol=0, atol=1e-6 * (1 + np.abs(sol.X).max())
            )
        x = model.step(x, sol.u)


# ---- constraints are met, active and inactive --------------------------------------------------


def test_the_polytope_is_active_and_met_and_the_soft_one_gives_way() -> None:
    model, options, x0, xr, ur = CASES["polytope_hard"]
    sol = LMPC(model, **options).step(x0, xr, ur)
    sums = sol.X[1:, 0] + sol.X[1:, 1]
    assert sums.max() <= 1.18 + 1e-7 and sums.max() >= 1.18 - 1e-6  # active
    free = LMPC(model).step(x0, xr, ur)
    assert (free.X[1:, 0] + free.X[1:, 1]).max() > 1.18 + 1e-3  # it binds
    soft = LMPC(model, constraints=[LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.18, soft=1e-3)]).step(x0, xr, ur)
    assert soft.max_slack > 1e-3  # a weak penalty gives way ...
    exact = LMPC(model, **CASES["polytope_soft"][1]).step(x0, xr, ur)
    assert exact.max_slack < 1e-7  # ... a strong one is exact


def test_rate_limits_hold_from_the_last_input_and_conflicts_are_reported() -> None:
    xr, ur = TANK_REF
    ctrl = LMPC(TANK, du_min=-0.1, du_max=0.1)
    ctrl.reset(u_prev=[1.0, 1.0])
    x = np.full(4, 0.6)
    prev = np.array([1.0, 1.0])
    for _ in range(10):
        sol = ctrl.step(x, xr, ur)
        rates = np.diff(np.vstack([prev, sol.U]), axis=0)
        assert np.abs(rates).max() <= 0.1 + 1e-7
        prev = sol.u
        x = TANK.step(x, sol.u)
    ctrl.set_bounds(u_max=[0.5, 4.0])  # below the last input: the input bound wins, and the Solution says so
    sol = ctrl.step(x, xr, ur)
    assert sol.rate_conflict and sol.u[0] <= 0.5 + 1e-9
    assert not LMPC(TANK, du_min=-0.1, du_max=0.1).step(x, xr, ur).rate_conflict


def test_terminal_equality_reaches_the_target_and_infeasibility_is_a_status() -> None:
    model, options, x0, yr, ur = CASES["di_terminal_equality"]
    sol = _make(LMPC, model, options).step(x0, yr, ur)
    np.testing.assert_allclose(sol.X[-1], sol.x_target, atol=1e-7)
    short = LMPC(DI, 3, outputs=[[1.0, 0.0]], Q=[[1.0]], terminal="equality", soft=None)  # 3 steps cannot reach 0 from -3
    bad = short.step(x0, yr)
    assert bad.status is SolveStatus.FALLBACK  # reported, not raised
    assert np.abs(bad.u) <= 1.0 + 1e-12


# ---- steady targets from outputs -------------------------------------------------------------


def test_unreachable_output_reference_gives_the_closest_steady_state_and_is_flagged() -> None:
    ctrl = LMPC(TANK, outputs=C_LEVELS, Q=np.eye(2))
    sol = ctrl.step(np.full(4, 0.6), [1.35, 0.3])  # h1 high and h2 low: beyond what two pumps hold at rest
    assert not sol.target_exact and sol.reference_outside
    lin = ctrl.linear_model
    xs, us = sol.x_target, sol.u_target
    np.testing.assert_allclose(lin.A @ xs + lin.B @ us + lin.c, xs, atol=1e-9)
    # no steady state in the bounds is closer in h1, h2 (a grid over the inputs)
    M = np.linalg.solve(np.eye(4) - lin.A, lin.B)
    m = np.linalg.solve(np.eye(4) - lin.A, lin.c)
    g = np.stack(np.meshgrid(np.linspace(0, 3.26, 201), np.linspace(0, 4.0, 201)), -1).reshape(-1, 2)
    X = g @ M.T + m
    ok = ((X >= TANK.x_min) & (X <= TANK.x_max)).all(1)
    best = (((X[ok][:, :2] - [1.35, 0.3]) ** 2).sum(1)).min()
    assert ((xs[:2] - [1.35, 0.3]) ** 2).sum() <= best + 1e-9


def test_preview_anticipates_a_set_point_change() -> None:
    ctrl = LMPC(TANK, horizon=10, outputs=C_LEVELS, Q=np.eye(2))
    x = np.array(TANK_REF[0])
    now = np.tile([0.5, 0.75], (11, 1))
    later = now.copy()
    later[6:] = [0.6, 0.75]  # a set-point change six steps ahead
    held = ctrl.step(x, now)
    ctrl.reset()
    seen = ctrl.step(x, later)
    assert np.abs(seen.u - held.u).max() > 1e-3  # the plan acts before the change
    lin = ctrl.linear_model
    _check_against_oracle(ctrl, seen, x, lin.A, lin.B, lin.c)  # and is the optimum for the previewed references
    np.testing.assert_allclose(ctrl.problem.C @ seen.x_target, [0.6, 0.75], atol=1e-8)  # the target: the last row


def test_measured_disturbance_enters_the_prediction() -> None:
    ctrl = LMPC(TANK)
    xr, ur = TANK_REF
    d = np.array([0.0, 0.0, 0.002, 0.0])
    sol = ctrl.step(np.full(4, 0.6), xr, ur, d=d)
    lin = ctrl.linear_model
    np.testing.assert_allclose(sol.X[1], lin.A @ sol.X[0] + lin.B @ sol.u + lin.c + d, atol=1e-7)


# ---- online changes equal a rebuild ----------------------------------------------------------------


class _Rebounded:
    """``model`` with other bounds (a controller built on it has them from the start)."""

    def __init__(self, model: Any, **bounds: Any) -> None:
        self.inner = model
        self.nx, self.nu, self.dt = model.nx, model.nu, model.dt
        for name in ("x_min", "x_max", "u_min", "u_max"):
            setattr(self, name, np.asarray(bounds.get(name, getattr(model, name)), dtype=np.float64))
        if hasattr(model, "nominal_state"):
            self.nominal_state = model.nominal_state

    def step(self, x: Any, u: Any) -> Any:
        return self.inner.step(x, u)

    def jacobians(self, x: Any, u: Any) -> Any:
        return self.inner.jacobians(x, u)

    def derivatives(self, x: Any, u: Any) -> Any:
        return self.inner.derivatives(x, u)

    def continuous_jacobians(self, x: Any, u: Any) -> Any:
        return self.inner.continuous_jacobians(x, u)


@pytest.mark.parametrize("cls", [LMPC, LTVMPC, NLMPC])
def test_set_weights_equals_a_controller_built_with_them(cls: type) -> None:
    xr, ur = TANK_REF
    base = {"du_weight": 0.1 * np.eye(2)}
    new = {"Q": np.diag([2.0, 1.0, 0.5, 0.5]), "R": 0.05 * np.eye(2), "du_weight": 0.3 * np.eye(2)}
    online = cls(TANK, **base)
    x = np.full(4, 0.6)
    online.step(x, xr, ur)
    online.set_weights(**new)
    if cls is NLMPC:  # the SQP's terminal weight comes from its initial guess (the shifted plan): start both cold
        online.reset(u_prev=online.last_input)
    fresh = cls(TANK, **new)
    fresh.reset(u_prev=online.last_input)
    for _ in range(3):
        a, b = online.step(x, xr, ur), fresh.step(x, xr, ur)
        np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-6)
        assert a.objective == pytest.approx(b.objective, rel=1e-6)
        x = TANK.step(x, a.u)


@pytest.mark.parametrize("cls", [LMPC, NLMPC])
def test_set_bounds_equals_a_controller_built_with_them(cls: type) -> None:
    xr, ur = TANK_REF
    bounds = {"x_max": [1.0, 1.36, 1.3, 1.3], "u_max": [2.5, 3.0]}
    online = cls(TANK, du_min=-1.0, du_max=1.0)
    x = np.full(4, 0.6)
    online.step(x, xr, ur)
    online.set_bounds(**bounds, du_min=-0.3, du_max=0.3)
    if cls is NLMPC:  # the SQP's terminal weight comes from its initial guess (the shifted plan): start both cold
        online.reset(u_prev=online.last_input)
    fresh = (
        cls(_Rebounded(TANK, **bounds), du_min=-0.3, du_max=0.3, x_lin=TANK.nominal_state)
        if cls is LMPC
        else cls(_Rebounded(TANK, **bounds), du_min=-0.3, du_max=0.3)
    )
    fresh.reset(u_prev=online.last_input)
    for _ in range(3):
        a, b = online.step(x, xr, ur), fresh.step(x, xr, ur)
        np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-6)
        assert (a.U <= np.array(bounds["u_max"]) + 1e-9).all()
        x = TANK.step(x, a.u)


def test_online_changes_refuse_a_new_structure() -> None:
    ctrl = LMPC(TANK)
    with pytest.raises(ConfigurationError, match="du_weight"):
        ctrl.set_weights(du_weight=np.eye(2))
    with pytest.raises(ConfigurationError, match="du_min"):
        ctrl.set_bounds(du_min=-1.0)


# ---- save, load, pickle ---------------------------------------------------------------------------

FACTORIES: dict[str, Callable[[], Any]] = {
    "lmpc": lambda: LMPC(TANK, **CASES["everything"][1]),
    "ltv": lambda: LTVMPC(TANK, relinearize="state", **CASES["everything"][1]),
    "nlmpc": lambda: NLMPC(TANK, terminal=LinearConstraint(E=np.eye(4)[:2], lower=0.3, upper=1.0), du_weight=np.eye(2)),
}


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_saved_loaded_and_pickled_controllers_give_the_same_plans(name: str, tmp_path: Any) -> None:
    ctrl = FACTORIES[name]()
    path = tmp_path / f"{name}.json"
    ctrl.save(str(path))
    loaded = load_controller(path, TANK)
    unpickled = pickle.loads(pickle.dumps(ctrl))
    assert type(loaded) is type(ctrl) and type(unpickled) is type(ctrl)
    x = np.full(4, 0.6)
    yr = CASES["everything"][3] if not ctrl.problem.identity_outputs else TANK_REF[0]
    ur = None if not ctrl.problem.identity_outputs else TANK_REF[1]
    for _ in range(2):
        a = ctrl.step(x, yr, ur)
        for other in (loaded, unpickled):
            b = other.step(x, yr, ur)
            np.testing.assert_allclose(a.U, b.U, rtol=0, atol=1e-9)
        x = TANK.step(x, a.u)


def test_load_refuses_another_model(tmp_path: Any) -> None:
    path = tmp_path / "c.json"
    LMPC(TANK).save(str(path))
    with pytest.raises(ConfigurationError, match="dt"):
        load_controller(path, QuadrupleTank(dt=10.0))
    with pytest.raises(ConfigurationError, match="class"):
        load_controller(path, double_integrator())


# ---- random constraint sets never give an input outside its bounds or a rate outside its limits -----


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rate=st.floats(0.05, 2.0),
    cap=st.floats(0.5, 1.3),
    soft=st.booleans(),
    stages=st.lists(st.integers(1, 5), min_size=1, max_size=5),
    x=st.lists(st.floats(0.1, 1.4), min_size=4, max_size=4),
    u_prev=st.lists(st.floats(0.0, 3.26), min_size=2, max_size=2),
)
def test_random_constraint_sets_keep_inputs_and_rates_within_limits(
    rate: float, cap: float, soft: bool, stages: list[int], x: list[float], u_prev: list[float]
) -> None:
    rows = LinearConstraint(E=[[1.0, 0.0, 1.0, 0.0]], upper=2.0 * cap, soft=1e2 if soft else None, stages=stages)
    ctrl = LMPC(TANK, du_min=-rate, du_max=rate, constraints=[rows, LinearConstraint(F=[[1.0, 1.0]], upper=5.0)])
    ctrl.reset(u_prev=u_prev)
    xr, ur = TANK_REF
    sol = ctrl.step(np.array(x), xr, ur)
    assert np.isfinite(sol.u).all()
    assert (sol.U >= TANK.u_min - 1e-9).all() and (sol.U <= TANK.u_max + 1e-9).all()
    if sol.success:
        rates = np.diff(np.vstack([u_prev, sol.U]), axis=0)
        assert np.abs(rates).max() <= rate + 1e-6
        assert (sol.U.sum(axis=1) <= 5.0 + 1e-6).all()
