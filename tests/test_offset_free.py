"""Offset-free MPC: integrating disturbance, EKF, steady-state target, tracking."""

from __future__ import annotations

import numpy as np
import pytest

from convexmpc import LMPC, LTVMPC, NLMPC, Schedule, simulate
from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError
from convexmpc.estimation.kalman import DisturbanceEKF, EstimatorSettings
from convexmpc.estimation.offset_free import OffsetFreeMPC
from convexmpc.model.derived import AffineStepModel, ZOHStepModel
from convexmpc.model.protocol import step_and_jacobians
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, paper_schedule, schedule_from_levels
from convexmpc.targets.affine import AffineTargets
from convexmpc.targets.references import affine_references_target
from convexmpc.targets.setpoint import LastEvaluation, affine_setpoint_target, setpoint_system
from convexmpc.targets.setpoint import steady_target as _steady_target
from convexmpc.targets.steady import Controlled, within_bounds
from plants import FineEffects, FinePlant, QuadrupleTank

MODEL = QuadrupleTank()
LEVELS = Controlled.of((0, 1), 4)  # the set-points h1, h2


def steady_target(model, r, d, guess):  # type: ignore[no-untyped-def]
    """The set-point target on h1, h2."""
    return _steady_target(model, LEVELS, r, d, guess)


class BiasedPumps:
    """The Torricelli plant with pumps that deliver 5 % less than commanded plus 0.05 m³/h."""

    def __init__(self) -> None:
        self.model = QuadrupleTank()
        self.nx, self.nu, self.dt = 4, 2, 5.0
        self.x_min, self.x_max, self.u_min, self.u_max = MODEL.x_min, MODEL.x_max, MODEL.u_min, MODEL.u_max

    def steady_state(self, h1: float, h2: float):  # type: ignore[no-untyped-def]
        return self.model.steady_state(h1, h2)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.model.step(x, 0.95 * np.asarray(u) + 0.05)

    def jacobians(self, x: np.ndarray, u: np.ndarray):  # type: ignore[no-untyped-def]
        a, b = self.model.jacobians(x, 0.95 * np.asarray(u) + 0.05)
        return a, 0.95 * b


@pytest.mark.parametrize("make", [LMPC, LTVMPC, NLMPC], ids=["LMPC", "LTV-MPC", "NLMPC"])
def test_input_bias_is_removed(make) -> None:  # type: ignore[no-untyped-def]
    plant = BiasedPumps()
    sched = paper_schedule(MODEL)
    plain = steady_state_error(simulate(plant, make(MODEL), sched, PAPER_X0), sched)
    of = steady_state_error(simulate(plant, OffsetFreeMPC(make(MODEL), controlled=(0, 1)), sched, PAPER_X0), sched)
    assert plain.sse_mm > 1.0, "the bias must cause an offset without integral action"
    assert of.sse_mm < 0.01, f"offset-free sse_mm = {of.sse_mm:.4g} mm (plain {plain.sse_mm:.3f})"


def test_disturbance_estimate_converges_to_the_model_residual() -> None:
    plant = BiasedPumps()
    ctrl = OffsetFreeMPC(LMPC(MODEL), controlled=(0, 1))
    x_ref, u_ref = MODEL.steady_state(0.5, 0.75)
    traj = simulate(plant, ctrl, Schedule.constant(x_ref, u_ref, 4000.0), PAPER_X0)
    # at steady state the disturbance is what the predictor misses: y+ - f(y, u)
    f = ctrl.predictor.step(traj.x[-2], traj.u[-1])
    np.testing.assert_allclose(ctrl.d_hat, traj.x[-1] - f, atol=1e-9)
    xs, _us = ctrl.target
    np.testing.assert_allclose(xs, traj.x[-1], atol=1e-8)  # the plant sits at the target
    assert xs[:2] == pytest.approx(x_ref[:2], abs=1e-12)


def test_fine_plant_controlled_levels_are_offset_free() -> None:
    """h1, h2 reach their set-points; h3, h4 keep the plant's own steady-state difference."""
    plant = FinePlant()
    sched = schedule_from_levels(MODEL, [(3000.0, 0.65, 0.65), (6000.0, 0.5, 0.75)])
    for make in (LMPC, NLMPC):
        err = steady_state_error(simulate(plant, OffsetFreeMPC(make(MODEL), controlled=(0, 1)), sched, PAPER_X0), sched)
        plain = steady_state_error(simulate(plant, make(MODEL), sched, PAPER_X0), sched)
        assert (err.per_segment_tank_mm[:, :2] < 0.1).all(), err.per_segment_tank_mm
        assert (plain.per_segment_tank_mm[:, :2] > 1.0).all()


