"""Reliability (issue #19): a non-finite value stops where it enters.

Plants and FMUs (a non-finite true state stops the run naming the plant and the time; a
NaN reading stays a dropout), ``compare --json`` (exit 2, no JSON), network weights (refused
at load even when the card's hash matches), data sets (non-finite or implausible rows
refused at load and before training, naming the set and the row).

The FMUs are the project's own export, copied with one file changed: the slave script
(``resources/quadtank_slave.py``) made to publish NaN, or the binary replaced by garbage.
The slave module is imported by name inside the process, so each test that loads a changed
slave takes ``quadtank_slave`` out of ``sys.modules`` first (and ``monkeypatch`` puts it back).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch

from convexmpc import LMPC, simulate
from convexmpc.errors import BoundsError, ConfigurationError, NotFiniteError, SolverError
from convexmpc.model.protocol import ModelPlant
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from convexmpc.study.cli import main
from nn.artifact import ArtifactError, load_network, save_network
from nn.dataset import generate_dataset, load_dataset
from nn.excitation import ExcitationSettings
from nn.network import FNN, Architecture, Normalization
from nn.training import TrainSettings, train
from plants import BatchSimulator, FineEffects, QuadrupleTank
from plants.fmu.export import export_fmu
from plants.fmu.plant import FMUPlant

FP = "test-plant"
SLAVE = "resources/quadtank_slave.py"


# ---- FMUs --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The exported FMU and damaged copies of it."""
    root = tmp_path_factory.mktemp("fmus")
    pristine = export_fmu(root / "tank.fmu")
    # true levels NaN from t = 50 s on; measured levels NaN for 50 s <= t < 100 s (a dropout)
    track = (
        b"            self._publish()\n            return True",
        b"            self._t_end = current_time + step_size\n            self._publish()\n            return True",
    )
    now = b"getattr(self, '_t_end', 0.0)"
    true_nan = b"        h = self._sim.true_state() * (float('nan') if " + now + b" >= 50.0 else 1.0)"
    meas_nan = b"        y = self._sim.measure() * (float('nan') if 50.0 <= " + now + b" < 100.0 else 1.0)"
    return {
        "pristine": pristine,
        "nan_levels": _copy(
            pristine, root / "nan_levels.fmu", {SLAVE: [track, (b"        h = self._sim.true_state()", true_nan)]}
        ),
        "nan_readings": _copy(
            pristine, root / "nan_readings.fmu", {SLAVE: [track, (b"        y = self._sim.measure()", meas_nan)]}
        ),
        "garbage_binary": _copy(
            pristine, root / "garbage.fmu", {"binaries/linux64/QuadrupleTankFMU.so": b"\x7fELF garbage" * 64}
        ),
    }


def _copy(src: Path, dst: Path, changes: dict[str, list[tuple[bytes, bytes]] | bytes]) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            change = changes.get(item.filename)
            if isinstance(change, bytes):
                data = change
            elif change is not None:
                for old, new in change:
                    assert old in data, f"{old!r} not in {item.filename}"
                    data = data.replace(old, new)
            zout.writestr(item, data)
    return dst


