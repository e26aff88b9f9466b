"""Safe files (issue #8): atomic writers that never overwrite silently, readers that refuse damaged files.

Every format the project reads is written here with the project's own writer, damaged
(truncated, emptied, garbled, made invalid JSON, replaced by a folder, removed) and read
back: the loader must raise the project's exception with a message naming the file.
Every writer must refuse an existing target without ``overwrite=True``, replace it with
it and leave no temporary file behind, and a write that fails midway must leave the
previous file(s) intact.

Already covered elsewhere, so not repeated: a modified data-set array caught by the hash,
a truncated data-set card and a half-truncated array (tests/test_data.py); weights with a
flipped byte or cut in half, a truncated model card, card tensor shapes that disagree with
the architecture, missing weights (tests/test_nn.py); a missing, non-zip, truncated,
modelDescription-less or model-exchange-only FMU (tests/test_fmu.py); the plain
convexmpc.io text helpers (tests/test_cli.py).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
import torch

import convexmpc.io as cio
from convexmpc import LMPC, simulate
from convexmpc.errors import ConfigurationError, ConvexMPCError
from convexmpc.sim.metrics import steady_state_error, step_time_stats
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from convexmpc.study.compare import ControllerResult
from convexmpc.study.identify import run_identify
from convexmpc.study.report import write_report, write_trajectory_csv
from nn.artifact import ArtifactError, load_network, save_network
from nn.dataset import DataSet, generate_dataset, load_dataset
from nn.excitation import ExcitationSettings
from nn.network import FNN, Architecture, Normalization
from plants import BatchSimulator, FineEffects, QuadrupleTank
from plants.fmu.export import export_fmu
from plants.fmu.plant import FMUPlant

ROOT = Path(__file__).resolve().parents[1]
FP = "test-plant"
TINY = ExcitationSettings(prbs_days=0.01, constant_days=0.0)  # 174 rows on 2 runs


def _summarize() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_summarize", ROOT / "benchmarks" / "summarize.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


SUMMARIZE = _summarize()


# ---- tiny valid files, written by the project's writers ----------------------------------------
def tiny_network(seed: int = 0, hidden: tuple[int, ...] = (3,)) -> FNN:
    norm = Normalization((1.6, 2.0, 0.7, 0.7, 0.7, 0.7), (0.9, 1.1, 0.3, 0.3, 0.3, 0.3), (0.0,) * 4, (0.02,) * 4)
    return FNN(Architecture(4, 2, hidden), norm, generator=torch.Generator().manual_seed(seed))


def write_dataset(folder: Path, seed: int = 0, overwrite: bool = False) -> DataSet:
    sim = BatchSimulator(effects=FineEffects.all_on())
    return generate_dataset(sim, folder / "set", TINY, runs=2, seed=seed, chunk_steps=32, overwrite=overwrite, progress=False)


def write_benchmark_json(path: Path, overwrite: bool = False) -> Path:
    stats = {"median": 5e-5, "mean": 6e-5, "rounds": 3, "data": [5e-5, 5e-5, 8e-5]}
    return cio.write_json(path, {"benchmarks": [{"name": "test_lmpc_step_osqp", "stats": stats}]}, overwrite=overwrite)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One folder holding a valid file (or set of files) of every format the project reads."""
    root = tmp_path_factory.mktemp("pristine")
    write_dataset(root)
    save_network(root / "fnn", tiny_network(), dt=5.0, plant_fingerprint=FP, data_hash="sha256:x")
    export_fmu(root / "tank.fmu")
    write_benchmark_json(root / "bench.json")
    return root


@pytest.fixture(scope="module")
def result() -> ControllerResult:
    model = QuadrupleTank()
    schedule = schedule_from_levels(model, [(600.0, 0.65, 0.65), (1200.0, 0.5, 0.75)])
    traj = simulate(model, LMPC(model), schedule, PAPER_X0)
    return ControllerResult("LMPC", traj, steady_state_error(traj, schedule), step_time_stats(traj))


# ---- readers -----------------------------------------------------------------------------------
def _load_dataset(root: Path) -> object:
    return load_dataset(root / "set")


def _load_network(root: Path) -> object:
    return load_network(root / "fnn", plant_fingerprint=FP, dt=5.0)


