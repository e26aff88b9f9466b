"""target="references-l1": the steady state with the least mean absolute distance to all references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog, minimize

from convexmpc import LMPC, LTVMPC, OffsetFreeMPC
from convexmpc.targets.l1_lp import l1_box
from convexmpc.targets.references import affine_l1_target, l1_target
from plants import QuadrupleTank

MODEL = QuadrupleTank()


class _Box:
    def __init__(self, x_min, x_max, u_min, u_max) -> None:  # type: ignore[no-untyped-def]
        self.x_min, self.x_max, self.u_min, self.u_max = (np.asarray(v, dtype=float) for v in (x_min, x_max, u_min, u_max))


def _linprog_l1(M, m, r, w, box):  # type: ignore[no-untyped-def]
    """Oracle: min w.t s.t. -t <= M u + m - r <= t, box on u, state bounds on M u + m (HiGHS)."""
    nx, nu = M.shape
    eye = np.eye(nx)
    A = np.vstack([np.hstack([M, -eye]), np.hstack([-M, -eye]), np.hstack([M, 0 * eye]), np.hstack([-M, 0 * eye])])
    b = np.concatenate([r - m, m - r, box.x_max - m, m - box.x_min])
    bounds = [*zip(box.u_min, box.u_max, strict=True), *[(0, None)] * nx]
    return linprog(np.r_[np.zeros(nu), w], A_ub=A, b_ub=b, bounds=bounds, method="highs")


def test_vertex_enumeration_equals_linprog() -> None:
    """Random affine steady-state maps, weights and bounds (often active, sometimes infeasible)."""
    rng = np.random.default_rng(0)
    active = infeasible = 0
    for _ in range(400):
        M = rng.normal(0.0, 1.0, (4, 2))
        m = rng.normal(0.0, 1.0, 4)
        r = rng.normal(0.0, 1.5, 4)
        w = rng.uniform(0.1, 2.0, 4)
        box = _Box(rng.uniform(-3, -0.5, 4), rng.uniform(0.5, 3, 4), rng.uniform(-2, -0.1, 2), rng.uniform(0.1, 2, 2))
        u = l1_box(M, m, r, w, box)
        ref = _linprog_l1(M, m, r, w, box)
        if ref.status == 2:  # infeasible state bounds
            assert u is None
            infeasible += 1
            continue
        assert ref.status == 0 and u is not None
        x = M @ u + m
        assert (u >= box.u_min).all() and (u <= box.u_max).all()
        assert (x >= box.x_min - 1e-9).all() and (x <= box.x_max + 1e-9).all()
        assert float(np.abs(x - r) @ w) == pytest.approx(ref.fun, rel=1e-9, abs=1e-9)
        active += bool(np.isclose(x, box.x_min, atol=1e-9).any() or np.isclose(x, box.x_max, atol=1e-9).any())
    assert active > 20 and infeasible > 5, (active, infeasible)


def _slsqp_l1(model, xr, d, start, w):  # type: ignore[no-untyped-def]
    """Oracle: the epigraph NLP min w.t, -t <= x - xr <= t, x = step(x, u) + d, bounds (SLSQP)."""
    nx = 4

    def cons_eq(z):  # type: ignore[no-untyped-def]
        return model.step(z[:nx], z[nx : nx + 2]) + d - z[:nx]

    def cons_ineq(z):  # type: ignore[no-untyped-def]
        e = z[:nx] - xr
        t = z[nx + 2 :]
        return np.r_[t - e, t + e]

    z0 = np.r_[start[0], start[1], np.abs(start[0] - xr) + 1e-3]
    bounds = [*zip(model.x_min, model.x_max, strict=True), *zip(model.u_min, model.u_max, strict=True), *[(0, None)] * nx]
    res = minimize(
        lambda z: float(w @ z[nx + 2 :]),
        z0,
        method="SLSQP",
        bounds=bounds,
        constraints=[{"type": "eq", "fun": cons_eq}, {"type": "ineq", "fun": cons_ineq}],
        options={"ftol": 1e-14, "maxiter": 1000},
    )
    assert res.success, res.message
    return res.fun


@pytest.mark.parametrize("which", ["affine", "rk4"])
def test_l1_target_matches_nlp_oracle(which: str) -> None:
    model = LMPC(MODEL).prediction_model() if which == "affine" else MODEL
    w = np.ones(4)
    rng = np.random.default_rng(12)
    for pair in [(0.65, 0.65), (0.3, 0.3), (0.5, 0.75), (0.9, 0.75)]:
        xr, ur = MODEL.steady_state(*pair)
        xr = xr + rng.normal(0.0, 0.03, 4)  # references no steady state meets
        d = rng.normal(0.0, 5e-4, 4)
        if which == "affine":
            xs, us, ok = affine_l1_target(model.lin, xr, d, w, model)
        else:
            xs, us, ok = l1_target(model, xr, d, (np.array(xr), ur), w, iterations=20)
        assert ok
        np.testing.assert_allclose(model.step(xs, us) + d, xs, rtol=0, atol=1e-9)  # a steady state
        j = float(w @ np.abs(xs - xr))
        jo = _slsqp_l1(model, xr, d, (np.clip(xr, MODEL.x_min, MODEL.x_max), ur), w)
        assert j <= jo + 1e-8, (j, jo)
        assert j >= jo - 1e-6, (j, jo)  # the oracle is a local solver: equal, not better
        assert np.sum(np.abs(xs - xr) < 1e-9) >= 2  # two inputs: two references met exactly


def test_the_l1_target_meets_two_references_and_beats_least_squares_on_the_metric() -> None:
    from convexmpc.targets.references import least_squares_target

    xr, ur = MODEL.steady_state(0.5, 0.75)
    xr = xr + np.array([0.012, -0.014, 0.02, -0.01])
    d = np.zeros(4)
    xl, _, _ = l1_target(MODEL, xr, d, (xr, ur), np.ones(4))
    xq, _, _ = least_squares_target(MODEL, xr, d, (xr, ur), np.eye(4))
    assert np.abs(xl - xr).sum() < np.abs(xq - xr).sum()
    assert ((xq - xr) ** 2).sum() < ((xl - xr) ** 2).sum()  # each is best in its own norm


@pytest.mark.parametrize("make", [LMPC, LTVMPC], ids=["LMPC", "LTV-MPC"])
def test_offset_free_l1_mode_runs_and_targets_steady_states(make) -> None:  # type: ignore[no-untyped-def]
    ctrl = OffsetFreeMPC(make(MODEL), target="references-l1")
    xr, ur = MODEL.steady_state(0.5, 0.75)
    x = np.full(4, 0.6)
    for _ in range(50):
        sol = ctrl.step(x, xr, ur)
        assert (sol.u >= MODEL.u_min).all() and (sol.u <= MODEL.u_max).all()
        x = MODEL.step(x, 0.97 * sol.u)  # a plant with 3 % weaker pumps
    xs, _ = ctrl.target  # type: ignore[misc]
    assert ctrl.target_exact
    assert (xs >= MODEL.x_min).all() and (xs <= MODEL.x_max).all()


def test_warm_start_certificate_gives_the_enumerated_optimum() -> None:
    """With an L1Memo the last optimal vertex is taken when certified; the optimum never changes."""
    from convexmpc.targets.l1_lp import L1Memo

    rng = np.random.default_rng(5)
    M = rng.normal(0.0, 1.0, (4, 2))
    box = _Box(np.full(4, -5.0), np.full(4, 5.0), np.full(2, -3.0), np.full(2, 3.0))
    memo = L1Memo()
    m, r, w = rng.normal(0, 1, 4), rng.normal(0, 1, 4), np.ones(4)
    certified = 0
    for _ in range(300):  # a slowly moving problem, as from one control step to the next
        m = m + rng.normal(0.0, 0.02, 4)
        r = r + rng.normal(0.0, 0.02, 4)
        before = memo.active
        u_warm = l1_box(M, m, r, w, box, memo=memo)
        u_cold = l1_box(M, m, r, w, box)
        assert u_warm is not None and u_cold is not None
        jw, jc = float(np.abs(M @ u_warm + m - r) @ w), float(np.abs(M @ u_cold + m - r) @ w)
        assert jw == pytest.approx(jc, rel=1e-12, abs=1e-12)
        certified += before is not None and memo.active == before
    assert certified > 150, certified


def test_nan_references_are_refused() -> None:
    from convexmpc.errors import NotFiniteError

    box = _Box(np.full(4, -5.0), np.full(4, 5.0), np.full(2, -3.0), np.full(2, 3.0))
    M = np.array([[1.0, 0.2], [0.1, 1.0], [0.5, 0.5], [0.3, -0.4]])
    with pytest.raises(NotFiniteError, match="x_ref"):
        l1_box(M, np.zeros(4), np.array([0.1, np.nan, 0.0, 0.2]), np.ones(4), box)


def test_one_input_uses_linprog_and_lmpc_l1_target_works() -> None:
    """nu != 2: no vertex enumeration (review finding: the cached geometry assumed two inputs)."""
    from types import SimpleNamespace

    from convexmpc.model.derived import AffineStepModel
    from convexmpc.model.linearization import AffineModel
    from convexmpc.targets.affine import AffineTargets
    from convexmpc.targets.steady import Controlled

    A = np.diag([0.9, 0.8, 0.7])
    B = np.array([[0.1], [0.2], [0.05]])
    lin = AffineModel(A=A, B=B, c=np.zeros(3), x_lin=np.zeros(3), u_lin=np.zeros(1), dt=1.0)
    bounds = SimpleNamespace(nx=3, nu=1, dt=1.0, x_min=np.full(3, -10.0), x_max=np.full(3, 10.0), u_min=[-1.0], u_max=[1.0])
    pred = AffineTargets(AffineStepModel(lin, bounds), Controlled.of(None, 3))  # type: ignore[arg-type]
    xr = np.array([0.5, 1.0, 0.1])
    xs, us, ok = pred.l1_target(xr, np.zeros(3), np.ones(3))
    assert ok and -1.0 <= us[0] <= 1.0
    np.testing.assert_allclose(xs, np.linalg.solve(np.eye(3) - A, B[:, 0] * us[0]), atol=1e-12)
    grid = np.linspace(-1, 1, 20001)
    M = np.linalg.solve(np.eye(3) - A, B)[:, 0]
    best = np.abs(np.outer(grid, M) - xr).sum(1).min()
    assert np.abs(xs - xr).sum() <= best + 1e-9