def test_noisy_runs_are_reproducible_and_better_on_h1_h2() -> None:
    plant = FinePlant(effects=FineEffects.all_on())
    sched = schedule_from_levels(MODEL, [(3000.0, 0.65, 0.65)])
    a = simulate(plant, OffsetFreeMPC(LMPC(MODEL), controlled=(0, 1)), sched, PAPER_X0, seed=4)
    b = simulate(plant, OffsetFreeMPC(LMPC(MODEL), controlled=(0, 1)), sched, PAPER_X0, seed=4)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    of = steady_state_error(a, sched).per_tank_mm
    plain = steady_state_error(simulate(plant, LMPC(MODEL), sched, PAPER_X0, seed=4), sched).per_tank_mm
    assert (of[:2] < plain[:2]).all(), (of, plain)


def test_predictors_match_the_controllers_models() -> None:
    lmpc, ltv, nl = LMPC(MODEL), LTVMPC(MODEL), NLMPC(MODEL)
    assert isinstance(lmpc.prediction_model(), AffineStepModel)
    assert isinstance(ltv.prediction_model(), ZOHStepModel)
    assert nl.prediction_model() is MODEL
    x, u = np.array([0.4, 0.9, 0.5, 0.7]), np.array([1.2, 2.1])
    lin = lmpc.linear_model
    np.testing.assert_allclose(lmpc.prediction_model().step(x, u), lin.A @ x + lin.B @ u + lin.c, atol=1e-15)
    # the ZOH predictor is LTV-MPC's one-step prediction at its own linearisation point
    ltv.step(x, MODEL.steady_state(0.5, 0.5)[0], MODEL.steady_state(0.5, 0.5)[1])
    zp = ZOHStepModel(MODEL).step(x, u)
    np.testing.assert_allclose(zp, MODEL.step(x, u), atol=1e-5)  # close to the RK4 flow, not equal


def test_steady_target_meets_the_equation_and_falls_back_inside_bounds() -> None:
    d = np.array([1e-4, -2e-4, 5e-5, 0.0])
    xr, ur = MODEL.steady_state(0.5, 0.75)
    xs, us, exact = steady_target(MODEL, xr[:2], d, (xr, ur))
    assert exact
    np.testing.assert_allclose(MODEL.step(xs, us) + d, xs, atol=1e-11)
    # a set-point whose exact target needs more than the pumps give: bounded least squares
    xr2, ur2 = MODEL.steady_state(1.3, 1.3, check_bounds=False)
    xs2, us2, exact2 = steady_target(MODEL, xr2[:2], np.zeros(4), (xr2, ur2))
    assert not exact2
    assert (us2 >= MODEL.u_min - 1e-12).all() and (us2 <= MODEL.u_max + 1e-12).all()
    assert (xs2 <= MODEL.x_max + 1e-12).all()


class CountingTank:
    """The Torricelli model, counting its ``step_and_jacobians`` calls (the other attributes are the tank's)."""

    def __init__(self) -> None:
        self.model = QuadrupleTank()
        self.calls = 0

    def step_and_jacobians(self, x, u):  # type: ignore[no-untyped-def]
        self.calls += 1
        return self.model.step_and_jacobians(x, u)

    def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
        return getattr(self.model, name)


def test_newton_memo_reuses_the_last_evaluation_and_changes_nothing() -> None:
    # an offset-free sequence: the same set-points, a disturbance estimate that moves each step
    model, memo = CountingTank(), LastEvaluation()
    xr, ur = MODEL.steady_state(0.5, 0.75)
    guess_memo = guess_plain = (xr, ur)
    plain_calls = 0
    for k in range(6):
        d = 1e-4 * np.array([np.sin(k), np.cos(k), 0.5, -0.2])
        before = model.calls
        got = _steady_target(model, LEVELS, xr[:2], d, guess_memo, memo=memo)
        memo_calls = model.calls - before
        before = model.calls
        ref = _steady_target(model, LEVELS, xr[:2], d, guess_plain)
        plain_calls = model.calls - before
        assert got[2] and ref[2]
        np.testing.assert_array_equal(got[0], ref[0])  # bit for bit: the memo only skips a repeated evaluation
        np.testing.assert_array_equal(got[1], ref[1])
        if k > 0:  # from the previous target: its evaluation is in the memo
            assert memo_calls == plain_calls - 1
        guess_memo, guess_plain = (got[0], got[1]), (ref[0], ref[1])
    assert plain_calls >= 2
    # a repeated point is answered from the memo; clear() forgets it
    f, _, _ = memo.evaluate(model, xr, ur)
    f2, _, _ = memo.evaluate(model, xr, ur)
    assert f2 is f
    memo.clear()
    before = model.calls
    memo.evaluate(model, xr, ur)
    assert model.calls == before + 1


def test_estimator_settings_and_errors() -> None:
    with pytest.raises(ConfigurationError, match="disturbance_noise"):
        EstimatorSettings(disturbance_noise=0.0)
    ekf = DisturbanceEKF(MODEL)
    with pytest.raises(ConfigurationError, match="correct"):
        ekf.x_hat  # noqa: B018
    ekf.correct(np.full(4, 0.6))
    assert ekf.d_hat == pytest.approx(np.zeros(4))
    with pytest.raises(ConfigurationError, match="set_disturbance"):
        OffsetFreeMPC(object())


