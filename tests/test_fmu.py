"""FMI co-simulation: export the tank as an FMU, step it through fmpy as a plant."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from convexmpc import LMPC, Schedule, simulate
from convexmpc.errors import ConfigurationError, ConvexMPCError, DimensionError
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from plants import QuadrupleTank
from plants.fine_params import FineEffects
from plants.fine_tank import FinePlant
from plants.fmu.export import export_fmu
from plants.fmu.plant import FMUPlant


@pytest.fixture(scope="module")
def fmu_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_fmu(tmp_path_factory.mktemp("fmu") / "QuadrupleTankFMU.fmu")


def _short_schedule(model: QuadrupleTank) -> Schedule:
    return schedule_from_levels(model, [(600.0, 0.65, 0.65), (1200.0, 0.5, 0.75)])


def test_export_is_a_cosimulation_fmu(fmu_path: Path) -> None:
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    assert md.coSimulation is not None
    names = {v.name for v in md.modelVariables}
    assert {"qa", "qb", "h1", "h2", "h3", "h4", "y1", "y4", "plant", "seed", "h1_0"} <= names
    with zipfile.ZipFile(fmu_path) as zf:
        members = zf.namelist()
    assert any(m.startswith("resources/plants/") for m in members), "the plants package travels inside the FMU"


def test_export_refuses_to_overwrite(fmu_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="exists"):
        export_fmu(fmu_path)
    with pytest.raises(ConfigurationError, match=r"\.fmu"):
        export_fmu(fmu_path.with_suffix(".zip"))


def test_torricelli_round_trip_is_exact(fmu_path: Path) -> None:
    model = QuadrupleTank()
    sched = _short_schedule(model)
    with FMUPlant(fmu_path, parameters={"plant": "torricelli"}) as plant:
        via_fmu = simulate(plant, LMPC(model), sched, PAPER_X0)
    direct = simulate(model, LMPC(model), sched, PAPER_X0)
    assert np.abs(via_fmu.x - direct.x).max() < 1e-12
    assert np.abs(via_fmu.u - direct.u).max() < 1e-12


@pytest.mark.parametrize("noise", [False, True])
def test_fine_plant_round_trip_matches_python(fmu_path: Path, noise: bool) -> None:
    model = QuadrupleTank()
    sched = _short_schedule(model)
    with FMUPlant(fmu_path, parameters={"plant": "fine", "noise": noise}) as plant:
        via_fmu = simulate(plant, LMPC(model), sched, PAPER_X0, seed=3)
    effects = FineEffects.all_on() if noise else FineEffects.noise_free()
    direct = simulate(FinePlant(effects=effects), LMPC(model), sched, PAPER_X0, seed=3)
    assert np.abs(via_fmu.x - direct.x).max() < 1e-6
    assert np.abs(via_fmu.y - direct.y).max() < 1e-6
    if noise:
        assert np.abs(direct.y - direct.x).max() > 0, "noise on: readings differ from the true levels"


def test_missing_and_corrupt_files(tmp_path: Path, fmu_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="no FMU file"):
        FMUPlant(tmp_path / "nope.fmu")
    bad = tmp_path / "bad.fmu"
    bad.write_bytes(b"this is not a zip archive")
    with pytest.raises(ConfigurationError, match="not an FMU"):
        FMUPlant(bad)
    truncated = tmp_path / "truncated.fmu"
    truncated.write_bytes(fmu_path.read_bytes()[:2000])
    with pytest.raises(ConfigurationError):
        FMUPlant(truncated)
    no_md = tmp_path / "no_md.fmu"
    with zipfile.ZipFile(fmu_path) as src, zipfile.ZipFile(no_md, "w") as dst:
        for item in src.infolist():
            if item.filename != "modelDescription.xml":
                dst.writestr(item, src.read(item.filename))
    with pytest.raises(ConfigurationError, match=r"modelDescription\.xml"):
        FMUPlant(no_md)


def test_model_exchange_only_fmu_is_refused(tmp_path: Path, fmu_path: Path) -> None:
    me = tmp_path / "me_only.fmu"
    with zipfile.ZipFile(fmu_path) as src, zipfile.ZipFile(me, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                start = text.index("<CoSimulation")
                end = text.index(">", text.index("</CoSimulation>") if "</CoSimulation>" in text else start) + 1
                text = text[:start] + '<ModelExchange modelIdentifier="QuadrupleTankFMU"/>' + text[end:]
                data = text.encode()
            dst.writestr(item, data)
    with pytest.raises(ConfigurationError, match="co-simulation"):
        FMUPlant(me)


def test_unknown_variable_names(fmu_path: Path) -> None:
    with pytest.raises(ConfigurationError, match=r"inputs: \['pump_a'\]"):
        FMUPlant(fmu_path, inputs=("pump_a", "qb"))
    with pytest.raises(ConfigurationError, match="outputs"):
        FMUPlant(fmu_path, outputs=("h1", "h2", "h3", "level4"))
    with pytest.raises(ConfigurationError, match="parameters"):
        FMUPlant(fmu_path, parameters={"colour": 1.0})
    with pytest.raises(DimensionError, match="measured"):
        FMUPlant(fmu_path, measured=("y1", "y2"))


def test_plant_contract(fmu_path: Path) -> None:
    with FMUPlant(fmu_path, parameters={"plant": "torricelli"}) as plant:
        with pytest.raises(ConfigurationError, match="reset"):
            plant.advance(np.array([1.0, 1.0]))
        plant.reset(np.full(4, 0.6))
        with pytest.raises(DimensionError, match="u"):
            plant.advance(np.array([1.0, 1.0, 1.0]))
        with pytest.raises(DimensionError, match="x0"):
            plant.reset(np.full(3, 0.6))
        plant.advance(np.array([1.6, 2.0]))
        assert plant.time == 5.0
        expected = QuadrupleTank().step(np.full(4, 0.6), np.array([1.6, 2.0]))
        assert np.allclose(plant.true_state(), expected, atol=1e-12)
        # a reset starts over
        plant.reset(np.full(4, 0.5))
        assert plant.time == 0.0
        assert np.allclose(plant.true_state(), 0.5)


def test_fmu_refuses_a_step_that_is_not_a_multiple_of_dt(fmu_path: Path) -> None:
    with FMUPlant(fmu_path, parameters={"plant": "torricelli"}, dt=2.5) as plant:
        plant.reset(np.full(4, 0.6))
        with pytest.raises(ConvexMPCError, match="doStep"):
            plant.advance(np.array([1.0, 1.0]))


def test_close_removes_extracted_files(fmu_path: Path) -> None:
    plant = FMUPlant(fmu_path, parameters={"plant": "torricelli"})
    folder = Path(plant._unzipdir)
    assert folder.is_dir()
    plant.close()
    assert not folder.exists()
    shutil.rmtree(folder, ignore_errors=True)