def _load_fmu(root: Path) -> object:
    FMUPlant(root / "tank.fmu").close()
    return None


def _load_benchmark(root: Path) -> object:
    return SUMMARIZE.load_results(root / "bench.json")


LOADERS: dict[str, tuple[Callable[[Path], object], type[ConvexMPCError]]] = {
    "dataset": (_load_dataset, ConfigurationError),
    "network": (_load_network, ArtifactError),
    "fmu": (_load_fmu, ConfigurationError),
    "benchmark": (_load_benchmark, ConfigurationError),
}


# ---- damages -------------------------------------------------------------------------------------
def half(f: Path) -> None:
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def empty(f: Path) -> None:
    f.write_bytes(b"")


def garble(f: Path) -> None:
    """Overwrite 16 bytes in the middle with 0xFF (never valid UTF-8, never the float32 levels stored)."""
    raw = bytearray(f.read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 16] = b"\xff" * 16
    f.write_bytes(bytes(raw))


def npy_header(f: Path) -> None:
    """Garble the dictionary of a .npy header (bytes 12..40)."""
    raw = bytearray(f.read_bytes())
    raw[12:40] = b"\xff" * 28
    f.write_bytes(bytes(raw))


def not_json(f: Path) -> None:
    f.write_text('{"rows": 12, not json', encoding="utf-8")


def json_list(f: Path) -> None:
    f.write_text("[1, 2, 3]\n", encoding="utf-8")


def drop(key: str) -> Callable[[Path], None]:
    def damage(f: Path) -> None:
        data = json.loads(f.read_text(encoding="utf-8"))
        del data[key]
        f.write_text(json.dumps(data), encoding="utf-8")

    damage.__name__ = f"drop_{key}"
    return damage


def set_key(key: str, value: Any) -> Callable[[Path], None]:
    def damage(f: Path) -> None:
        data = json.loads(f.read_text(encoding="utf-8"))
        data[key] = value
        f.write_text(json.dumps(data), encoding="utf-8")

    damage.__name__ = f"set_{key}_{value!r}"
    return damage


def to_folder(f: Path) -> None:
    f.unlink()
    f.mkdir()
    (f / "inside").write_text("x", encoding="utf-8")


def remove(f: Path) -> None:
    f.unlink()


def float64(f: Path) -> None:
    """Same values and shape, float64 instead of float32."""
    np.save(f, np.load(f).astype(np.float64))


def fewer_rows(f: Path) -> None:
    np.save(f, np.load(f)[:10])


def _reseal(weights: Path, blob: bytes) -> None:
    """Write ``blob`` as the weights and record its sha256 in the card, so only the parser can object."""
    weights.write_bytes(blob)
    card = weights.with_suffix(".json")
    data = json.loads(card.read_text(encoding="utf-8"))
    data["weights_sha256"] = hashlib.sha256(blob).hexdigest()
    card.write_text(json.dumps(data), encoding="utf-8")


def resealed_garbled_header(f: Path) -> None:
    raw = bytearray(f.read_bytes())
    raw[10:26] = b"\xff" * 16
    _reseal(f, bytes(raw))


def resealed_other_network(f: Path) -> None:
    import safetensors.torch

    state = {k: v.contiguous() for k, v in tiny_network(hidden=(5,)).state_dict().items()}
    _reseal(f, safetensors.torch.save(state))


@dataclass(frozen=True)
class Damage:
    fmt: str
    file: str
    damage: Callable[[Path], None]
    match: str

    def __str__(self) -> str:
        return f"{self.fmt}:{self.file}:{getattr(self.damage, '__name__', 'damage')}"


