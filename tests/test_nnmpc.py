"""NN-MPC: the SQP core on a trained network (paper implementation 4)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from convexmpc import NNMPC, SolveStatus, simulate
from convexmpc.errors import ConfigurationError
from convexmpc.study.benchmark import PAPER_X0, paper_schedule, schedule_from_levels
from convexmpc.study.identify import data_simulator, load_shipped_model, shipped_model_path
from nn import Architecture, NetworkModel, TrainSettings, train
from nn.artifact import read_card
from plants import FinePlant, QuadrupleTank

N = 5


@pytest.fixture(scope="module")
def tank() -> QuadrupleTank:
    return QuadrupleTank()


@pytest.fixture(scope="module")
def small_model(tank: QuadrupleTank) -> NetworkModel:
    """A small network fitted to one-step pairs of the Torricelli model (15 epochs)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0.2, 1.3, (20000, 4))
    u = rng.uniform(0.0, 1.0, (20000, 2)) * tank.u_max
    inputs = np.hstack([u, x]).astype(np.float32)
    targets = tank.step(x, u).astype(np.float32)
    res = train(
        inputs,
        targets,
        architecture=Architecture(nx=4, nu=2, hidden=(10, 10), residual=True),
        settings=TrainSettings(epochs=15, progress=False),
    )
    return NetworkModel.like(tank, res.network())