class _NotMarkedAffine:
    """An affine predictor without the ``affine`` flag: the filter runs the time-varying recursion."""

    def __init__(self, inner: AffineStepModel) -> None:
        self.inner = inner
        self.nx, self.nu, self.dt = inner.nx, inner.nu, inner.dt
        self.x_min, self.x_max, self.u_min, self.u_max = inner.x_min, inner.x_max, inner.u_min, inner.u_max

    def step(self, x, u):  # type: ignore[no-untyped-def]
        return self.inner.step(x, u)

    def jacobians(self, x, u):  # type: ignore[no-untyped-def]
        return self.inner.jacobians(x, u)


def test_affine_filter_is_the_limit_of_the_time_varying_kalman_filter() -> None:
    """LMPC's filter uses the DARE gain; the time-varying Kalman filter on the same model converges to it."""
    pred = LMPC(MODEL).prediction_model()
    assert isinstance(pred, AffineStepModel)
    fast = DisturbanceEKF(pred)
    slow = DisturbanceEKF(_NotMarkedAffine(pred))
    assert fast.steady_state and not slow.steady_state
    plant = BiasedPumps()
    rng = np.random.default_rng(5)
    x = np.full(4, 0.6)
    u = np.array([1.6, 1.9])
    for k in range(3000):
        y = x + rng.normal(0.0, 1e-3, 4)
        fast.correct(y)
        slow.correct(y)
        if k % 200 == 0:
            u = rng.uniform([0.5, 0.5], [3.0, 3.5])
        fast.predict(u)
        slow.predict(u)
        x = plant.step(x, u)
    # the covariance recursion reached the Riccati solution; the estimates coincide
    np.testing.assert_allclose(slow.covariance, fast.covariance, rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(slow.x_hat, fast.x_hat, rtol=0, atol=1e-9)
    np.testing.assert_allclose(slow.d_hat, fast.d_hat, rtol=0, atol=1e-9)


def _slsqp_setpoint_fallback(model, r, d):  # type: ignore[no-untyped-def]
    """Oracle: min |x[:2] - r|^2 s.t. x = step(x, u) + d and the bounds (SLSQP from several starts)."""
    from scipy.optimize import minimize

    bounds = list(zip(np.r_[model.x_min, model.u_min], np.r_[model.x_max, model.u_max], strict=True))
    best = np.inf
    for u0 in ([0.5, 0.5], [1.6, 2.0], [3.0, 3.5], [0.1, 3.8], [3.2, 0.1]):
        lin = getattr(model, "lin", None)
        x0 = (
            np.clip(np.linalg.solve(np.eye(4) - lin.A, lin.B @ u0 + lin.c + d), model.x_min, model.x_max)
            if lin is not None
            else np.full(4, 0.7)
        )
        res = minimize(
            lambda z: float(((z[:2] - r) ** 2).sum()),
            np.r_[x0, u0],
            method="SLSQP",
            bounds=bounds,
            constraints=[{"type": "eq", "fun": lambda z: model.step(z[:4], z[4:]) + d - z[:4]}],
            options={"ftol": 1e-15, "maxiter": 500},
        )
        if res.success:
            best = min(best, float(res.fun))
    return best


def test_affine_target_equals_the_general_method() -> None:
    """Closed form (cached inverse) and its BVLS fallback against Newton and scipy's nonlinear least squares."""
    pred = LMPC(MODEL).prediction_model()
    assert isinstance(pred, AffineStepModel)
    targets = AffineTargets(pred, LEVELS)
    rng = np.random.default_rng(9)
    kinds = set()
    for _ in range(40):
        h = rng.uniform(0.3, 0.8)
        r = np.array([h, h + rng.uniform(-0.1, 0.1)])
        d = rng.normal(0.0, 1e-3, 4)
        xs, us, exact = targets.target(r, d)
        xn, un, exact_n = steady_target(pred, r, d, MODEL.steady_state(0.5, 0.5))
        assert exact == exact_n
        kinds.add(exact)
        assert within_bounds(MODEL, xs, us)
        np.testing.assert_allclose(pred.step(xs, us) + d, xs, rtol=0, atol=1e-12)  # always a steady state
        if exact:
            np.testing.assert_array_equal(xs[:2], r)
            np.testing.assert_allclose(np.r_[xs, us], np.r_[xn, un], rtol=0, atol=1e-9)
        else:  # the steady state in the bounds closest to the set-points, against SLSQP on that problem
            j = float(((xs[:2] - r) ** 2).sum())
            jo = _slsqp_setpoint_fallback(pred, r, d)
            assert jo - 1e-9 <= j <= jo + 1e-10, (j, jo)
    assert kinds == {True, False}, "both the closed form and the fallback must be exercised"


@pytest.mark.parametrize("refs", [False, True], ids=["setpoints", "references"])
def test_ltv_target_is_the_steady_state_of_this_steps_linearisation(refs: bool) -> None:
    """LTV-MPC+OF: the target is a steady state of the model the QP predicts with, and the filter uses it too."""
    plant = BiasedPumps()
    ctrl = OffsetFreeMPC(LTVMPC(MODEL), target="references" if refs else "setpoints", controlled=(0, 1))
    x_ref, u_ref = MODEL.steady_state(0.5, 0.75)
    W = ctrl.controller.problem.Q
    x = np.full(4, 0.6)
    for _ in range(40):
        sol = ctrl.step(x, x_ref, u_ref)
        lin = ctrl.controller.linear_model
        assert lin is not None
        np.testing.assert_array_equal(lin.x_lin, sol.X[0])  # linearised once, at the estimate
        d = ctrl.controller.disturbance
        xs, us = ctrl.target
        assert within_bounds(MODEL, xs, us)
        if ctrl.target_exact:
            np.testing.assert_allclose(lin.predict(xs, us) + d, xs, rtol=0, atol=1e-12)
        again = (
            affine_references_target(lin, x_ref, d, W, MODEL)
            if refs
            else affine_setpoint_target(lin, LEVELS, x_ref[:2], d, MODEL)
        )
        np.testing.assert_allclose(np.r_[xs, us], np.r_[again[0], again[1]], rtol=0, atol=1e-12)
        # the filter predicted with the same model and the applied input
        np.testing.assert_allclose(ctrl.x_hat, lin.predict(sol.X[0], sol.u) + d, rtol=0, atol=1e-15)
        x = plant.step(x, sol.u)


# --------------------------------------------------------------------------------------
# missing readings (sensor dropout): the filter predicts instead of correcting
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("affine", [True, False], ids=["steady-state KF", "EKF"])
def test_filter_skips_missing_readings(affine: bool) -> None:
    pred = LMPC(MODEL).prediction_model() if affine else MODEL
    ekf = DisturbanceEKF(pred)
    with pytest.raises(NotFiniteError, match="first measurement"):
        ekf.correct([np.nan, 0.6, 0.6, 0.6])
    ekf.correct(np.full(4, 0.6))
    ekf.predict([1.6, 1.9])
    z0 = np.r_[ekf.x_hat, ekf.d_hat]
    ekf.correct(np.full(4, np.nan))  # nothing read: the prediction stands
    np.testing.assert_array_equal(np.r_[ekf.x_hat, ekf.d_hat], z0)
    y = ekf.x_hat + np.array([0.0, 0.01, 0.0, 0.0])
    y[0] = np.nan
    ekf.correct(y)  # tank 2 read 1 cm above the prediction: its estimate moves towards it
    assert ekf.x_hat[1] > z0[1] + 1e-4
    with pytest.raises(NotFiniteError, match="y"):
        ekf.correct([np.inf, 0.6, 0.6, 0.6])


def test_offset_free_rides_through_a_sensor_dropout() -> None:
    """Tank 1's reading is missing for 600 s: predicting it keeps the loop inside the bounds; holding it does not."""
    from plants.faults import FaultyPlant, SensorDropout

    class HoldLast:  # the same controller without the missing-reading capability: simulate holds the last value
        def __init__(self) -> None:
            self.inner = OffsetFreeMPC(LMPC(MODEL), controlled=(0, 1))

        def step(self, y, x_ref, u_ref):  # type: ignore[no-untyped-def]
            return self.inner.step(y, x_ref, u_ref)

        def reset(self) -> None:
            self.inner.reset()

    sched = paper_schedule(MODEL)
    fault = SensorDropout(sensors=(1,), start=3000.0, stop=3600.0)
    runs = {}
    for name, ctrl in (("predict", OffsetFreeMPC(LMPC(MODEL), controlled=(0, 1))), ("hold", HoldLast())):
        plant = FaultyPlant(FinePlant(effects=FineEffects.noise_free()), (fault,))
        runs[name] = simulate(plant, ctrl, sched, np.full(4, 0.6))
    for traj in runs.values():
        assert traj.dropouts == 120 and np.isfinite(traj.u).all()
    below = {k: float((MODEL.x_min - t.x).max()) for k, t in runs.items()}
    assert below["predict"] <= 0.0, below  # never below the 0.2 m bound
    assert below["hold"] > 1e-3, below  # the frozen reading is read as a disturbance


def test_zoh_target_equals_the_exact_steady_state_of_the_zoh_predictor() -> None:
    """LTV-MPC's target on its ZOH predictor (relinearised along the plan) meets x = step(x, u) + d to 1e-9."""
    pred = ZOHStepModel(MODEL)
    rng = np.random.default_rng(4)
    guess = MODEL.steady_state(0.5, 0.75)
    for _ in range(10):
        h = rng.uniform(0.4, 0.8)
        r = np.array([h, h + rng.uniform(-0.1, 0.1)])
        d = rng.normal(0.0, 5e-4, 4)
        xs, us, exact = steady_target(pred, r, d, guess)
        assert exact
        np.testing.assert_array_equal(xs[:2], r)
        assert np.abs(pred.step(xs, us) + d - xs).max() < 1e-9
        guess = (xs, us)


# --------------------------------------------------------------------------------------
# target="references": the steady state closest to all four references
# --------------------------------------------------------------------------------------
def _slsqp_target(model, xr, d, guess, W):  # type: ignore[no-untyped-def]
    """Oracle: min (x - xr)' W (x - xr) s.t. x = f(x, u) + d, input and state bounds, by SLSQP."""
    from scipy.optimize import minimize

    nx = 4

    def cost(z):  # type: ignore[no-untyped-def]
        e = z[:nx] - xr
        return float(e @ W @ e)

    def eq(z):  # type: ignore[no-untyped-def]
        return model.step(z[:nx], z[nx:]) + d - z[:nx]

    bounds = list(zip(np.r_[model.x_min, model.u_min], np.r_[model.x_max, model.u_max], strict=True))
    res = minimize(
        cost,
        np.r_[guess[0], guess[1]],
        method="SLSQP",
        bounds=bounds,
        constraints=[{"type": "eq", "fun": eq}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert res.success, res.message
    return res.x[:nx], res.x[nx:], res.fun


@pytest.mark.parametrize("which", ["affine", "rk4"])
def test_least_squares_target_matches_nlp_oracle(which: str) -> None:
    from convexmpc.targets.references import least_squares_target

    model = LMPC(MODEL).prediction_model() if which == "affine" else MODEL
    W = np.eye(4)
    rng = np.random.default_rng(11)
    for xr_pair in [(0.65, 0.65), (0.3, 0.3), (0.5, 0.75), (0.9, 0.75)]:
        xr, ur = MODEL.steady_state(*xr_pair)
        xr = xr + rng.normal(0.0, 0.03, 4)  # references no steady state meets (as the fine plant's)
        xr[:2] = xr_pair
        d = rng.normal(0.0, 5e-4, 4)
        xs, us, ok = least_squares_target(model, xr, d, (np.array(xr), ur), W, iterations=20)
        assert ok
        np.testing.assert_allclose(model.step(xs, us) + d, xs, rtol=0, atol=1e-9)  # a steady state
        assert (us >= MODEL.u_min).all() and (us <= MODEL.u_max).all()
        start = (np.clip(xr, MODEL.x_min, MODEL.x_max), np.clip(ur + 0.3, MODEL.u_min, MODEL.u_max))  # not our answer
        _xo, uo, jo = _slsqp_target(model, xr, d, start, W)
        j = float((xs - xr) @ W @ (xs - xr))
        assert j <= jo * (1 + 1e-6) + 1e-12, (j, jo)
        np.testing.assert_allclose(us, uo, rtol=0, atol=1e-4)
        # and it is closer to the references than the set-point target (h1, h2 exact)
        xe, _ue, _ = steady_target(model, xr[:2], d, (xr, ur))
        assert j <= float((xe - xr) @ W @ (xe - xr)) + 1e-15


def test_offset_free_references_target_beats_the_plain_controller_on_the_four_tank_metric() -> None:
    plant = FinePlant(effects=FineEffects.noise_free())
    sched = paper_schedule(MODEL)
    plain = steady_state_error(simulate(plant, LMPC(MODEL), sched, PAPER_X0), sched).sse_mm
    of4 = steady_state_error(
        simulate(FinePlant(effects=FineEffects.noise_free()), OffsetFreeMPC(LMPC(MODEL), target="references"), sched, PAPER_X0),
        sched,
    ).sse_mm
    assert of4 < 0.8 * plain, (of4, plain)  # 7.5 vs 11.7 mm when written


def test_offset_free_target_option_is_validated() -> None:
    with pytest.raises(ConfigurationError, match="target"):
        OffsetFreeMPC(LMPC(MODEL), target="all")


def test_least_squares_target_is_always_a_steady_state() -> None:
    """A weight too weak to fix the inputs (rank 1 < 2 inputs) falls back to the set-point target, never to the guess."""
    from convexmpc.targets.references import least_squares_target

    xr, ur = MODEL.steady_state(0.5, 0.75)
    xr = xr + np.array([0.0, 0.0, 0.1, -0.3])
    d = np.array([1e-3, 0.0, 0.0, 0.0])
    xs, us, ok = least_squares_target(MODEL, xr, d, (xr, ur), np.diag([0.0, 0.0, 0.0, 1.0]))
    assert not ok
    np.testing.assert_allclose(MODEL.step(xs, us) + d, xs, rtol=0, atol=1e-9)
    ctrl = OffsetFreeMPC(LMPC(MODEL, Q=np.diag([0.0, 0.0, 0.0, 1.0])), target="references")
    sol = ctrl.step(xr, xr, ur)  # no LinAlgError from the closed form
    assert np.isfinite(sol.u).all()
    xs, us = ctrl.target  # type: ignore[misc]
    np.testing.assert_allclose(ctrl.predictor.step(xs, us) + ctrl.d_hat, xs, rtol=0, atol=1e-9)


def test_ltv_linearization_is_reused_only_for_the_same_state_and_last_input() -> None:
    ctrl = LTVMPC(MODEL)
    x_ref, u_ref = MODEL.steady_state(0.5, 0.75)
    x0 = np.full(4, 0.6)
    ctrl.step_linearization(x0, [0.5, 0.5])  # a seed input other than the one step() is given
    ctrl.step(x0, x_ref, u_ref)
    np.testing.assert_array_equal(ctrl.linear_model.u_lin, u_ref)  # linearised at step()'s own last input
    lin = ctrl.step_linearization(x0 + 0.01, u_ref)  # now the last input is step()'s: reused
    ctrl.step(x0 + 0.01, x_ref, u_ref)
    assert ctrl.linear_model is lin
    # a seed outside the input box is clipped, not refused (step() checks its own u_ref)
    OffsetFreeMPC(LTVMPC(MODEL), controlled=(0, 1)).step(x0, x_ref, MODEL.u_max + 1.0)


def test_nonlinear_setpoint_fallback_is_the_closest_steady_state() -> None:
    """Set-points no steady state in the bounds meets: the RK4 model's target is still a steady state, the closest one."""
    cases = [((1.3, 1.3), np.zeros(4)), ((0.25, 1.2), np.array([0.0, 0.0, 2e-3, 0.0])), ((0.9, 0.3), np.zeros(4))]
    for r, d in cases:
        r = np.array(r)
        xs, us, exact = steady_target(MODEL, r, d, MODEL.steady_state(0.5, 0.5))
        assert not exact
        assert within_bounds(MODEL, xs, us)
        np.testing.assert_allclose(MODEL.step(xs, us) + d, xs, rtol=0, atol=1e-9)  # a steady state, not nearly one
        j = float(((xs[:2] - r) ** 2).sum())
        jo = _slsqp_setpoint_fallback(MODEL, r, d)
        assert jo - 1e-9 <= j <= jo + 1e-9, (r, j, jo)


# --------------------------------------------------------------------------------------
# partial measurement: y = C_m x, output matrix in the filter, disturbance models
# --------------------------------------------------------------------------------------
LEVELS_ONLY = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


@pytest.mark.parametrize("make", [LMPC, LTVMPC, NLMPC], ids=["LMPC", "LTV-MPC", "NLMPC"])
def test_offset_free_with_only_h1_h2_measured_on_the_fine_plant(make) -> None:  # type: ignore[no-untyped-def]
    """Two sensors (h1, h2), input disturbances: the levels reach their set-points on the fine plant."""
    ctrl = OffsetFreeMPC(make(MODEL, outputs=LEVELS_ONLY, Q=np.eye(2)), measured=(0, 1))
    assert ctrl.disturbance_model.kind == "input" and ctrl.target_mode == "outputs"
    plant = FinePlant(effects=FineEffects.noise_free())
    plant.reset(np.full(4, 0.6))
    for _ in range(1200):  # 6000 s at one set-point
        sol = ctrl.step(plant.measure()[:2], [0.5, 0.75])
        plant.advance(sol.u)
    np.testing.assert_allclose(plant.true_state()[:2], [0.5, 0.75], rtol=0, atol=1e-5)  # < 0.01 mm
    assert sol.target_exact


def test_partial_measurement_checks_observability() -> None:
    with pytest.raises(ConfigurationError, match=r"not observable"):
        OffsetFreeMPC(LMPC(MODEL, outputs=LEVELS_ONLY[:1], Q=np.eye(1)), measured=(0,))  # one sensor, two disturbances
    with pytest.raises(ConfigurationError, match=r"tracked outputs must be measured"):
        OffsetFreeMPC(LMPC(MODEL, outputs=LEVELS_ONLY, Q=np.eye(2)), measured=(0,))  # h2 tracked, not measured
    with pytest.raises(ConfigurationError, match="state disturbance"):
        OffsetFreeMPC(LMPC(MODEL, outputs=LEVELS_ONLY, Q=np.eye(2)), measured=(0, 1), disturbance="state")
    with pytest.raises(ConfigurationError, match="outputs"):
        OffsetFreeMPC(LMPC(MODEL), measured=(0, 1), target="setpoints")


def test_output_disturbance_model_is_offset_free_when_the_target_stays_inside() -> None:
    ctrl = OffsetFreeMPC(NLMPC(MODEL, outputs=LEVELS_ONLY, Q=np.eye(2)), measured=(0, 1), disturbance="output")
    plant = BiasedPumps()
    x = np.full(4, 0.6)
    for _ in range(1000):
        sol = ctrl.step(x[:2], [0.6, 0.6])
        x = plant.step(x, sol.u)
    assert ctrl.disturbance_model.kind == "output"
    np.testing.assert_allclose(x[:2], [0.6, 0.6], rtol=0, atol=1e-6)


def test_filter_with_an_output_matrix_equals_the_kalman_filter_by_hand() -> None:
    """The EKF on an affine model with y = C_m x: one step against the textbook formulas."""
    from convexmpc.estimation.kalman import DisturbanceModel

    pred = LMPC(MODEL).prediction_model()
    dm = DisturbanceModel.of(4, (0, 1), "output")
    settings = EstimatorSettings(state_noise=[1e-8, 2e-8, 3e-8, 4e-8], measurement_noise=[1e-6, 4e-6], relative=False)
    ekf = DisturbanceEKF(pred, settings, dm, x_guess=[0.6, 0.6, 0.5, 0.5])
    ekf.correct([0.61, 0.59])
    z0, P0 = np.r_[ekf.x_hat, ekf.d_hat], ekf.covariance
    assert np.allclose(z0[:2], [0.61, 0.59]) and np.allclose(z0[2:4], [0.5, 0.5])  # unmeasured: from the guess
    u = np.array([1.6, 1.9])
    ekf.predict(u)
    A, B = pred.A, pred.B
    F = np.block([[A, np.zeros((4, 2))], [np.zeros((2, 4)), np.eye(2)]])
    Qw = np.diag([1e-8, 2e-8, 3e-8, 4e-8, 1e-7, 1e-7])
    zp = np.r_[A @ z0[:4] + B @ u + pred.c, z0[4:]]
    Pp = F @ P0 @ F.T + Qw
    y = np.array([0.62, 0.58])
    ekf.correct(y)
    H = np.hstack([LEVELS_ONLY, np.eye(2)])
    K = Pp @ H.T @ np.linalg.inv(H @ Pp @ H.T + np.diag([1e-6, 4e-6]))
    zc = zp + K @ (y - H @ zp)
    np.testing.assert_allclose(np.r_[ekf.x_hat, ekf.d_hat], zc, rtol=0, atol=1e-12)


def test_nlmpc_hands_its_last_linearisation_to_the_filter() -> None:
    """After a converged SQP step, ``evaluated_at(x, u)`` is the model's step and ``A`` there; elsewhere None."""
    nl, lmpc = NLMPC(MODEL), LMPC(MODEL)
    xr, ur = MODEL.steady_state(0.5, 0.75)
    x = 1.05 * xr  # near the set-point: the inputs are inside their bounds (a clipped input is another point)
    assert nl.evaluated_at(x, ur) is None  # nothing evaluated yet
    sol = nl.step(x, xr, ur)
    lmpc.step(x, xr, ur)
    got = nl.evaluated_at(x, sol.u)
    assert got is not None
    f, A, _ = MODEL.step_and_jacobians(x, sol.u)
    np.testing.assert_allclose(got[0], f, rtol=1e-14, atol=0)
    np.testing.assert_allclose(got[1], A, rtol=1e-14, atol=1e-16)
    assert nl.evaluated_at(x, sol.u + 1e-12) is None  # another point
    assert nl.evaluated_at(x + 1e-12, sol.u) is None
    assert lmpc.evaluated_at(x, sol.u) is None  # LMPC's model is not evaluated at the state
    nl.reset()
    assert nl.evaluated_at(x, sol.u) is None
    far = np.array(PAPER_X0, dtype=float)  # from here the first input is on its upper bound
    sol = nl.step(far, xr, ur)
    stage = nl._first_stage
    assert stage is not None and sol.u[0] == MODEL.u_max[0]
    # a plan ending a rounding error beyond the bound: the input applied is the clipped one, another point
    nl._first_stage = (stage[0], stage[1] + np.array([1e-12, 0.0]), stage[2], stage[3])
    assert nl.evaluated_at(far, sol.u) is None

    class OtherPredictor(NLMPC):  # predicts with another model than the one it linearises
        def prediction_model(self):  # type: ignore[no-untyped-def]
            return QuadrupleTank()

    other = OtherPredictor(MODEL)
    sol = other.step(x, xr, ur)
    assert other.evaluated_at(x, sol.u) is None


def _same_closed_loop(a: OffsetFreeMPC, b: OffsetFreeMPC, steps: int) -> None:
    """``a`` and ``b`` step the biased-pump plant in turn over the paper's schedule: the same inputs and estimates."""
    plant, sched = BiasedPumps(), paper_schedule(MODEL)
    x = np.array(PAPER_X0, dtype=float)
    for k in range(steps):
        xr, _ = sched.at(k * plant.dt)
        sa, sb = a.step(x, xr), b.step(x, xr)
        np.testing.assert_allclose(sa.u, sb.u, rtol=0, atol=1e-10)
        np.testing.assert_allclose(a.x_hat, b.x_hat, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.d_hat, b.d_hat, rtol=0, atol=1e-12)
        x = plant.step(x, sa.u)


def test_filter_time_update_from_the_controllers_evaluation_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """OffsetFreeMPC over NLMPC: the estimate with the SQP's evaluation equals the filter's own evaluation."""
    shared = OffsetFreeMPC(NLMPC(MODEL), controlled=(0, 1))
    own = OffsetFreeMPC(NLMPC(MODEL), controlled=(0, 1))
    monkeypatch.setattr(own.controller, "evaluated_at", lambda x, u: None)  # the filter evaluates the model itself
    handed = []
    real = shared.controller.evaluated_at
    monkeypatch.setattr(shared.controller, "evaluated_at", lambda x, u: handed.append(real(x, u) is not None) or real(x, u))
    _same_closed_loop(shared, own, 60)
    assert sum(handed) >= 55, f"the SQP's evaluation was handed over on {sum(handed)} of 60 steps"


@pytest.mark.parametrize("affine", [False, True], ids=["EKF", "steady-state gain"])
def test_time_update_with_a_given_evaluation_equals_the_filters_own(affine: bool) -> None:
    model = LMPC(MODEL).prediction_model() if affine else MODEL
    a, b = DisturbanceEKF(model), DisturbanceEKF(model)
    assert a.steady_state is affine
    rng = np.random.default_rng(3)
    x = np.full(4, 0.6)
    for _ in range(5):
        y = x + rng.normal(0.0, 1e-3, 4)
        a.correct(y)
        b.correct(y)
        u = rng.uniform([0.5, 0.5], [3.0, 3.5])
        f, A, _ = step_and_jacobians(model, a.x_hat, u)
        a.predict(u)
        b.predict(u, (f, A))
        np.testing.assert_array_equal(a.x_hat, b.x_hat)
        np.testing.assert_array_equal(a.d_hat, b.d_hat)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        x = MODEL.step(x, u)


def test_free_columns_are_the_minus_identity_of_the_setpoint_matrix() -> None:
    c = Controlled.of((0, 1), 4)
    E = c.free_columns
    np.testing.assert_array_equal(E, [[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]])
    A, B = MODEL.jacobians(np.full(4, 0.6), np.array([1.6, 1.9]))
    J = setpoint_system(A, B, c)
    np.testing.assert_array_equal(J, np.hstack([(A - np.eye(4))[:, [2, 3]], B]))
    with pytest.raises(DimensionError, match="free_columns"):
        _ = Controlled.of(np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]), 4).free_columns


class _WithoutHandOver:
    """A controller that is NLMPC in every attribute but ``evaluated_at`` (a duck-typed controller)."""

    def __init__(self, inner: NLMPC) -> None:
        self._inner = inner

    def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
        if name == "evaluated_at":
            raise AttributeError(name)
        return getattr(self._inner, name)


def test_a_controller_without_evaluated_at_is_wrapped_and_the_filter_evaluates_itself() -> None:
    duck = OffsetFreeMPC(_WithoutHandOver(NLMPC(MODEL)), controlled=(0, 1))
    plain = OffsetFreeMPC(NLMPC(MODEL), controlled=(0, 1))
    assert not hasattr(duck.controller, "evaluated_at")
    _same_closed_loop(duck, plain, 20)


def test_setpoints_beyond_a_fold_of_the_networks_steady_states_get_the_closest_steady_state() -> None:
    """The rig's network with the disturbance estimate of its offset-free loop near t = 6250 s.

    No steady state meets (0.5, 0.75) m; the closest is where the steady-state map folds
    (``C (I - A)^{-1} B`` singular), which the sequential linear-quadratic steps do not reach
    (their answer jumps between two points).  The target is then SLSQP's: an exact steady
    state in the bounds, as close as the reduced problem over the inputs solved by
    Nelder-Mead (an independent oracle: the model's steady state of each input, by Newton).
    """
    from scipy.optimize import minimize

    from convexmpc.study.registry import SETPOINT_LEVELS, prediction_model
    from convexmpc.targets.setpoint import _closest_steady_state_slp
    from convexmpc.targets.steady import box_of, steady_state_of

    net = prediction_model("nnmpc", "rig")
    C = Controlled.of(SETPOINT_LEVELS, 4)
    r = np.array([0.5, 0.75])
    d = np.array([-2.08992984e-04, -5.25527501e-04, 5.60531160e-04, -9.18755509e-05])
    guess = (np.array([0.5, 0.75, 0.30531266, 1.20009743]), np.array([2.20105452, 1.36129702]))
    lo, hi = box_of(net)
    assert _closest_steady_state_slp(net, C, r, d, guess, lo, hi) is None  # the case the SLSQP stage is for
    xs, us, exact = _steady_target(net, C, r, d, guess)
    assert not exact
    assert within_bounds(net, xs, us)
    np.testing.assert_allclose(net.step(xs, us) + d, xs, rtol=0, atol=1e-10)  # a steady state, not nearly one

    def distance(u: np.ndarray) -> float:
        x = steady_state_of(net, np.clip(u, lo[4:], hi[4:]), xs, d)
        return np.inf if x is None or not within_bounds(net, x, u) else 0.5 * float(((x[:2] - r) ** 2).sum())

    j = 0.5 * float(((xs[:2] - r) ** 2).sum())
    oracle = minimize(distance, us + 0.01, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-18, "maxiter": 4000})
    assert j > 1e-7  # not reachable: a real compromise
    assert j <= oracle.fun * (1 + 1e-6) + 1e-15, (j, oracle.fun)
    np.testing.assert_allclose(us, oracle.x, atol=2e-4)