DAMAGES = [
    # data set: inputs.npy / targets.npy / card.json (hash check, half inputs, truncated card: tests/test_data.py)
    Damage("dataset", "set/inputs.npy", empty, "empty"),
    Damage("dataset", "set/inputs.npy", garble, "data_hash"),
    Damage("dataset", "set/inputs.npy", npy_header, "truncated or corrupt"),
    Damage("dataset", "set/inputs.npy", to_folder, "not a regular file"),
    Damage("dataset", "set/inputs.npy", remove, "missing"),
    Damage("dataset", "set/targets.npy", half, "truncated or corrupt"),
    Damage("dataset", "set/targets.npy", garble, "data_hash"),
    Damage("dataset", "set/targets.npy", float64, "float32"),
    Damage("dataset", "set/targets.npy", fewer_rows, "shape"),
    Damage("dataset", "set/card.json", empty, "not valid JSON"),
    Damage("dataset", "set/card.json", garble, "not valid JSON"),
    Damage("dataset", "set/card.json", not_json, "not valid JSON"),
    Damage("dataset", "set/card.json", json_list, "expected an object"),
    Damage("dataset", "set/card.json", drop("rows"), "lacks 'rows'"),
    Damage("dataset", "set/card.json", set_key("rows", "many"), "'rows'"),
    Damage("dataset", "set/card.json", set_key("dt", None), "'dt'"),
    Damage("dataset", "set/card.json", to_folder, "not a regular file"),
    Damage("dataset", "set/card.json", remove, "no card.json"),
    # network artefact: .safetensors + .json card (sha256 of flipped/halved weights, truncated card: tests/test_nn.py)
    Damage("network", "fnn.safetensors", empty, "sha256"),
    Damage("network", "fnn.safetensors", resealed_garbled_header, "corrupt"),
    Damage("network", "fnn.safetensors", resealed_other_network, "tensors in"),
    Damage("network", "fnn.safetensors", to_folder, "cannot be read"),
    Damage("network", "fnn.json", empty, "truncated or corrupt"),
    Damage("network", "fnn.json", garble, "not UTF-8"),
    Damage("network", "fnn.json", not_json, "truncated or corrupt"),
    Damage("network", "fnn.json", json_list, "JSON object"),
    Damage("network", "fnn.json", drop("weights_sha256"), "weights_sha256"),
    Damage("network", "fnn.json", set_key("dt", "fast"), "dt"),
    Damage("network", "fnn.json", set_key("weights_file", "../fnn.safetensors"), "weights_file"),
    Damage("network", "fnn.json", to_folder, "not a regular file"),
    Damage("network", "fnn.json", remove, "no model card"),
    # FMU (missing, not a zip, cut at 2000 bytes: tests/test_fmu.py)
    Damage("fmu", "tank.fmu", half, "not an FMU"),
    Damage("fmu", "tank.fmu", empty, "not an FMU"),
    Damage("fmu", "tank.fmu", garble, "corrupt"),
    Damage("fmu", "tank.fmu", to_folder, "no FMU file"),
    # pytest-benchmark JSON read by benchmarks/summarize.py
    Damage("benchmark", "bench.json", half, "not valid JSON"),
    Damage("benchmark", "bench.json", empty, "not valid JSON"),
    Damage("benchmark", "bench.json", garble, "not valid JSON"),
    Damage("benchmark", "bench.json", json_list, "pytest-benchmark"),
    Damage("benchmark", "bench.json", drop("benchmarks"), "pytest-benchmark"),
    Damage("benchmark", "bench.json", to_folder, "cannot be read"),
    Damage("benchmark", "bench.json", remove, "cannot be read"),
]


def _names(message: str, file: Path) -> bool:
    """Does ``message`` name ``file`` (its full path, or its folder and its name)?"""
    return str(file) in message or (str(file.parent) in message and file.name in message)


@pytest.mark.parametrize("case", DAMAGES, ids=str)
def test_damaged_file_is_refused_with_a_message_naming_it(case: Damage, pristine: Path, tmp_path: Path) -> None:
    root = tmp_path / "copy"
    shutil.copytree(pristine, root)
    load, error = LOADERS[case.fmt]
    load(root)  # the undamaged copy loads
    target = root / case.file
    case.damage(target)
    with pytest.raises(error, match=case.match) as info:
        load(root)
    assert isinstance(info.value, ConvexMPCError)
    assert _names(str(info.value), target), f"{info.value} does not name {target}"


