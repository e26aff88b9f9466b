"""The least steady error two pumps allow (convexmpc.study.steady_bound), against the plant itself."""

from __future__ import annotations

import numpy as np
import pytest

from convexmpc.errors import ConfigurationError, DimensionError
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from convexmpc.study.steady_bound import _torricelli_levels, schedule_references, steady_error_bound
from plants import FineEffects, FinePlant, QuadrupleTank
from plants.fine_tank import BatchSimulator

COARSE = {"grid": (10, 12), "zooms": 1, "points": 9}


@pytest.fixture(scope="module")
def bound():  # type: ignore[no-untyped-def]
    return steady_error_bound(schedule_references([(0.5, 0.75)]), **COARSE)


def test_the_best_inputs_hold_the_reported_levels_on_the_plant(bound) -> None:  # type: ignore[no-untyped-def]
    plant = FinePlant(effects=FineEffects.noise_free())
    plant.reset(bound.levels[0])
    for _ in range(400):  # 2000 s at the best input
        plant.advance(bound.inputs[0])
    np.testing.assert_allclose(plant.true_state(), bound.levels[0], rtol=0, atol=1e-6)


def test_no_random_constant_input_does_better(bound) -> None:  # type: ignore[no-untyped-def]
    """300 random pump commands over the whole box, each held until it settles: none beats the bound."""
    rng = np.random.default_rng(3)
    u = rng.uniform([0.0, 0.0], [3.26, 4.0], size=(300, 2))
    sim = BatchSimulator(effects=FineEffects.noise_free())
    sim.reset(np.clip(_torricelli_levels(sim.params, u), 1e-3, 1.3))  # a start near each run's steady state
    for _ in range(30):  # 15,000 s
        true, _ = sim.run(np.broadcast_to(u, (100, 300, 2)))
    assert np.abs(true[-1] - true[-2]).max() < 1e-7, "settled"
    err = 1000.0 * np.abs(true[-1] - bound.references[0]).mean(axis=1)
    assert err.min() >= bound.mean_abs_mm[0] - 1e-3, (err.min(), bound.mean_abs_mm[0])


def test_a_plant_that_can_meet_the_references_has_a_zero_bound() -> None:
    """Every effect off: the fine plant is the Torricelli model and Table 3 is its steady state."""
    refs = schedule_references([(0.65, 0.65), (0.9, 0.75)])
    b = steady_error_bound(refs, effects=FineEffects.all_off(), **COARSE)
    assert (b.mean_abs_mm < 0.05).all(), b.mean_abs_mm
    expected = np.array([QuadrupleTank().steady_state(*sp)[1] for sp in [(0.65, 0.65), (0.9, 0.75)]])
    np.testing.assert_allclose(b.inputs, expected, rtol=0, atol=2 * b.spacing.max())


def test_fine_plant_bound_is_far_above_a_tenth_of_a_millimetre(bound) -> None:  # type: ignore[no-untyped-def]
    """The 4-tank 0.1 mm target of issue #9 is out of reach of any constant input."""
    assert bound.mean_abs_mm[0] > 1.0
    assert "mean over segments" in bound.table()


def test_bad_arguments() -> None:
    with pytest.raises(DimensionError, match="references"):
        steady_error_bound(np.zeros((2, 3)))
    with pytest.raises(ConfigurationError, match="points"):
        steady_error_bound(np.full(4, 0.5), points=4)


def test_cli_prints_and_writes_the_bound(tmp_path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    import functools
    import json

    import convexmpc.study.steady_bound as sb
    from convexmpc.study.cli import main

    monkeypatch.setattr(sb, "steady_error_bound", functools.partial(sb.steady_error_bound, **COARSE))
    out = tmp_path / "bound.json"
    assert main(["steady-bound", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert len(data["inputs"]) == 4 and data["sse_mm"] > 1.0
    assert "mean over segments" in capsys.readouterr().out
    assert main(["steady-bound", "--json", str(out)]) == 2  # no silent overwrite
    assert "--force" in capsys.readouterr().err


def test_offset_free_l1_reaches_the_bound_and_least_squares_does_not(bound) -> None:  # type: ignore[no-untyped-def]
    """On the fine plant the L1 target brings the paper's metric down to the plant's own limit."""
    from convexmpc import LMPC, OffsetFreeMPC, simulate
    from convexmpc.sim.metrics import steady_state_error

    model = QuadrupleTank()
    sched = schedule_from_levels(model, [(3000.0, 0.5, 0.75)])
    err = {}
    for target in ("references-l1", "references"):
        traj = simulate(
            FinePlant(effects=FineEffects.noise_free()),
            OffsetFreeMPC(LMPC(model), target=target, controlled=(0, 1)),
            sched,
            PAPER_X0,
        )
        err[target] = steady_state_error(traj, sched).sse_mm
    assert err["references-l1"] == pytest.approx(bound.mean_abs_mm[0], abs=0.01), err
    assert err["references"] > bound.mean_abs_mm[0] + 0.5, err
