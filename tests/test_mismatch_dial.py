"""The mismatch dial (plants.mismatch), the plant presets (plants.registry) and the paper preset's calibration.

Oracles: today's fine plant and the fingerprint in the shipped rig network's card (alpha = 1);
the Torricelli model's steady states (alpha = 0); the rig's departures times alpha (in between).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from convexmpc.errors import BoundsError, ConfigurationError
from convexmpc.study.calibrate import calibrate_alpha
from convexmpc.study.mismatch import hold_until_settled
from plants import FinePlant, QuadrupleTank
from plants.fine_params import FineEffects, FineParameters
from plants.fine_tank import BatchSimulator
from plants.mismatch import DYNAMIC_EFFECTS, STATIC_EFFECTS, mismatch_effects, mismatch_parameters, static_departures
from plants.registry import PAPER_ALPHA, PRESETS, canonical_plant, make_plant, make_simulator, plant_alpha, plant_label

ROOT = Path(__file__).resolve().parents[1]
#: Today's fine plant (noise-free) and the rig network's data simulator (sensors on), before the dial.
RIG_FINGERPRINT = "27a73ddd678a99cd"
RIG_DATA_FINGERPRINT = "49b2f1f380d968de"


def test_alpha_one_is_todays_rig_with_its_fingerprint() -> None:
    assert mismatch_parameters(1.0) == FineParameters()
    assert mismatch_effects(1.0) == FineEffects.noise_free()
    assert make_plant("rig").fingerprint() == FinePlant().fingerprint() == RIG_FINGERPRINT
    assert make_plant("fine").fingerprint() == RIG_FINGERPRINT  # the alias
    assert make_plant("alpha:1").fingerprint() == RIG_FINGERPRINT
    assert make_simulator("rig", noise=True).fingerprint() == RIG_DATA_FINGERPRINT
    card = json.loads((ROOT / "nn" / "models" / "fnn_paper_15x3.json").read_text(encoding="utf-8"))
    assert card["plant_fingerprint"] == RIG_DATA_FINGERPRINT  # the shipped rig network stays valid


def test_alpha_zero_has_the_torricelli_steady_state_map_and_keeps_the_dynamics() -> None:
    eff = mismatch_effects(0.0)
    assert all(getattr(eff, n) for n in DYNAMIC_EFFECTS)
    assert not any(getattr(eff, n) for n in STATIC_EFFECTS)
    model = QuadrupleTank()
    setpoints = [(0.22, 0.22), (0.50, 0.75), (0.90, 0.75), (1.20, 1.20)]
    rows = [model.steady_state(a, b) for a, b in setpoints]
    x_ss, u_ss = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    sim = BatchSimulator(mismatch_parameters(0.0), eff)
    start = x_ss + np.where(np.arange(4) % 2 == 0, 0.01, -0.01)  # settle from off the steady state
    levels, residual, _ = hold_until_settled(sim, u_ss, start, tol=1e-11, max_time=8_000.0)
    assert residual.max() < 1e-9
    np.testing.assert_allclose(levels, x_ss, atol=1e-7)
    sim.reset(x_ss[:1])
    lagged, _ = sim.run(np.broadcast_to(u_ss[:1] + 0.5, (1, 1, 2)))
    ideal = model.step(x_ss[0], u_ss[0] + 0.5)
    assert np.abs(lagged[0, 0] - ideal).max() > 1e-5


@pytest.mark.parametrize("alpha", [0.1, PAPER_ALPHA, 0.5, 0.75])
def test_each_static_departure_is_linear_in_alpha(alpha: float) -> None:
    rig = static_departures(FineParameters(), FineEffects.noise_free())
    zero = static_departures(mismatch_parameters(0.0), mismatch_effects(0.0))
    mid = static_departures(mismatch_parameters(alpha), mismatch_effects(alpha))
    assert set(rig) == {"pump_curve_slope", "pump_dead_zone", "valve_error", "laminar_resistance", "low_level_deficit"}
    for name, full in rig.items():
        assert all(v != 0.0 for v in full), name  # the rig has every departure
        assert zero[name] == (0.0,) * len(full), name
        np.testing.assert_allclose(mid[name], alpha * np.array(full), rtol=1e-12, err_msg=name)
    p = mismatch_parameters(alpha)  # everything else is the rig's (the calibration at h0 too)
    for name in ("pump_time_constant", "pump_free_flow", "outlet_pipe_length", "outlet_pipe_diameter", "calibration_levels"):
        assert getattr(p, name) == getattr(FineParameters(), name)


def test_the_steady_mismatch_grows_with_alpha() -> None:
    model = QuadrupleTank()
    x_ss, u_ss = model.steady_state(0.30, 0.30)
    gaps = []
    for alpha in (0.25, 0.5, 1.0):
        sim = BatchSimulator(mismatch_parameters(alpha), mismatch_effects(alpha))
        h, _, _ = hold_until_settled(sim, u_ss[None], x_ss[None], tol=1e-5, max_time=10_000.0)
        gaps.append(float(np.abs(h[0] - x_ss).max()))
    assert 0.005 < gaps[0] < gaps[1] < gaps[2]
    assert gaps[2] > 0.05  # the rig: centimetres


def test_dial_and_registry_refuse_bad_values() -> None:
    for bad in (-0.1, 1.5, float("nan"), True, "0.5"):
        with pytest.raises(BoundsError, match="alpha"):
            mismatch_parameters(bad)  # type: ignore[arg-type]
    with pytest.raises(BoundsError, match="alpha"):
        make_plant("alpha:1.5")
    with pytest.raises(ConfigurationError, match="plant"):
        make_plant("alpha:x")
    with pytest.raises(ConfigurationError, match="plant"):
        make_plant("modelica")
    with pytest.raises(ConfigurationError, match="base"):
        mismatch_parameters(0.5, base="rig")  # type: ignore[arg-type]
    with pytest.raises(BoundsError, match="low_level_deficit"):
        FineParameters(low_level_deficit=1.5)


def test_low_level_deficit_enters_the_fingerprint_only_away_from_one() -> None:
    assert FinePlant(FineParameters(low_level_deficit=1.0)).fingerprint() == RIG_FINGERPRINT
    assert FinePlant(FineParameters(low_level_deficit=0.5)).fingerprint() != RIG_FINGERPRINT
    # a shallower deficit lets more water out at a low level
    full, half = (BatchSimulator(FineParameters(low_level_deficit=d)) for d in (1.0, 0.5))
    for sim in (full, half):
        sim.reset(np.full((1, 4), 0.05))
    assert (half.run(np.zeros((1, 1, 2)))[0] < full.run(np.zeros((1, 1, 2)))[0]).all()


def test_presets() -> None:
    assert canonical_plant("fine") == "rig" and canonical_plant("alpha:1.0") == "rig"
    assert canonical_plant("alpha:0.25") == "alpha:0.25" and canonical_plant(f"alpha:{PAPER_ALPHA}") == "paper"
    assert plant_alpha("rig") == 1.0 and plant_alpha("paper") == PAPER_ALPHA and plant_alpha("torricelli") is None
    assert 0.0 < PAPER_ALPHA < 1.0
    assert "calibrated on NLMPC's 2.720 mm" in plant_label("paper")
    assert PRESETS["rig"].data_noise and not PRESETS["paper"].data_noise  # the paper's simulated data had no noise
    paper = make_plant("paper")
    assert paper.params == mismatch_parameters(PAPER_ALPHA)
    assert paper.fingerprint() == make_plant(f"alpha:{PAPER_ALPHA}").fingerprint() != RIG_FINGERPRINT
    assert make_plant("torricelli").effects == FineEffects.all_off()
    record = json.loads((ROOT / "docs" / "results" / "paper_calibration.json").read_text(encoding="utf-8"))
    assert record["alpha"] == PAPER_ALPHA and round(record["sse_mm"], 3) == 2.720


def test_calibration_bisects_to_three_decimals() -> None:
    seen: list[float] = []

    def sse(alpha: float) -> float:
        seen.append(alpha)
        return 10.6 * alpha + 0.3 * alpha**2

    cal = calibrate_alpha(2.720, evaluate=sse)
    assert round(cal.sse_mm, 3) == 2.720 and cal.alpha == seen[-1]
    assert [a for a, _ in cal.evaluations] == seen and seen[:2] == [0.0, 1.0]
    with pytest.raises(ConfigurationError, match="not between"):
        calibrate_alpha(20.0, evaluate=sse)
    with pytest.raises(ConfigurationError, match="controller"):
        calibrate_alpha(2.72, "pid", evaluate=sse)
