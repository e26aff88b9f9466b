"""Tests of the fine-scale quadruple tank (plants.fine_tank, plants.fine_params, convexmpc.study.mismatch).

Oracles: the Torricelli model (QuadrupleTank) for the effects-off case, scipy's solve_ivp
(Radau, rtol 1e-10) on the same ODE written in its original variables, the physics of each
effect (direction of its change), and the Table 1 / Table 3 numbers.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from convexmpc import LMPC, simulate
from convexmpc.errors import BoundsError, ConfigurationError, ConvexMPCError, DimensionError, NotFiniteError
from convexmpc.model.protocol import Plant
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from convexmpc.study.mismatch import plot_mismatch, steady_state_mismatch, step_responses
from plants import QuadrupleTank
from plants.fine_params import FineEffects, FineParameters
from plants.fine_tank import BatchSimulator, FinePlant, simulate_batch

X0 = np.full(4, 0.6)
Q_MAX = np.array([3.26, 4.0])


def random_inputs(n: int, seed: int, hold: int = 20, low: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(rng.uniform(low, 1.0, size=(n // hold + 1, 2)) * Q_MAX, hold, axis=0)[:n]


def run(effects: FineEffects, u: np.ndarray, x0: np.ndarray = X0, **kw: object) -> np.ndarray:
    """True levels after each step, shape (T, 4)."""
    sim = BatchSimulator(effects=effects, **kw)  # type: ignore[arg-type]
    sim.reset(x0[None])
    return sim.run(u[:, None, :])[0][:, 0]


# -- effects off: the Torricelli model ----------------------------------------------------------
@pytest.mark.parametrize("substeps", [1, 4])
def test_effects_off_equals_quadruple_tank(substeps: int) -> None:
    u = random_inputs(800, 0)
    qt = QuadrupleTank(substeps=substeps)
    plant = FinePlant(effects=FineEffects.all_off(), substeps=substeps)
    plant.reset(X0)
    x = X0.copy()
    err = 0.0
    for uk in u:
        x = qt.step(x, uk)
        plant.advance(uk)
        err = max(err, float(np.abs(plant.true_state() - x).max()))
    assert err < 1e-9
    assert np.array_equal(plant.measure(), plant.true_state())  # no sensor effects either


def test_measurement_effects_leave_the_torricelli_dynamics() -> None:
    u = random_inputs(100, 1)
    eff = FineEffects.only("sensor_noise", "quantisation")
    assert eff.measurement_only and not FineEffects.noise_free().measurement_only
    np.testing.assert_allclose(run(eff, u), run(FineEffects.all_off(), u), rtol=0, atol=1e-15)


# -- integrator accuracy against solve_ivp ---------------------------------------------------------
@pytest.mark.parametrize(
    ("effects", "tol"),
    [
        (FineEffects.noise_free(), 2e-6),
        (FineEffects.only("pump_lag", "pump_curve", "pump_dead_zone"), 2e-6),
        (FineEffects.only("outlet_inertia", "discharge_losses"), 2e-6),
    ],
)
def test_integrator_matches_solve_ivp(effects: FineEffects, tol: float) -> None:
    """Varying inputs (big steps every 100 s, small changes every 5 s), levels 0.3-1.2 m."""
    rng = np.random.default_rng(3)
    u = np.clip(random_inputs(100, 2, hold=20, low=0.25) + rng.normal(0.0, 0.05, (100, 2)), 0.0, Q_MAX)
    sim = BatchSimulator(effects=effects)
    sim.reset(X0[None])
    st = sim.full_state()
    inert, lag = effects.outlet_inertia, effects.pump_lag
    parts = [st.levels[0]] + ([st.outlet_flows[0]] if inert else []) + ([st.pump_flows[0]] if lag else [])
    y = np.concatenate(parts)
    true, _ = sim.run(u[:, None, :])

    def f(_t: float, y: np.ndarray, uk: np.ndarray) -> np.ndarray:
        qo = y[None, 4:8] if inert else None
        qp = y[None, -2:] if lag else None
        dh, dq, dp = sim.derivatives(y[None, :4], qo, qp, uk[None])
        return np.concatenate([dh[0]] + ([dq[0]] if dq is not None else []) + ([dp[0]] if dp is not None else []))

    err = 0.0
    for k in range(len(u)):
        y = solve_ivp(f, (0.0, 5.0), y, method="Radau", rtol=1e-10, atol=1e-12, args=(u[k],)).y[:, -1]
        err = max(err, float(np.abs(y[:4] - true[k, 0]).max()))
    assert err < tol, err


def test_outflow_slope_matches_finite_differences() -> None:
    """The pipe-deviation variable needs dQ*/dh exactly (the change of variables is exact)."""
    h = np.array([[0.0005, 0.02, 0.3, 1.1]])
    for names in [(), ("discharge_losses",), ("low_level_discharge",), ("discharge_losses", "low_level_discharge")]:
        core = BatchSimulator(effects=FineEffects.only("outlet_inertia", *names))._core
        _, slope, _ = core.outflow(h, slope=True)
        eps = 1e-7
        fd = (core.outflow(h + eps)[0] - core.outflow(h - eps)[0]) / (2 * eps)
        np.testing.assert_allclose(slope, fd, rtol=1e-6, err_msg=str(names))


# -- each effect, in the expected direction ----------------------------------------------------------
def test_pump_lag_delays_the_response() -> None:
    x_ss, u_ss = QuadrupleTank().steady_state(0.65, 0.65)
    u = np.tile(u_ss + 0.3, (3000, 1))
    lag = run(FineEffects.only("pump_lag"), u, x_ss)
    none = run(FineEffects.all_off(), u, x_ss)
    rise_lag, rise_none = lag[0] - x_ss, none[0] - x_ss
    assert (rise_lag > 0).all() and (rise_lag < 0.8 * rise_none).all()  # tau = 2 s of a 5 s step
    np.testing.assert_allclose(lag[-1], none[-1], atol=1e-7)  # same steady state


def test_pump_curve_head_lowers_the_flow() -> None:
    p = FineParameters()
    core = BatchSimulator(p, FineEffects.only("pump_curve"))._core
    cal = np.array([p.calibration_levels])
    u = np.array([[1.6, 2.0]])
    np.testing.assert_allclose(core.pump_target(cal, core.pump_input(u)), u, rtol=1e-12)  # command = flow at H_c
    # the upper tanks are destinations of both pumps: raising them raises both heads
    flows = [core.pump_target(cal + np.array([0.0, 0.0, dh, dh]), core.pump_input(u))[0] for dh in (-0.3, 0.0, 0.3)]
    assert (flows[0] > flows[1]).all() and (flows[1] > flows[2]).all()
    assert (flows[0] - flows[2] > 0.1).all()
    # in the plant: with the pump curve the same command fills the upper tanks less
    x_ss, u_ss = QuadrupleTank().steady_state(0.65, 0.65)
    curve = run(FineEffects.only("pump_curve"), np.tile(u_ss + 0.5, (100, 1)), x_ss)
    assert (curve[-1, 2:] < run(FineEffects.all_off(), np.tile(u_ss + 0.5, (100, 1)), x_ss)[-1, 2:]).all()


def test_pump_dead_zone_switches_the_drive_off() -> None:
    p = FineParameters()
    eff = FineEffects.only("pump_dead_zone")
    below = np.array(p.pump_dead_zone) * 0.9
    above = np.array(p.pump_dead_zone) * 1.1
    plant = FinePlant(p, eff)
    for u, expect in ((below, [0.0, 0.0]), (above, above)):
        plant.reset(X0)
        plant.advance(u)
        np.testing.assert_allclose(plant.full_state().pump_flows, expect)
    np.testing.assert_allclose(run(eff, np.tile(below, (50, 1))), run(eff, np.zeros((50, 2))))


def test_overflow_caps_the_level() -> None:
    p = FineParameters()
    u = np.tile(Q_MAX, (3000, 1))  # 15,000 s at full flow
    capped = run(FineEffects.only("overflow"), u)
    free = run(FineEffects.all_off(), u)
    assert free[-1].max() > 2.0  # without the overflow the tanks would rise far above 1.4 m
    assert (capped.max(axis=0) < np.array(p.tank_height)).all()
    assert (capped[-1] > np.array(p.tank.h_max)).all()  # the weir runs, a little above its crest
    assert (capped[-1] - np.array(p.tank.h_max) < 0.03).all()


def test_low_level_discharge_is_reduced() -> None:
    core = BatchSimulator(effects=FineEffects.only("low_level_discharge"))._core
    torricelli = BatchSimulator(effects=FineEffects.all_off())._core
    h = np.array([[0.05, 0.1, 0.2, 0.65]])
    ratio = core.outflow(h)[0] / torricelli.outflow(h)[0]
    np.testing.assert_allclose(ratio[0], 1.0 - np.exp(-h[0] / 0.05), rtol=1e-12)
    assert ratio[0, 0] < 0.7 and ratio[0, 1] < 0.9 and ratio[0, 3] > 0.99999
    drained = run(FineEffects.only("low_level_discharge"), np.zeros((200, 2)), np.full(4, 0.25))
    assert (drained[-1] > run(FineEffects.all_off(), np.zeros((200, 2)), np.full(4, 0.25))[-1]).all()


def test_discharge_losses_change_the_law_away_from_calibration() -> None:
    core = BatchSimulator(effects=FineEffects.only("discharge_losses"))._core
    torricelli = BatchSimulator(effects=FineEffects.all_off())._core
    cal = np.array([FineParameters().calibration_levels])
    for scale, sign in ((0.4, -1.0), (1.0, 0.0), (1.8, 1.0)):
        diff = core.outflow(cal * scale)[0] - torricelli.outflow(cal * scale)[0]
        if sign == 0.0:
            np.testing.assert_allclose(diff, 0.0, atol=1e-15)
        else:
            assert (np.sign(diff) == sign).all()  # the laminar share of the loss grows at low flow


def test_outlet_inertia_lags_the_outflow() -> None:
    x_ss, u_ss = QuadrupleTank().steady_state(0.65, 0.65)
    u = np.tile(u_ss + 1.0, (60, 1))
    inert = run(FineEffects.only("outlet_inertia"), u, x_ss)
    none = run(FineEffects.all_off(), u, x_ss)
    gap = inert - none
    assert (gap[:5, 2:] > 0).all() and np.abs(gap).max() < 1e-4  # upper outflows lag ~0.06 s: a tiny, positive gap
    steady = run(FineEffects.only("outlet_inertia"), np.tile(u_ss, (10, 1)), x_ss)
    np.testing.assert_allclose(steady[-1], x_ss, atol=1e-9)


def test_valve_error_shifts_the_steady_state() -> None:
    m = steady_state_mismatch(effects=FineEffects.only("valve_error"), setpoints=[(0.65, 0.65)])
    d = m.difference_mm[0]
    # gamma_a + 2 % sends more of pump a to tank 1 and less to tank 4; gamma_b - 2 %: less to 2, more to 3
    assert d[0] > 5 and d[3] < -5 and d[1] < -5 and d[2] > 5
    p = FineParameters.with_random_valve_error(7)
    assert p == FineParameters.with_random_valve_error(7) and p != FineParameters.with_random_valve_error(8)
    assert all(abs(e) < 0.1 for e in p.valve_error)


def test_all_off_mismatch_is_zero() -> None:
    m = steady_state_mismatch(effects=FineEffects.all_off())
    assert np.abs(m.difference_mm).max() < 1e-6 and (m.residual < 1e-9).all()


# -- overflow and empty tanks --------------------------------------------------------------------
@pytest.mark.parametrize(
    "effects", [FineEffects.noise_free(), FineEffects.only("outlet_inertia", "discharge_losses", "overflow")]
)
def test_levels_stay_physical_when_overflowing_and_emptying(effects: FineEffects) -> None:
    p = FineParameters()
    sim = BatchSimulator(effects=effects)
    sim.reset(np.array([[0.6] * 4, [0.0] * 4, list(p.tank_height)]))
    full, _ = sim.run(np.tile(Q_MAX, (1500, 3, 1)))
    empty, _ = sim.run(np.zeros((3000, 3, 2)))
    refill, _ = sim.run(np.tile(Q_MAX, (200, 3, 1)))
    for x in (full, empty, refill):
        assert np.isfinite(x).all()
        assert (x <= np.array(p.tank_height)).all()
        assert x.min() > -1e-3  # a lumped water column can dip below empty by < 1 mm
    assert full[-1].min() > 1.29 and empty[-1].max() < 0.01
    state = sim.full_state()
    assert np.isfinite(state.outlet_flows).all() and np.isfinite(state.pump_flows).all()


# -- sensors ----------------------------------------------------------------------------------
def test_noise_is_seeded_and_leaves_the_true_levels() -> None:
    u = random_inputs(40, 4)
    noisy = FinePlant(effects=FineEffects.all_on())
    exact = FinePlant(effects=FineEffects.noise_free())
    readings = {}
    for seed in (1, 1, 2):
        noisy.reset(X0, seed=seed)
        exact.reset(X0)
        ys, xs = [], []
        for uk in u:
            noisy.advance(uk)
            exact.advance(uk)
            assert np.array_equal(noisy.measure(), noisy.measure())  # a sample is read once, whatever the calls
            ys.append(noisy.measure())
            xs.append(noisy.true_state())
            assert np.array_equal(noisy.true_state(), exact.true_state())
        readings.setdefault(seed, []).append(np.array(ys))
    assert np.array_equal(readings[1][0], readings[1][1])
    assert not np.array_equal(readings[1][0], readings[2][0])
    y = readings[1][0]
    np.testing.assert_allclose(y * 1000.0, np.round(y * 1000.0), atol=1e-9)  # 1 mm quantisation
    assert np.abs(y - np.array(xs)).max() < 0.02


def test_noise_statistics() -> None:
    p = FineParameters()
    _, meas = simulate_batch(p, FineEffects.only("sensor_noise"), np.full((400, 4), 0.6), np.zeros((50, 400, 2)), seed=9)
    true, _ = simulate_batch(p, FineEffects.all_off(), np.full((400, 4), 0.6), np.zeros((50, 400, 2)))
    err = meas - true
    assert abs(err.std() / p.noise_std - 1.0) < 0.03 and abs(err.mean()) < 3e-4
    assert abs(np.corrcoef(err[1:].ravel(), err[:-1].ravel())[0, 1]) < 0.02  # white in time
    true_q, quant = simulate_batch(p, FineEffects.only("quantisation"), np.full((2, 4), 0.6123), np.zeros((50, 2, 2)))
    np.testing.assert_allclose(quant * 1000.0, np.round(quant * 1000.0), atol=1e-9)  # multiples of 1 mm
    assert 0 < np.abs(quant - true_q).max() <= 0.5e-3 + 1e-12


# -- batched equals single run ----------------------------------------------------------------------
def test_batched_equals_single_run_row_by_row() -> None:
    eff = FineEffects.all_on().without("quantisation")
    x0 = np.array([[0.6, 0.6, 0.6, 0.6], [0.3, 0.5, 0.2, 0.9], [1.0, 0.8, 1.2, 0.1]])
    u = np.stack([random_inputs(60, s) for s in (5, 6, 7)], axis=1)
    seeds = [11, 22, 33]
    true, meas = simulate_batch(None, eff, x0, u, seed=seeds)
    true_int, meas_int = simulate_batch(None, eff, x0, u, seed=11)
    for b in range(3):
        plant = FinePlant(effects=eff)
        plant.reset(x0[b], seed=seeds[b])
        xs, ys = [plant.true_state()], [plant.measure()]
        for uk in u[:, b]:
            plant.advance(uk)
            xs.append(plant.true_state())
            ys.append(plant.measure())
        np.testing.assert_allclose(true[:, b], np.array(xs), rtol=0, atol=1e-13)
        np.testing.assert_allclose(meas[:, b], np.array(ys), rtol=0, atol=1e-13)
    np.testing.assert_allclose(meas_int[:, 0], meas[:, 0], rtol=0, atol=1e-13)  # int seed: run 0 is that seed
    assert not np.allclose(meas_int[:, 1] - true_int[:, 1], meas[:, 1] - true[:, 1])


def test_chunked_run_equals_one_run() -> None:
    u = np.stack([random_inputs(60, s) for s in (1, 2)], axis=1)
    sim = BatchSimulator(effects=FineEffects.all_on())
    sim.reset(np.full((2, 4), 0.6), seed=3)
    a, am = sim.run(u[:25])
    b, bm = sim.run(u[25:])
    whole, whole_m = simulate_batch(None, FineEffects.all_on(), np.full((2, 4), 0.6), u, seed=3)
    np.testing.assert_allclose(np.concatenate([a, b]), whole[1:], rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.concatenate([am, bm]), whole_m[1:], rtol=0, atol=1e-13)
    assert sim.sample == 60 and sim.full_state().time == 300.0


# -- the Plant protocol, reset, fingerprint ---------------------------------------------------------
def test_plant_protocol_and_reset_state() -> None:
    plant = FinePlant()
    assert isinstance(plant, Plant)
    assert (plant.nx, plant.nu, plant.dt) == (4, 2, 5.0)
    np.testing.assert_array_equal(plant.x_max, [1.36, 1.36, 1.30, 1.30])
    np.testing.assert_array_equal(plant.u_max, Q_MAX)
    x_ss, u_ss = plant.steady_state(0.5, 0.75)
    np.testing.assert_allclose(u_ss, [2.201, 1.361], atol=1e-3)
    np.testing.assert_allclose(x_ss[2:], [0.305, 1.200], atol=1e-3)
    plant.reset(x_ss)
    st = plant.full_state()
    ref = BatchSimulator(effects=FineEffects.noise_free())._core.outflow(x_ss[None])[0][0]
    np.testing.assert_allclose(st.outlet_flows, ref, rtol=1e-12)  # pipes start steady
    guess = np.sqrt(np.maximum(plant._sim._core.pump_input(u_ss[None]) - x_ss @ plant._sim._core.c_w, 0.0))[0]
    np.testing.assert_allclose(st.pump_flows, guess, rtol=1e-9)  # pumps at the Torricelli steady input
    assert st.sample == 0 and st.time == 0.0


def test_fingerprint_is_stable_and_sensitive() -> None:
    a = FinePlant().fingerprint()
    assert re.fullmatch(r"[0-9a-f]{16}", a)
    assert a == FinePlant().fingerprint()
    assert a != FinePlant(FineParameters(pump_time_constant=2.5)).fingerprint()
    assert a != FinePlant(effects=FineEffects.noise_free().without("overflow")).fingerprint()
    assert a != FinePlant(substeps=5).fingerprint()


def test_fine_plant_in_closed_loop_with_lmpc() -> None:
    plant = FinePlant()
    traj = simulate(plant, LMPC(plant.torricelli), paper_schedule(plant), PAPER_X0, duration=300.0, seed=0)
    assert traj.x.shape == (61, 4) and traj.u.shape == (60, 2)
    assert np.isfinite(traj.x).all() and traj.fallbacks == 0
    assert np.abs(traj.x[-1, :2] - 0.65).max() < np.abs(traj.x[0, :2] - 0.65).max()
    noisy = simulate(
        FinePlant(effects=FineEffects.all_on()), LMPC(plant.torricelli), paper_schedule(plant), PAPER_X0, duration=50.0, seed=4
    )
    assert not np.array_equal(noisy.x, noisy.y)


# -- bad input ------------------------------------------------------------------------------------
def check(excinfo: pytest.ExceptionInfo[BaseException], cls: type[Exception], name: str) -> None:
    assert type(excinfo.value) is cls and isinstance(excinfo.value, ConvexMPCError)
    assert name in str(excinfo.value), str(excinfo.value)


def test_bad_input_names_the_argument() -> None:
    plant = FinePlant()
    with pytest.raises(ConfigurationError) as e:
        plant.advance(np.array([1.0, 1.0]))
    check(e, ConfigurationError, "reset")
    with pytest.raises(DimensionError) as e:
        plant.reset(np.ones(3))
    check(e, DimensionError, "x0")
    with pytest.raises(BoundsError) as e:
        plant.reset(np.array([0.5, -0.1, 0.5, 0.5]))
    check(e, BoundsError, "x0")
    plant.reset(X0)
    with pytest.raises(DimensionError) as e:
        plant.advance(np.ones(3))
    check(e, DimensionError, "u")
    with pytest.raises(NotFiniteError) as e:
        plant.advance(np.array([np.nan, 1.0]))
    check(e, NotFiniteError, "u")
    with pytest.raises(ConfigurationError) as e:
        plant.reset(X0, seed=-1)
    check(e, ConfigurationError, "seed")
    with pytest.raises(NotFiniteError) as e:
        plant.reset(np.array([0.5, np.nan, 0.5, 0.5]))
    check(e, NotFiniteError, "x0")
    with pytest.raises(DimensionError) as e:
        plant.advance("fast")  # type: ignore[arg-type]
    check(e, DimensionError, "u")
    sim = BatchSimulator()
    sim.reset(np.full((2, 4), 0.6))
    with pytest.raises(DimensionError) as e:
        sim.run(np.zeros((5, 3, 2)))
    check(e, DimensionError, "inputs")
    with pytest.raises(NotFiniteError) as e:
        sim.run(np.full((5, 2, 2), np.inf))
    check(e, NotFiniteError, "inputs")
    with pytest.raises(ConfigurationError) as e:
        sim.reset(np.full((2, 4), 0.6), seed=[1])
    check(e, ConfigurationError, "seed")


@pytest.mark.parametrize(
    ("kwargs", "cls", "name"),
    [
        ({"pump_time_constant": -1.0}, BoundsError, "pump_time_constant"),
        ({"pump_shutoff_head": 1.0}, BoundsError, "pump_shutoff_head"),
        ({"valve_error": (3.0, 0.0)}, BoundsError, "valve_error"),
        ({"valve_error": (0.1, 0.1, 0.1)}, DimensionError, "valve_error"),
        ({"outlet_pipe_length": (0.5, 0.5, float("nan"), 0.5)}, NotFiniteError, "outlet_pipe_length"),
        ({"outlet_pipe_diameter": 0.005}, BoundsError, "outlet_pipe_diameter"),
        ({"noise_variance": -1e-6}, BoundsError, "noise_variance"),
        ({"pump_dead_zone": (5.0, 0.1)}, BoundsError, "pump_dead_zone"),
        ({"tank": "Table 1"}, ConfigurationError, "tank"),
    ],
)
def test_bad_parameters(kwargs: dict[str, object], cls: type[Exception], name: str) -> None:
    with pytest.raises(cls) as e:
        FineParameters(**kwargs)  # type: ignore[arg-type]
    check(e, cls, name)


def test_bad_settings() -> None:
    with pytest.raises(ConfigurationError) as e:
        FineEffects(pump_lag=1)  # type: ignore[arg-type]
    check(e, ConfigurationError, "pump_lag")
    with pytest.raises(ConfigurationError) as e:
        FineEffects.only("pump_speed")
    check(e, ConfigurationError, "names")
    with pytest.raises(ConfigurationError) as e:
        FinePlant(substeps=0)
    check(e, ConfigurationError, "substeps")
    with pytest.raises(ConfigurationError) as e:
        FinePlant(dt=float("nan"))
    check(e, ConfigurationError, "dt")
    with pytest.raises(ConfigurationError) as e:
        FinePlant(params=QuadrupleTank().params)  # type: ignore[arg-type]
    check(e, ConfigurationError, "params")


# -- mismatch study ---------------------------------------------------------------------------------
def test_mismatch_study_and_plot(tmp_path: object) -> None:
    resp = step_responses(duration=500.0)
    assert resp.torricelli.shape == resp.fine.shape == (2, 101, 4)
    dev = resp.deviation_mm("fine")
    assert dev[0, -1, 0] > 0 and dev[1, -1, 1] > 0  # each pump raises the levels it feeds
    assert dev[0, 1, 0] < resp.deviation_mm("torricelli")[0, 1, 0]  # the pump lag shows in the first step
    out = plot_mismatch(tmp_path / "mismatch.png")  # type: ignore[operator]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ConfigurationError):
        plot_mismatch(out)


# -- one run on floats (plants.fine_one) against the array step ----------------------------------
def _one_and_array(
    effects: FineEffects, u: np.ndarray, x0: np.ndarray, params: FineParameters | None = None, faults: dict | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Levels of a single run (the float step) and of the same run inside a batch of two (the array step)."""
    one, two = BatchSimulator(params, effects), BatchSimulator(params, effects)
    one.reset(x0[None], seed=3)
    two.reset(np.stack([x0, x0[::-1]]), seed=3)
    if faults:
        one.set_faults(**faults)
        two.set_faults(**faults)
    a, b = np.empty((len(u), 4)), np.empty((len(u), 4))
    flows = 0.0
    for k, uk in enumerate(u):
        one.advance(uk[None])
        two.advance(np.stack([uk, uk[::-1]]))
        a[k], b[k] = one.true_state()[0], two.true_state()[0]
        s1, s2 = one.full_state(), two.full_state()
        flows = max(flows, float(np.abs(s1.outlet_flows[0] - s2.outlet_flows[0]).max() / 1e-4))
        flows = max(flows, float(np.abs(s1.pump_flows[0] - s2.pump_flows[0]).max()))
    return a, b, flows