@pytest.fixture
def fresh_slave(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delitem(sys.modules, "quadtank_slave", raising=False)


def _short_run(plant: object, duration: float = 150.0) -> object:
    model = QuadrupleTank()
    schedule = schedule_from_levels(model, [(600.0, 0.65, 0.65)])
    return simulate(plant, LMPC(model), schedule, PAPER_X0, duration=duration)  # type: ignore[arg-type]


def test_fmu_with_nan_true_levels_stops_the_run_naming_the_fmu_and_the_time(fmus: dict[str, Path], fresh_slave: None) -> None:
    with FMUPlant(fmus["nan_levels"]) as plant, pytest.raises(NotFiniteError) as info:
        _short_run(plant)
    message = str(info.value)
    assert str(fmus["nan_levels"]) in message and "t = 50 s" in message and "non-finite true state" in message


def test_fmu_nan_readings_stay_dropouts(fmus: dict[str, Path], fresh_slave: None) -> None:
    with FMUPlant(fmus["nan_readings"]) as plant:
        traj = _short_run(plant)
    assert traj.dropouts == 10 * 4  # type: ignore[attr-defined]  # samples at 50..95 s, four sensors
    assert np.isfinite(traj.u).all()  # type: ignore[attr-defined]


def test_compare_json_refuses_a_run_whose_plant_went_nan(
    fmus: dict[str, Path], fresh_slave: None, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "results.json"
    code = main(["compare", "--plant", f"fmu:{fmus['nan_levels']}", "--controllers", "lmpc", "--json", str(out)])
    captured = capfd.readouterr()
    assert code == 2 and not out.exists()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("convexmpc: error: plant: FMU ") and "t = 50 s" in lines[0]
    assert str(fmus["nan_levels"]) in lines[0]


def test_fmu_with_a_garbage_binary_is_a_convexmpc_error_naming_the_file(
    fmus: dict[str, Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    plant = FMUPlant(fmus["garbage_binary"])
    cwd = Path.cwd()
    with pytest.raises(ConfigurationError, match="no binary that loads") as info:
        plant.reset(np.full(4, 0.6))
    assert str(fmus["garbage_binary"]) in str(info.value) and plant._unzipdir not in str(info.value)
    assert Path.cwd() == cwd  # fmpy changes into the binary's folder to load it; the plant changes back
    plant.close()
    code = main(["compare", "--plant", f"fmu:{fmus['garbage_binary']}", "--controllers", "lmpc"])
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(fmus["garbage_binary"]) in err[0]


def test_fmu_whose_slave_raises_is_a_convexmpc_error_with_the_slaves_message(fmus: dict[str, Path]) -> None:
    with FMUPlant(fmus["pristine"], parameters={"plant": "no-such-plant"}) as plant:
        with pytest.raises(SolverError, match="initialisation failed") as info:
            plant.reset(np.full(4, 0.6))
        assert str(fmus["pristine"]) in str(info.value) and "no-such-plant" in str(info.value)
        plant._parameters = {}
        plant.reset(np.full(4, 0.6))  # the same plant works once the slave is given a valid setting
        plant.advance(np.array([1.0, 1.0]))
        assert np.isfinite(plant.true_state()).all()


def test_a_failing_slave_leaves_the_host_interpreter_intact(fmus: dict[str, Path]) -> None:
    """pythonfmu releases a slave's objects twice when a callback raises; the exported slave logs its failures instead.

    The double release shows as a reference count of the slave's class that drops with every
    failed initialisation (and, a few failures later, as a crash at a garbage collection).
    """
    import gc

    with FMUPlant(fmus["pristine"]) as plant:
        plant.reset(np.full(4, 0.6))
        cls = sys.modules["quadtank_slave"].QuadrupleTankFMU
        plant.reset(np.full(4, 0.6))
        gc.collect()
        before = sys.getrefcount(cls)
        for _ in range(4):
            plant._parameters = {"plant": "no-such-plant"}
            with pytest.raises(SolverError, match=r"initialisation failed.*no-such-plant"):
                plant.reset(np.full(4, 0.6))
            plant._parameters = {}
            plant.reset(np.full(4, 0.6))
            gc.collect()
        assert sys.getrefcount(cls) == before


# ---- Python plants -------------------------------------------------------------------------------
class _Bursting(QuadrupleTank):
    """The Torricelli model whose step returns NaN from the ``fail_at``-th call on."""

    def __init__(self, fail_at: int) -> None:
        super().__init__()
        self.calls, self.fail_at = 0, fail_at

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        self.calls += 1
        x_next = super().step(x, u)
        return x_next * np.nan if self.calls >= self.fail_at else x_next


def test_model_plant_going_nan_stops_the_run_naming_it_and_the_time() -> None:
    with pytest.raises(NotFiniteError, match=r"_Bursting \(a model as plant\) produced a non-finite true state at t = 15 s"):
        _short_run(ModelPlant(_Bursting(fail_at=3)))


class _DroppingPlant(ModelPlant):
    """Exact plant whose sensors read NaN for samples 5 to 9 (the true state stays finite)."""

    name = "dropping test plant"

    def __init__(self) -> None:
        super().__init__(QuadrupleTank())
        self.k = 0

    def advance(self, u: np.ndarray) -> None:
        super().advance(u)
        self.k += 1

    def measure(self) -> np.ndarray:
        y = super().measure()
        return y * np.nan if 5 <= self.k < 10 else y


def test_a_nan_reading_is_a_dropout_not_an_error() -> None:
    traj = _short_run(_DroppingPlant(), duration=100.0)
    assert traj.dropouts == 5 * 4  # type: ignore[attr-defined]
    assert np.isfinite(traj.x).all()  # type: ignore[attr-defined]


# ---- networks ----------------------------------------------------------------------------------
def _network() -> FNN:
    norm = Normalization((1.6, 2.0, 0.7, 0.7, 0.7, 0.7), (0.9, 1.1, 0.3, 0.3, 0.3, 0.3), (0.0,) * 4, (0.02,) * 4)
    return FNN(Architecture(4, 2, (3,)), norm, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_weights_with_nan_are_refused_at_load_even_with_a_matching_hash(bad: float, tmp_path: Path) -> None:
    paths = save_network(tmp_path / "fnn", _network(), dt=5.0, plant_fingerprint=FP, data_hash="h")
    state = safetensors.torch.load(paths.weights.read_bytes())
    name = next(k for k in state if k.endswith("weight"))
    state[name].view(-1)[1] = bad
    blob = safetensors.torch.save({k: v.contiguous() for k, v in state.items()})
    paths.weights.write_bytes(blob)
    card = json.loads(paths.card.read_text())
    card["weights_sha256"] = hashlib.sha256(blob).hexdigest()  # the card agrees with the damaged file
    paths.card.write_text(json.dumps(card))
    with pytest.raises(ArtifactError, match="NaN or infinity") as info:
        load_network(tmp_path / "fnn", plant_fingerprint=FP, dt=5.0)
    assert str(paths.weights) in str(info.value) and name in str(info.value)


def test_a_network_with_nan_weights_is_not_saved(tmp_path: Path) -> None:
    net = _network()
    with torch.no_grad():
        next(iter(net.parameters())).view(-1)[0] = float("nan")
    with pytest.raises(NotFiniteError, match="network: tensor"):
        save_network(tmp_path / "fnn", net, dt=5.0, plant_fingerprint=FP, data_hash="h")
    assert list(tmp_path.iterdir()) == []


# ---- data sets ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pristine_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sim = BatchSimulator(effects=FineEffects.all_on())
    settings = ExcitationSettings(prbs_days=0.01, constant_days=0.0)
    folder = tmp_path_factory.mktemp("data") / "set"
    return generate_dataset(sim, folder, settings, runs=2, seed=0, chunk_steps=64, progress=False).path


@pytest.fixture
def dataset(pristine_set: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(pristine_set, tmp_path / "set"))


def _damage(folder: Path, file: str, rows: slice, column: int, value: float) -> None:
    """Change values in place and record the new hash in the card: only the value check can object."""
    from nn.arrays import hash_arrays

    arr = np.load(folder / file, mmap_mode="r+")
    arr[rows, column] = value
    arr.flush()
    del arr
    card = json.loads((folder / "card.json").read_text())
    card["data_hash"] = hash_arrays(np.load(folder / "inputs.npy"), np.load(folder / "targets.npy"))
    (folder / "card.json").write_text(json.dumps(card))


@pytest.mark.parametrize(
    ("file", "column", "value", "error", "match"),
    [
        ("targets.npy", 1, 1e30, BoundsError, r"row 6: targets column y2 = 1e\+30, outside \[-0\.073, 1\.533\]"),
        ("inputs.npy", 0, -2.0, BoundsError, r"row 6: inputs column qa = -2"),
        ("inputs.npy", 3, np.nan, NotFiniteError, r"row 6: inputs column y2 = nan"),
        ("targets.npy", 0, np.inf, NotFiniteError, r"row 6: targets column y1 = inf"),
    ],
)
def test_bad_rows_are_refused_at_load_and_before_training_naming_the_set_and_the_row(
    dataset: Path, file: str, column: int, value: float, error: type[Exception], match: str
) -> None:
    _damage(dataset, file, slice(6, None, 7), column, value)  # every 7th row
    with pytest.raises(error, match=match) as info:
        load_dataset(dataset)
    assert str(dataset) in str(info.value)
    ds = load_dataset(dataset, verify=False)  # opened without the check: training checks before it starts
    epochs: list[object] = []
    with pytest.raises(error, match=match):
        train(ds, architecture=Architecture(4, 2, (3,)), settings=TrainSettings(epochs=1, progress=False), callback=epochs.append)
    assert epochs == []


def test_identify_names_the_bad_data_set_in_one_line(dataset: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    _damage(dataset, "targets.npy", slice(6, None, 7), 1, 1e30)
    code = main(["identify", "--data", str(dataset), "--out", str(tmp_path / "m" / "fnn"), "--epochs", "1", "--no-progress"])
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(dataset) in err[0] and "row 6" in err[0]
    assert not (tmp_path / "m").exists()