def test_corrupt_fmu_leaves_no_extracted_files(pristine: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    fmu = tmp_path / "tank.fmu"
    shutil.copyfile(pristine / "tank.fmu", fmu)
    garble(fmu)
    with pytest.raises(ConfigurationError, match="corrupt"):
        FMUPlant(fmu)
    assert list(scratch.iterdir()) == []


def test_summarize_exits_2_naming_the_bad_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_benchmark_json(tmp_path / "bench.json")
    assert SUMMARIZE.main(str(path)) == 0
    capsys.readouterr()
    half(path)
    assert SUMMARIZE.main(str(path)) == 2
    captured = capsys.readouterr()
    assert str(path) in captured.err and "not valid JSON" in captured.err and captured.out == ""


def test_summarize_reads_the_nn_loop_beside_its_same_run_reference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A loop over its absolute target fails the exit status; the summary still reads it beside the reference."""
    stats = {"median": 7.4e-4, "mean": 8e-4, "rounds": 3, "data": [7.4e-4, 7.4e-4, 9e-4]}
    peer = {"peer_median_s": 3.7e-5, "peer_p95_s": 4e-5, "peer_mean_s": 3.8e-5, "peer_rounds": 3}
    bench = {"name": "test_nnmpc_own_loop[rig-of]", "stats": stats, "extra_info": peer}
    path = cio.write_json(tmp_path / "nn.json", {"benchmarks": [bench]})
    assert SUMMARIZE.main(str(path)) == 1  # 740 us > 600 us
    out = capsys.readouterr().out
    assert "MISSED" in out
    usual = 20.0 * SUMMARIZE.REFERENCE_USUAL_US
    assert f"740.0 us beside the bare DAQP loop's 37.0 us in the same run (20.0x; {usual:.0f} us at its usual" in out
    assert "test_nnmpc_own_loop[rig-of] reference " in out and "[rig-of] plain" not in out


def test_worker_reopening_a_truncated_array_says_so(tmp_path: Path) -> None:
    from nn.architecture_sweep import _ArrayRef

    path = tmp_path / "inputs.npy"
    np.save(path, np.zeros((100, 6), dtype=np.float32))
    ref = _ArrayRef.of(np.load(path, mmap_mode="r"))
    assert ref.filename is not None and ref.open().shape == (100, 6)
    half(path)
    with pytest.raises(ConfigurationError, match="truncated") as info:
        ref.open()
    assert str(path) in str(info.value)


# ---- writers -------------------------------------------------------------------------------------
# each writes version ``v`` of its file(s) into ``folder`` and returns the path(s) it owns there
Writer = Callable[[Path, int, bool], list[Path]]


def _w_bytes(folder: Path, v: int, overwrite: bool) -> list[Path]:
    return [cio.atomic_write_bytes(folder / "blob.bin", bytes([v]) * 100, overwrite=overwrite)]


def _w_json(folder: Path, v: int, overwrite: bool) -> list[Path]:
    return [cio.write_json(folder / "r.json", {"v": v}, overwrite=overwrite)]


def _w_files(folder: Path, v: int, overwrite: bool) -> list[Path]:
    return cio.atomic_write_files({folder / "a.bin": bytes([v]) * 10, folder / "a.json": b"%d" % v}, overwrite=overwrite)


def _w_network(folder: Path, v: int, overwrite: bool) -> list[Path]:
    paths = save_network(folder / "fnn", tiny_network(seed=v), dt=5.0, plant_fingerprint=FP, data_hash="h", overwrite=overwrite)
    return [paths.weights, paths.card]


def _w_dataset(folder: Path, v: int, overwrite: bool) -> list[Path]:
    return [write_dataset(folder, seed=v, overwrite=overwrite).path]


def _w_fmu(folder: Path, v: int, overwrite: bool) -> list[Path]:
    return [export_fmu(folder / "tank.fmu", overwrite=overwrite)]


WRITERS: dict[str, Writer] = {
    "atomic_write_bytes": _w_bytes,
    "write_json": _w_json,
    "atomic_write_files": _w_files,
    "save_network": _w_network,
    "generate_dataset": _w_dataset,
    "export_fmu": _w_fmu,
}


def snapshot(folder: Path) -> dict[str, bytes | None]:
    """Relative path -> content (None for folders) of everything under ``folder``, hidden files included."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


def inodes(paths: list[Path]) -> list[int]:
    return [p.stat().st_ino for p in paths]


@pytest.mark.parametrize("name", WRITERS)
def test_writer_refuses_to_overwrite_and_force_leaves_no_temp_files(name: str, tmp_path: Path) -> None:
    write = WRITERS[name]
    owned = write(tmp_path, 0, False)
    assert sorted(os.listdir(tmp_path)) == sorted(p.name for p in owned)  # nothing else, no temporary file
    before, ino = snapshot(tmp_path), inodes(owned)
    with pytest.raises(ConfigurationError, match="exists") as info:
        write(tmp_path, 1, False)
    assert any(str(p) in str(info.value) for p in owned)
    assert snapshot(tmp_path) == before and inodes(owned) == ino
    assert write(tmp_path, 1, True) == owned
    assert sorted(os.listdir(tmp_path)) == sorted(p.name for p in owned)
    assert all(a != b for a, b in zip(inodes(owned), ino, strict=True)), "each file was replaced (new inode)"


def test_trajectory_csv_refuses_to_overwrite(result: ControllerResult, tmp_path: Path) -> None:
    target = tmp_path / "t.csv"
    write_trajectory_csv(result, target)
    first = target.read_bytes()
    with pytest.raises(ConfigurationError, match="exists"):
        write_trajectory_csv(result, target)
    assert target.read_bytes() == first
    write_trajectory_csv(result, target, overwrite=True)
    assert os.listdir(tmp_path) == ["t.csv"]


def test_report_refuses_a_folder_with_report_files_before_writing(result: ControllerResult, tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "trajectory_lmpc.csv").write_text("my own measurements\n", encoding="utf-8")  # no report.md
    schedule = schedule_from_levels(QuadrupleTank(), [(600.0, 0.65, 0.65)])
    with pytest.raises(ConfigurationError, match=r"trajectory_lmpc\.csv"):
        write_report([result], schedule, out, plant_name="torricelli", table="-")
    assert snapshot(out) == {"trajectory_lmpc.csv": b"my own measurements\n"}


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_dataset_never_replaces_something_that_is_not_a_dataset(kind: str, tmp_path: Path) -> None:
    target = tmp_path / "set"
    if kind == "file":
        target.write_text("keep me", encoding="utf-8")
    else:
        target.mkdir()
        (target / "thesis.tex").write_text("keep me", encoding="utf-8")
    before = snapshot(tmp_path)
    with pytest.raises(ConfigurationError, match="refusing to replace"):
        write_dataset(tmp_path, overwrite=True)
    assert snapshot(tmp_path) == before


def test_identify_refuses_existing_model_files_before_any_work(tmp_path: Path) -> None:
    stem = tmp_path / "models" / "fnn.v2"  # a dot in the stem: the card is fnn.v2.json, not fnn.json
    weights = stem.with_name("fnn.v2.safetensors")
    weights.parent.mkdir()
    weights.write_bytes(b"an earlier model")
    with pytest.raises(ConfigurationError, match="--force") as info:
        run_identify(tmp_path / "no-such-data", stem)  # refused before the data set is even opened
    assert str(weights) in str(info.value)
    assert weights.read_bytes() == b"an earlier model"


# ---- interrupted writes --------------------------------------------------------------------------
class Boom(RuntimeError):
    """The simulated failure."""


def _raise(*_: object, **__: object) -> None:
    raise Boom("simulated failure")


def fail_fsync(mp: pytest.MonkeyPatch, folder: Path) -> AbstractContextManager[None]:
    mp.setattr(cio.os, "fsync", _raise)  # the temporary file is half written: its fsync fails
    return nullcontext()


def fail_rename_onto(name: str) -> Callable[[pytest.MonkeyPatch, Path], AbstractContextManager[None]]:
    """Make the rename that puts the new ``folder/name`` in place fail (other renames, rollbacks included, work)."""

    def sabotage(mp: pytest.MonkeyPatch, folder: Path) -> AbstractContextManager[None]:
        real = os.replace

        def replace(src: Any, dst: Any) -> None:
            if Path(dst) == folder / name and Path(src).name != name:
                raise Boom(f"simulated failure renaming onto {dst}")
            real(src, dst)

        mp.setattr(os, "replace", replace)
        return nullcontext()

    sabotage.__name__ = f"fail_rename_onto_{name}"
    return sabotage


def fail_card_serialisation(mp: pytest.MonkeyPatch, folder: Path) -> AbstractContextManager[None]:
    real = json.dumps

    def dumps(obj: Any, *args: Any, **kwargs: Any) -> str:
        if isinstance(obj, dict) and "weights_sha256" in obj:
            raise Boom("simulated failure serialising the card")
        return real(obj, *args, **kwargs)

    mp.setattr(json, "dumps", dumps)
    return nullcontext()


def fail_simulation_midway(mp: pytest.MonkeyPatch, folder: Path) -> AbstractContextManager[None]:
    real = BatchSimulator.run
    calls = {"n": 0}

    def run(self: BatchSimulator, inputs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:  # after the first chunk was written
            raise Boom("simulated failure in the second chunk")
        return real(self, inputs)

    mp.setattr(BatchSimulator, "run", run)
    return nullcontext()


def fail_fmu_build(mp: pytest.MonkeyPatch, folder: Path) -> AbstractContextManager[None]:
    from pythonfmu.builder import FmuBuilder

    mp.setattr(FmuBuilder, "build_FMU", staticmethod(_raise))
    return nullcontext()


INTERRUPTIONS: list[tuple[str, Callable[[pytest.MonkeyPatch, Path], AbstractContextManager[None]]]] = [
    ("atomic_write_bytes", fail_fsync),
    ("write_json", fail_fsync),
    ("atomic_write_files", fail_fsync),
    ("atomic_write_files", fail_rename_onto("a.json")),
    ("save_network", fail_card_serialisation),
    ("save_network", fail_rename_onto("fnn.json")),
    ("generate_dataset", fail_simulation_midway),
    ("generate_dataset", fail_rename_onto("set")),
    ("export_fmu", fail_fmu_build),
    ("export_fmu", fail_fsync),
]


@pytest.mark.parametrize(("name", "sabotage"), INTERRUPTIONS, ids=[f"{n}-{s.__name__}" for n, s in INTERRUPTIONS])
def test_interrupted_write_leaves_the_previous_files_intact(
    name: str,
    sabotage: Callable[[pytest.MonkeyPatch, Path], AbstractContextManager[None]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    write = WRITERS[name]
    owned = write(tmp_path, 0, False)
    before = snapshot(tmp_path)
    with monkeypatch.context() as mp, sabotage(mp, tmp_path), pytest.raises(Boom):
        write(tmp_path, 1, True)
    assert snapshot(tmp_path) == before, "previous files changed, or temporary files left behind"
    if name == "save_network":
        load_network(owned[1], plant_fingerprint=FP, dt=5.0)
    if name == "generate_dataset":
        load_dataset(owned[0])


# --------------------------------------------------------------------------------------
# raw array files given to training (nn.arrays.open_arrays: .npz or a folder of .npy)
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("compressed", [False, True])
@pytest.mark.parametrize("keep", [0.0, 0.5, 0.97])
def test_open_arrays_refuses_truncated_npz(tmp_path: Path, compressed: bool, keep: float) -> None:
    from nn.arrays import open_arrays

    f = tmp_path / "d.npz"
    save = np.savez_compressed if compressed else np.savez
    save(f, inputs=np.ones((100, 6), np.float32), targets=np.ones((100, 4), np.float32))
    inputs, targets = open_arrays(f)
    assert inputs.shape == (100, 6) and targets.shape == (100, 4)
    data = f.read_bytes()
    f.write_bytes(data[: int(keep * len(data))])
    with pytest.raises(ConfigurationError, match=r"d\.npz"):
        open_arrays(f)


@pytest.mark.parametrize("damage", ["empty", "half"])
def test_open_arrays_refuses_damaged_npy_in_folder(tmp_path: Path, damage: str) -> None:
    from nn.arrays import open_arrays

    np.save(tmp_path / "inputs.npy", np.ones((100, 6), np.float32))
    np.save(tmp_path / "targets.npy", np.ones((100, 4), np.float32))
    open_arrays(tmp_path)
    f = tmp_path / "inputs.npy"
    data = f.read_bytes()
    f.write_bytes(b"" if damage == "empty" else data[: len(data) // 2])
    with pytest.raises(ConfigurationError, match=r"inputs\.npy"):
        open_arrays(tmp_path)