def _rollout(model: NetworkModel, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    X = [x0]
    for k in range(U.shape[0]):
        X.append(model.step(X[-1], U[k]))
    return np.array(X)


def _cost(X: np.ndarray, U: np.ndarray, xr: np.ndarray, ur: np.ndarray, P: np.ndarray) -> float:
    dx, du = X - xr, U - ur
    return float((dx[:-1] ** 2).sum() + dx[-1] @ P @ dx[-1] + 0.01 * (du**2).sum())


def _slsqp(model: NetworkModel, x0, xr, ur, P, start) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The NLP written from scratch: single shooting over U, central-difference gradients."""
    lo, hi = model.x_min, model.x_max

    def fun(v: np.ndarray) -> float:
        U = v.reshape(N, 2)
        return _cost(_rollout(model, x0, U), U, xr, ur, P)

    def grad(v: np.ndarray) -> np.ndarray:
        h = 1e-7
        return np.array([(fun(v + h * e) - fun(v - h * e)) / (2 * h) for e in np.eye(v.size)])

    def cons(v: np.ndarray) -> np.ndarray:
        X = _rollout(model, x0, v.reshape(N, 2))[1:]
        return np.concatenate([(X - lo).ravel(), (hi - X).ravel()])

    res = minimize(
        fun,
        start.ravel(),
        jac=grad,
        method="SLSQP",
        bounds=list(zip(np.tile(model.u_min, N), np.tile(model.u_max, N), strict=True)),
        constraints=[{"type": "ineq", "fun": cons}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert res.success, res.message
    return res.x.reshape(N, 2)


def _cases(tank: QuadrupleTank, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        try:
            xr, ur = tank.steady_state(*rng.uniform(0.3, 0.9, 2))
        except ValueError:
            continue
        out.append((rng.uniform(0.3, 1.1, 4), xr, ur))
    return out


def test_nnmpc_agrees_with_slsqp_on_the_network(small_model: NetworkModel, tank: QuadrupleTank) -> None:
    for x, xr, ur in _cases(tank, 5, 11):
        ctrl = NNMPC(small_model)
        sol = ctrl.step(x, xr, ur)
        assert sol.status is SolveStatus.SOLVED
        U = _slsqp(small_model, x, xr, ur, ctrl.terminal_weight, np.clip(sol.U + 0.2, small_model.u_min, small_model.u_max))
        np.testing.assert_allclose(sol.u, U[0], atol=1e-4)
        X = _rollout(small_model, x, U)
        assert sol.objective <= _cost(X, U, xr, ur, ctrl.terminal_weight) * (1 + 1e-7) + 1e-12


def test_terminal_weight_is_dlyap_of_the_network_jacobian(small_model: NetworkModel, tank: QuadrupleTank) -> None:
    import control

    x, xr, ur = _cases(tank, 1, 3)[0]
    ctrl = NNMPC(small_model)
    sol = ctrl.step(x, xr, ur)
    A, _ = small_model.jacobians(x, np.clip(ur, small_model.u_min, small_model.u_max))  # first guess input after a reset
    assert sol.status is SolveStatus.SOLVED
    np.testing.assert_allclose(ctrl.terminal_weight, control.dlyap(A.T, np.eye(4)), rtol=1e-9, atol=1e-9)


def test_model_target_is_the_networks_equilibrium(small_model: NetworkModel, tank: QuadrupleTank) -> None:
    xr, ur = tank.steady_state(0.5, 0.75)
    ctrl = NNMPC(small_model, target="model", controlled=(0, 1))
    xs, us = ctrl.model_target(xr, ur)
    assert xs[:2] == pytest.approx(xr[:2], abs=1e-15)
    np.testing.assert_allclose(small_model.step(xs, us), xs, atol=1e-10)
    with pytest.raises(ConfigurationError, match="target"):
        NNMPC(small_model, target="torricelli")  # type: ignore[arg-type]


def test_shipped_model_card_matches_the_current_fine_plant() -> None:
    card = read_card(shipped_model_path())
    sim = data_simulator()
    assert card.plant_fingerprint == sim.fingerprint(), (
        "the shipped network was trained on another version of the fine plant: rerun "
        "`convexmpc generate-data` and `convexmpc identify` (see nn/models/README.md)"
    )
    assert card.dt == sim.dt


def test_nnmpc_closed_loop_on_the_fine_plant_stays_in_bounds() -> None:
    model = load_shipped_model()
    plant = FinePlant()
    sched = paper_schedule(plant)
    traj = simulate(plant, NNMPC(model), sched, PAPER_X0)
    assert traj.fallbacks == 0
    assert np.isfinite(traj.x).all()
    assert (traj.u >= plant.u_min - 1e-12).all() and (traj.u <= plant.u_max + 1e-12).all()
    # levels stay within the state bounds, up to a small excursion the plant/model mismatch allows
    assert (traj.x[1:] >= plant.x_min - 0.01).all() and (traj.x[1:] <= plant.x_max + 0.01).all()


def test_model_target_never_fails_mid_run() -> None:
    """The shipped network has no exact equilibrium at some set-points: the closest one in the bounds is used."""
    model = load_shipped_model()
    sched = schedule_from_levels(QuadrupleTank(), [(600.0, 0.65, 0.65), (1200.0, 0.5, 0.75)])
    traj = simulate(FinePlant(), NNMPC(model, target="model", controlled=(0, 1)), sched, PAPER_X0)
    assert np.isfinite(traj.x).all()
    assert (traj.u >= model.u_min).all() and (traj.u <= model.u_max).all()


def test_nnmpc_with_outputs_rates_and_a_polytope_is_a_fixed_point_of_the_cvxpy_formulation(small_model: NetworkModel) -> None:
    """The SQP on the network handles every feature of the problem: its plan is the QP's solution on its own linearisation."""
    from convexmpc import LinearConstraint, SolveStatus
    from convexmpc.control.cvxpy_formulation import CvxpyMPC
    from convexmpc.model.protocol import step_and_jacobians

    C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    ctrl = NNMPC(
        small_model,
        outputs=C,
        Q=np.eye(2),
        du_weight=0.1 * np.eye(2),
        du_min=-0.5,
        du_max=0.5,
        constraints=[LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.2)],
    )
    x = np.full(4, 0.6)
    for _ in range(3):
        sol = ctrl.step(x, [0.5, 0.75])
        assert sol.status is SolveStatus.SOLVED
        f, A, B = step_and_jacobians(small_model, sol.X[:-1], sol.U)
        c = f - np.einsum("kij,kj->ki", A, sol.X[:-1]) - np.einsum("kij,kj->ki", B, sol.U)
        refs = ctrl.qp.references
        ref = CvxpyMPC(ctrl.problem).solve(
            x, refs.y, refs.u, A, B, c, ctrl.terminal_weight, x_terminal=refs.x_terminal, u_prev=refs.u_prev
        )
        np.testing.assert_allclose(sol.U, ref.U, rtol=0, atol=5e-5)
        assert (sol.X[1:, 0] + sol.X[1:, 1]).max() <= 1.2 + 1e-6
        x = small_model.step(x, sol.u)
