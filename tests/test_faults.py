"""Fault scenarios (issue #8, item 4): the faults change the plant, the closed loop survives them."""

from __future__ import annotations

import io
import json
from concurrent.futures import ThreadPoolExecutor
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from convexmpc import LMPC, Schedule, simulate
from convexmpc.control.solution import Solution, SolveStatus
from convexmpc.errors import BoundsError, ConfigurationError, DimensionError
from convexmpc.model import ModelPlant
from convexmpc.sim.closed_loop import Trajectory
from convexmpc.study.benchmark import schedule_from_levels
from convexmpc.study.cli import main
from convexmpc.study.registry import DEFAULT_CONTROLLERS
from convexmpc.study.scenarios import FAULT_SCENARIOS, MARKERS, FaultResult, FaultScenario, run_faults
from plants import FineEffects, FinePlant, QuadrupleTank
from plants.faults import FaultyPlant, Leak, NoiseBurst, PumpFault, SensorDropout, StuckValve

MODEL = QuadrupleTank()
X_SS, U_SS = MODEL.steady_state(0.65, 0.65)


def torricelli() -> FinePlant:
    """The fine plant with every effect off and one substep: the Torricelli model to rounding."""
    return FinePlant(effects=FineEffects.all_off(), substeps=1)


def open_loop(plant: Any, u: np.ndarray, x0: np.ndarray = X_SS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """True and measured levels at samples 0..K under the inputs ``u`` (K, 2)."""
    plant.reset(x0, seed=seed)
    xs, ys = [plant.true_state()], [plant.measure()]
    for uk in u:
        plant.advance(uk)
        xs.append(plant.true_state())
        ys.append(plant.measure())
    return np.array(xs), np.array(ys)


def model_run(model: QuadrupleTank, u: np.ndarray, x0: np.ndarray = X_SS) -> np.ndarray:
    xs = [x0]
    for uk in u:
        xs.append(model.step(xs[-1], uk))
    return np.array(xs)


# -- each fault changes the plant as described -------------------------------------------------------
def test_pump_faults_scale_the_delivered_flow_from_their_onset() -> None:
    u = np.tile(U_SS + 0.2, (60, 1))
    faults = [PumpFault(pump=1, gain=0.6, start=100.0), PumpFault(pump=2, gain=0.0, start=150.0)]
    x, _ = open_loop(FaultyPlant(torricelli(), faults), u)
    t = np.arange(60)[:, None] * 5.0
    delivered = u * np.where(t >= [100.0, 150.0], [0.6, 0.0], 1.0)
    np.testing.assert_allclose(x, model_run(MODEL, delivered), rtol=0, atol=1e-12)
    np.testing.assert_allclose(x[:21], model_run(MODEL, u[:20]), rtol=0, atol=1e-12)  # before the onset: unchanged
    assert np.abs(x[-1] - model_run(MODEL, u)[-1]).min() > 1e-3  # every tank feels it


def test_pump_failure_on_the_fine_plant_stops_the_flow() -> None:
    u = np.tile(U_SS, (40, 1))
    faulty = FaultyPlant(FinePlant(), [PumpFault(pump=2, gain=0.0, start=50.0)])
    x, _ = open_loop(faulty, u)
    flows = faulty.plant.full_state().pump_flows  # type: ignore[attr-defined]
    assert flows[1] < 1e-9 and flows[0] > 1.0  # the drive is off (pump lag 2 s, 150 s ago); pump 1 runs
    clean, _ = open_loop(FinePlant(), u)
    np.testing.assert_array_equal(x[:11], clean[:11])
    assert x[-1, 2] < clean[-1, 2] - 0.01  # tank 3 is fed by pump 2 alone


def test_stuck_valve_equals_the_model_with_that_split_and_moves_the_steady_levels() -> None:
    u = np.tile(U_SS, (400, 1))
    x, _ = open_loop(FaultyPlant(torricelli(), [StuckValve(valve=1, gamma=0.2, start=0.0)]), u)
    stuck_model = QuadrupleTank(replace(MODEL.params, gamma_a=0.2))
    np.testing.assert_allclose(x, model_run(stuck_model, u), rtol=0, atol=1e-12)
    # on the fine plant (pump curve: the head follows the split): less to tank 1, more to tank 4
    fine, _ = open_loop(FaultyPlant(FinePlant(), [StuckValve(valve=1, gamma=0.2, start=0.0)]), u)
    clean, _ = open_loop(FinePlant(), u)
    assert fine[-1, 0] < clean[-1, 0] - 0.05 and fine[-1, 3] > clean[-1, 3] + 0.05


def test_leak_in_an_upper_tank_drains_it_and_the_tank_below_only() -> None:
    area = 2.0e-5
    u = np.tile(U_SS, (1200, 1))
    x, _ = open_loop(FaultyPlant(torricelli(), [Leak(tank=3, area=area, start=0.0)]), u)
    clean = model_run(MODEL, u)
    np.testing.assert_allclose(x[:, [1, 3]], clean[:, [1, 3]], rtol=0, atol=1e-12)  # tanks 2, 4 do not see it
    assert x[-1, 2] < clean[-1, 2] - 0.05 and x[-1, 0] < clean[-1, 0] - 0.01
    # steady state of tank 3: (a3 + a_leak) sqrt(2 g h3) = (1 - gamma_b) qb
    p = MODEL.params
    h3 = ((1.0 - p.gamma_b) * U_SS[1] / 3600.0 / ((p.a[2] + area) * np.sqrt(2.0 * p.g))) ** 2
    assert x[-1, 2] == pytest.approx(h3, rel=1e-6)


def test_leak_in_a_lower_tank_equals_a_larger_outlet() -> None:
    u = np.tile(U_SS, (100, 1))
    x, _ = open_loop(FaultyPlant(torricelli(), [Leak(tank=1, area=2.0e-5, start=0.0)]), u)
    a = list(MODEL.params.a)
    a[0] += 2.0e-5
    np.testing.assert_allclose(x, model_run(QuadrupleTank(replace(MODEL.params, a=tuple(a))), u), rtol=0, atol=1e-12)


def test_fine_plant_leak_lowers_levels_and_reset_removes_the_faults() -> None:
    u = np.tile(U_SS, (200, 1))
    faulty = FaultyPlant(FinePlant(), [Leak(tank=2, area=2.0e-5, start=100.0), StuckValve(valve=2, gamma=0.3, start=100.0)])
    x, _ = open_loop(faulty, u)
    assert faulty.plant.leak_areas == (0.0, 2.0e-5, 0.0, 0.0)  # type: ignore[attr-defined]
    assert faulty.plant.valve_splits[1] == 0.3  # type: ignore[attr-defined]
    clean, _ = open_loop(FinePlant(), u)
    np.testing.assert_array_equal(x[:21], clean[:21])
    assert x[-1, 1] < clean[-1, 1] - 0.02
    again, _ = open_loop(faulty, u[:20])  # the reset restores the plant as built
    np.testing.assert_array_equal(again, clean[:21])
    assert faulty.plant.leak_areas == (0.0, 0.0, 0.0, 0.0)  # type: ignore[attr-defined]


def test_set_faults_keeps_the_state_and_clears() -> None:
    plant = FinePlant()
    plant.reset(X_SS, seed=0)
    for _ in range(5):
        plant.advance(U_SS)
    before = plant.full_state()
    plant.set_faults(valve_splits=(None, 0.5), leak_areas=(1e-5, 0.0, 0.0, 0.0))
    after = plant.full_state()
    np.testing.assert_array_equal(after.levels, before.levels)
    np.testing.assert_array_equal(after.pump_flows, before.pump_flows)
    assert after.sample == before.sample
    assert plant.valve_splits == (FinePlant().valve_splits[0], 0.5)
    plant.set_faults()
    assert plant.valve_splits == FinePlant().valve_splits and plant.leak_areas == (0.0,) * 4
    with pytest.raises(BoundsError, match="valve_splits"):
        plant.set_faults(valve_splits=(1.2, None))
    with pytest.raises(DimensionError, match="valve_splits"):
        plant.set_faults(valve_splits=(0.2,))
    with pytest.raises(BoundsError, match="leak_areas"):
        plant.set_faults(leak_areas=(-1e-5, 0.0, 0.0, 0.0))
    with pytest.raises(DimensionError, match="leak_areas"):
        plant.set_faults(leak_areas=(1e-5, 0.0))


def test_noise_burst_raises_the_spread_in_its_window_only() -> None:
    u = np.tile(U_SS, (400, 1))
    faulty = FaultyPlant(FinePlant(), [NoiseBurst(sigma=0.005, start=500.0, stop=1500.0, sensors=(2, 4))])
    x, y = open_loop(faulty, u, seed=3)
    t = np.arange(401) * 5.0
    inside = (t >= 500.0) & (t < 1500.0)
    np.testing.assert_array_equal(y[~inside], x[~inside])  # noise-free sensors outside the window
    np.testing.assert_array_equal(y[:, [0, 2]], x[:, [0, 2]])  # and on the other sensors
    err = (y - x)[inside][:, [1, 3]]
    assert err.std() == pytest.approx(0.005, rel=0.15) and abs(err.mean()) < 0.001
    assert np.array_equal(faulty.measure(), faulty.measure())  # the same reading however often it is read
    _, y_other = open_loop(faulty, u[:120], seed=4)
    assert not np.array_equal(y_other[100:], y[100:121])


def test_dropout_reads_nan_on_its_sensors_in_its_window() -> None:
    u = np.tile(U_SS, (20, 1))
    x, y = open_loop(FaultyPlant(FinePlant(), [SensorDropout(sensors=(1, 3), start=25.0, stop=50.0)]), u)
    bad = np.isnan(y)
    expected = np.zeros_like(bad)
    expected[5:10, [0, 2]] = True
    np.testing.assert_array_equal(bad, expected)
    np.testing.assert_array_equal(y[~bad], x[~bad])


# -- the closed loop keeps running -----------------------------------------------------------------
class Spy:
    """A controller that records what it was given."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.seen = inner, []  # type: ignore[var-annotated]

    def step(self, x: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> Solution:
        self.seen.append(np.array(x))
        return self.inner.step(x, x_ref, u_ref)  # type: ignore[no-any-return]

    def reset(self) -> None:
        self.seen.clear()
        self.inner.reset()


def test_simulate_holds_the_last_reading_and_counts_dropouts() -> None:
    schedule = Schedule.constant(X_SS, U_SS, 300.0)
    x0 = np.array([0.6, 0.6, 0.6, 0.6])
    faults = [SensorDropout(sensors=(2,), start=0.0, stop=20.0), SensorDropout(sensors=(1,), start=100.0, stop=150.0)]
    spy = Spy(LMPC(MODEL))
    traj = simulate(FaultyPlant(FinePlant(), faults), spy, schedule, x0)
    seen = np.array(spy.seen)
    assert np.isfinite(seen).all() and np.isfinite(traj.u).all()
    assert traj.dropouts == 4 + 10
    assert traj.dropped is not None and traj.dropped[:4, 1].all() and traj.dropped[20:30, 0].all()
    assert (seen[:4, 1] == x0[1]).all()  # before any reading of sensor 2: the initial state
    assert (seen[20:30, 0] == traj.y[19, 0]).all()  # the last reading of sensor 1, held
    assert np.isnan(traj.y[20:30, 0]).all()  # the trajectory keeps what the sensors read
    np.testing.assert_array_equal(seen[30:, 0], traj.y[30:60, 0])


def test_trajectory_without_dropout_record_counts_none() -> None:
    k = 3
    traj = Trajectory(
        t=np.arange(k + 1) * 5.0,
        x=np.zeros((k + 1, 4)),
        y=np.zeros((k + 1, 4)),
        u=np.zeros((k, 2)),
        x_ref=np.zeros((k, 4)),
        u_ref=np.zeros((k, 2)),
        step_time=np.full(k, 1e-3),
        iterations=np.zeros(k, dtype=np.int64),
        status=(SolveStatus.SOLVED,) * k,
    )
    assert traj.dropouts == 0 and traj.dropped is None


#: The paper's schedule at a fifth of its length (segments of 600 s, the steady-state window).
SHORT = schedule_from_levels(MODEL, [(600.0, 0.65, 0.65), (1200.0, 0.30, 0.30), (1800.0, 0.50, 0.75), (2400.0, 0.90, 0.75)])


def compressed(scenario: FaultScenario, factor: float = 0.2) -> FaultScenario:
    """The registered scenario with its times scaled as the paper's schedule is onto ``SHORT``."""
    faults = tuple(replace(f, start=f.start * factor, stop=f.stop * factor) for f in scenario.faults)
    return FaultScenario(scenario.name, faults, scenario.rationale)


def onset(scenario: FaultScenario) -> float:
    return min((f.start for f in scenario.faults), default=np.inf)


def check_result(r: FaultResult, none: FaultResult, scenario: FaultScenario) -> None:
    traj = r.trajectory
    assert r.nonfinite_inputs == 0 and np.isfinite(traj.u).all(), r
    assert r.max_u_violation == 0.0, r
    assert (traj.u >= MODEL.u_min).all() and (traj.u <= MODEL.u_max).all(), r
    assert np.isfinite([r.sse_mm, r.mean_error_mm, r.step_ms_median]).all(), r
    if scenario.faults:  # identical up to the onset, different after it
        k0 = round(onset(scenario) / traj.dt)
        np.testing.assert_array_equal(traj.x[: k0 + 1], none.trajectory.x[: k0 + 1], err_msg=f"{r.scenario} {r.controller}")
        assert np.abs(traj.x[k0 + 1 :] - none.trajectory.x[k0 + 1 :]).max() > 1e-4, r
    dropout_samples = sum(
        len(f.sensors) * round((f.stop - f.start) / traj.dt) for f in scenario.faults if isinstance(f, SensorDropout)
    )
    assert r.dropouts == dropout_samples, r


@pytest.fixture(scope="module")
def torricelli_suite() -> tuple[list[FaultScenario], list[FaultResult]]:
    scenarios = [compressed(s) for s in FAULT_SCENARIOS.values()]
    # a late pump failure: the steps with tank 3 drained are slow (NN-MPC: up to ~1 s); 80 of them suffice
    i = [s.name for s in scenarios].index("pump_failure")
    scenarios[i] = replace(scenarios[i], faults=(replace(scenarios[i].faults[0], start=2000.0),))
    return scenarios, run_faults(DEFAULT_CONTROLLERS, scenarios, "torricelli", schedule=SHORT)


def test_every_controller_survives_every_scenario(torricelli_suite: tuple[list[FaultScenario], list[FaultResult]]) -> None:
    scenarios, results = torricelli_suite
    assert [(r.scenario, r.controller) for r in results] == [
        (s.name, c) for s in scenarios for c in ("LMPC", "LTV-MPC", "NLMPC", "NN-MPC")
    ]
    none = {r.controller: r for r in results if r.scenario == "none"}
    by_name = {s.name: s for s in scenarios}
    for r in results:
        check_result(r, none[r.controller], by_name[r.scenario])
    # the pump failure drains tank 3 below its bound for every controller
    assert all(r.outside_s > 0 for r in results if r.scenario == "pump_failure")


def test_fine_plant_stuck_valve_and_dropout() -> None:
    scenarios = [compressed(FAULT_SCENARIOS[k]) for k in ("none", "stuck_valve", "sensor_dropout")]
    first_half = Schedule(SHORT.segments[:2])  # both faults start in it (1000 s, 600 s)
    results = run_faults(DEFAULT_CONTROLLERS, scenarios, "fine", schedule=first_half)
    none = {r.controller: r for r in results if r.scenario == "none"}
    for r in results:
        check_result(r, none[r.controller], scenarios[[s.name for s in scenarios].index(r.scenario)])


def test_parallel_runs_equal_serial_runs() -> None:
    scenarios = [compressed(FAULT_SCENARIOS[k]) for k in ("leak", "stuck_valve")]
    serial = run_faults(["lmpc"], scenarios, "torricelli", schedule=SHORT)
    with ThreadPoolExecutor(2) as pool:
        parallel = run_faults(["lmpc"], scenarios, "torricelli", schedule=SHORT, executor=pool)
    for a, b in zip(serial, parallel, strict=True):
        assert (a.scenario, a.sse_mm, a.outside_s) == (b.scenario, b.sse_mm, b.outside_s)


def test_run_faults_rejects_unknown_names() -> None:
    with pytest.raises(ConfigurationError, match="controllers"):
        run_faults(["nope"], ["none"], "torricelli")
    with pytest.raises(ConfigurationError, match="scenarios"):
        run_faults(["lmpc"], ["nope"], "torricelli")
    with pytest.raises(ConfigurationError, match="plant"):
        run_faults(["lmpc"], ["none"], "fmu:x.fmu")


# -- command line ---------------------------------------------------------------------------------------
def cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def test_cli_writes_json_and_markdown_and_refuses_to_overwrite(tmp_path: Path) -> None:
    js, md = tmp_path / "faults.json", tmp_path / "faults.md"
    args = ["faults", "--controllers", "lmpc", "--scenarios", "none,sensor_dropout", "--plant", "torricelli"]
    code, out, _ = cli(*args, "--json", str(js), "--markdown", str(md))
    assert code == 0 and "sensor_dropout" in out and str(js) in out
    data = json.loads(js.read_text(encoding="utf-8"))
    assert data["plant"] == "torricelli" and [r["scenario"] for r in data["results"]] == ["none", "sensor_dropout"]
    row = data["results"][1]
    assert row["controller"] == "LMPC" and row["dropouts"] == 120 and row["nonfinite_inputs"] == 0
    assert row["max_u_violation"] == 0.0 and row["sse_mm"] > 0
    text = md.read_text(encoding="utf-8")
    assert text.startswith(MARKERS[0]) and text.rstrip().endswith(MARKERS[1])
    assert "| sensor_dropout | LMPC" in text and "sensor 1 read NaN, 3000-3600 s" in text
    assert f"--markdown {md}" in text

    md.write_text(f"# hand-written\n\nintro\n\n{MARKERS[0]}\nold table\n{MARKERS[1]}\n\noutro\n", encoding="utf-8")
    js.write_text("{}", encoding="utf-8")
    for option, path in (("--json", js), ("--markdown", md)):
        before = path.read_bytes()
        code, _, err = cli(*args, option, str(path))
        assert code == 2 and option in err and "--force" in err
        assert path.read_bytes() == before
    code, _, _ = cli(
        "faults", "--controllers", "lmpc", "--scenarios", "none", "--plant", "torricelli", "--markdown", str(md), "--force"
    )
    text = md.read_text(encoding="utf-8")
    assert code == 0 and text.startswith("# hand-written\n\nintro\n\n") and text.endswith("\n\noutro\n")
    assert "old table" not in text and "| none" in text and text.count(MARKERS[0]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["faults.json", "faults.md"]  # no temporary files


def test_cli_rejects_unknown_scenario() -> None:
    code, _, err = cli("faults", "--scenarios", "meteor", "--plant", "torricelli")
    assert code == 2 and "scenarios" in err and "meteor" in err


# -- bad input ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("make", "cls", "name"),
    [
        (lambda: PumpFault(pump=3, gain=0.5, start=0.0), ConfigurationError, "pump"),
        (lambda: PumpFault(pump=1, gain=1.5, start=0.0), BoundsError, "gain"),
        (lambda: PumpFault(pump=1, gain=float("nan"), start=0.0), BoundsError, "gain"),
        (lambda: PumpFault(pump=1, gain=0.5, start=-1.0), BoundsError, "start"),
        (lambda: PumpFault(pump=1, gain=0.5, start=10.0, stop=5.0), BoundsError, "stop"),
        (lambda: StuckValve(valve=0, gamma=0.3, start=0.0), ConfigurationError, "valve"),
        (lambda: StuckValve(valve=1, gamma=-0.1, start=0.0), BoundsError, "gamma"),
        (lambda: Leak(tank=5, area=1e-5, start=0.0), ConfigurationError, "tank"),
        (lambda: Leak(tank=1, area=0.0, start=0.0), BoundsError, "area"),
        (lambda: Leak(tank=1, area=1e-2, start=0.0), BoundsError, "area"),
        (lambda: NoiseBurst(sigma=0.0, start=0.0, stop=1.0), BoundsError, "sigma"),
        (lambda: NoiseBurst(sigma=0.01, start=0.0, stop=float("nan")), BoundsError, "stop"),
        (lambda: NoiseBurst(sigma=0.01, start=0.0, stop=1.0, sensors=(7,)), ConfigurationError, "sensors"),
        (lambda: SensorDropout(sensors=(), start=0.0, stop=1.0), ConfigurationError, "sensors"),
        (lambda: SensorDropout(sensors="1", start=0.0, stop=1.0), ConfigurationError, "sensors"),  # type: ignore[arg-type]
        (lambda: SensorDropout(sensors=(True,), start=0.0, stop=1.0), ConfigurationError, "sensors"),
        (lambda: FaultyPlant(FinePlant(), ["leak"]), ConfigurationError, "faults"),  # type: ignore[list-item]
        (lambda: FaultyPlant(ModelPlant(MODEL), [StuckValve(1, 0.2, 0.0)]), ConfigurationError, "set_faults"),
        (lambda: FaultyPlant(MODEL, [Leak(1, 1e-5, 0.0)]), ConfigurationError, "set_faults"),
        (lambda: FaultScenario("Bad Name", (), ""), ConfigurationError, "name"),
    ],
)
def test_bad_faults_name_the_argument(make: Any, cls: type[Exception], name: str) -> None:
    with pytest.raises(cls, match=name):
        make()


def test_faults_on_a_model_plant_for_pumps_and_sensors() -> None:
    """A bare model takes pump and sensor faults (no set_faults needed) and still satisfies the protocol."""
    plant = FaultyPlant(MODEL, [PumpFault(1, 0.0, 10.0), SensorDropout((4,), 0.0, 10.0)])
    assert (plant.nx, plant.nu, plant.dt) == (4, 2, 5.0) and np.array_equal(plant.u_max, MODEL.u_max)
    x, y = open_loop(plant, np.tile(U_SS, (4, 1)))
    np.testing.assert_allclose(x, model_run(MODEL, np.array([U_SS, U_SS, [0.0, U_SS[1]], [0.0, U_SS[1]]])), atol=1e-15)
    assert np.isnan(y[:2, 3]).all() and np.isfinite(y[2:]).all()