EFFECT_SETS = {
    "all_on": FineEffects.all_on(),
    "all_off": FineEffects.all_off(),
    **{f"only_{n}": FineEffects.only(n) for n in FineEffects.names()},
    **{f"without_{n}": FineEffects.all_on().without(n) for n in FineEffects.names()},
}


@pytest.mark.parametrize("name", sorted(EFFECT_SETS))
def test_a_single_run_on_floats_equals_the_array_step(name: str) -> None:
    """Every effect switch: near-empty tanks (low inputs from low levels) and overflowing ones (full inputs)."""
    u = random_inputs(420, 11, hold=15)
    u[200:300] = Q_MAX  # fill to the crests: the weir
    u[300:420] = 0.0  # drain to near empty: the regularised root, the fading pipe deviation
    a, b, flows = _one_and_array(EFFECT_SETS[name], u, np.array([0.05, 0.9, 0.01, 1.2]))
    assert np.abs(a - b).max() <= 1e-12
    assert flows <= 1e-12  # outlet flows (in 1e-4 m³/s) and pump flows (m³/h) too
    assert a.max() > 1.2 and a.min() < 0.05  # both regimes were visited


def test_a_single_run_on_floats_follows_faults_and_the_mismatch_dial() -> None:
    from plants.mismatch import mismatch_effects, mismatch_parameters

    u = random_inputs(400, 5, hold=10)
    faults = {"valve_splits": [0.15, None], "leak_areas": [2e-6, 0.0, 0.0, 1e-6]}
    a, b, flows = _one_and_array(FineEffects.all_on(), u, X0, faults=faults)
    assert np.abs(a - b).max() <= 1e-12 and flows <= 1e-12
    a, b, flows = _one_and_array(mismatch_effects(0.4), u, X0, params=mismatch_parameters(0.4))
    assert np.abs(a - b).max() <= 1e-12 and flows <= 1e-12
    plant = BatchSimulator(effects=FineEffects.all_on())  # a fault set mid-run reaches the float step
    plant.reset(X0[None])
    plant.advance(u[0][None])
    before = plant.true_state()
    plant.set_faults(leak_areas=[1e-4, 0.0, 0.0, 0.0])
    ref = BatchSimulator(effects=FineEffects.all_on())
    ref.reset(np.stack([X0, X0]))
    ref.advance(np.stack([u[0], u[0]]))
    ref.set_faults(leak_areas=[1e-4, 0.0, 0.0, 0.0])
    for uk in u[1:50]:
        plant.advance(uk[None])
        ref.advance(np.stack([uk, uk]))
    assert np.abs(plant.true_state()[0] - ref.true_state()[0]).max() <= 1e-12
    assert plant.true_state()[0, 0] < before[0, 0] - 1e-3  # the leak drains tank 1
