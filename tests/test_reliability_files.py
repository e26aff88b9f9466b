"""Reliability (issue #19): writes that leave nothing behind, keep modes, and never write NaN as JSON.

A kill is simulated with ``os.fork``: the child does the write with one step patched to
``SIGKILL`` itself right there, so no ``finally`` and no clean-up runs, exactly as under a
real kill; the parent then looks at what is left and runs the next write.  (The command-line
SIGKILL tests, with real processes, are in tests/test_reliability_processes.py.)
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import signal
import stat
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

import convexmpc.io as cio
import nn.dataset_folders as folders
from convexmpc.errors import ConfigurationError, NotFiniteError
from nn.artifact import ArtifactError, load_network, recover_artifact, save_network
from nn.dataset import generate_dataset, load_dataset, recover_dataset
from nn.excitation import ExcitationSettings
from nn.network import FNN, Architecture, Normalization
from plants import BatchSimulator, FineEffects

FP = "test-plant"
TINY = ExcitationSettings(prbs_days=0.01, constant_days=0.0)  # 174 rows on 2 runs


def tiny_network(seed: int) -> FNN:
    norm = Normalization((1.6, 2.0, 0.7, 0.7, 0.7, 0.7), (0.9, 1.1, 0.3, 0.3, 0.3, 0.3), (0.0,) * 4, (0.02,) * 4)
    return FNN(Architecture(4, 2, (3,)), norm, generator=torch.Generator().manual_seed(seed))


def write_set(folder: Path, seed: int, overwrite: bool = True) -> Path:
    sim = BatchSimulator(effects=FineEffects.all_on())
    return generate_dataset(sim, folder, TINY, runs=2, seed=seed, chunk_steps=32, overwrite=overwrite, progress=False).path


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.fixture
def umask027() -> Iterator[None]:
    old = os.umask(0o027)
    try:
        yield
    finally:
        os.umask(old)


def killed_in_child(action: Callable[[], object]) -> None:
    """Run ``action`` in a forked child that is expected to SIGKILL itself; fail if it does not."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            action()
        finally:
            os._exit(3)  # not killed: the parent sees exit status 3
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, f"child status {status}"


def kill_after(n: int, real: Callable[..., object]) -> Callable[..., object]:
    """``real`` that SIGKILLs the process after its ``n``-th call."""
    calls = {"n": 0}

    def wrapped(*args: object, **kwargs: object) -> object:
        out = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return out

    return wrapped


def hidden(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.startswith("."))


# ---- modes --------------------------------------------------------------------------------------
def test_new_files_and_folders_get_the_umask_and_replaced_ones_keep_their_mode(tmp_path: Path, umask027: None) -> None:
    f = cio.write_json(tmp_path / "r.json", {"v": 1})
    assert mode(f) == 0o640  # 0666 & ~027, not mkstemp's 0600
    f.chmod(0o604)
    cio.write_json(f, {"v": 2}, overwrite=True)
    assert mode(f) == 0o604 and json.loads(f.read_text()) == {"v": 2}
    w, c = cio.atomic_write_files({tmp_path / "a.bin": b"1", tmp_path / "a.json": b"1"})
    assert mode(w) == mode(c) == 0o640
    c.chmod(0o644)
    cio.atomic_write_files({w: b"2", c: b"2"}, overwrite=True)
    assert (mode(w), mode(c)) == (0o640, 0o644)
    s = write_set(tmp_path / "set", 0)
    assert mode(s) == 0o750 and all(mode(s / n) == 0o640 for n in folders.FILES)
    s.chmod(0o755)
    (s / "inputs.npy").chmod(0o644)
    write_set(s, 1)
    assert mode(s) == 0o755 and mode(s / "inputs.npy") == 0o644 and mode(s / "targets.npy") == 0o640


# ---- JSON ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), np.float64("nan")])
def test_json_never_holds_nan_or_infinity(bad: float, tmp_path: Path) -> None:
    target = tmp_path / "r.json"
    cio.write_json(target, {"ok": 1})
    data = {"controllers": {"LMPC": {"sse_mm": bad, "steps": 3}}, "list": [1.0]}
    with pytest.raises(NotFiniteError, match=r"\$\.controllers\.LMPC\.sse_mm is NaN or infinite") as info:
        cio.write_json(target, data, overwrite=True)
    assert str(target) in str(info.value)
    assert json.loads(target.read_text()) == {"ok": 1} and hidden(tmp_path) == []
    cio.write_json(target, data, overwrite=True, nonfinite="null")
    text = target.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text)["controllers"]["LMPC"]["sse_mm"] is None


# ---- leftovers of single files and of sets --------------------------------------------------------
def test_a_write_removes_the_temporary_files_of_a_dead_writer_but_not_of_a_live_one(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    target = tmp_path / "r.json"
    dead = tmp_path / ".r.json.0123456789ab.tmp"
    dead.write_bytes(b'{"half": ')
    live = tmp_path / ".r.json.ba9876543210.tmp"
    live.write_bytes(b"being written")
    fd = os.open(live, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as the process writing it holds it (flock: per open file, so this process sees it too)
    try:
        cio.write_json(target, {"v": 1})
        assert not dead.exists() and live.exists()
    finally:
        os.close(fd)
    assert hidden(tmp_path) == [live.name]
    with caplog.at_level(logging.WARNING, logger="convexmpc.io"):
        cio.write_json(target, {"v": 2}, overwrite=True)  # the lock is gone: the leftover goes, and it is said
    assert hidden(tmp_path) == []
    assert any(live.name in r.getMessage() and "removed" in r.getMessage() for r in caplog.records)


def test_a_model_save_killed_between_its_renames_is_completed_by_the_next_run(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    stem = tmp_path / "fnn"
    paths = save_network(stem, tiny_network(0), dt=5.0, plant_fingerprint=FP, data_hash="h0")
    new = tiny_network(1)

    def save_and_die() -> None:
        monkeypatch.setattr(os, "replace", kill_after(1, os.replace))  # new weights in place, then the kill
        save_network(stem, new, dt=5.0, plant_fingerprint=FP, data_hash="h1", overwrite=True)

    killed_in_child(save_and_die)
    left = hidden(tmp_path)
    assert any(n.endswith(".journal") for n in left) and any(n.endswith(".tmp") for n in left), left
    with pytest.raises(ArtifactError, match="interrupted save") as info:  # new weights, old card: refused, and why
        load_network(stem, plant_fingerprint=FP, dt=5.0)
    assert str(paths.weights) in str(info.value)
    with caplog.at_level(logging.WARNING, logger="convexmpc.io"):
        done = recover_artifact(stem)
    assert done and "completed an interrupted write" in done[0] and caplog.records
    assert hidden(tmp_path) == []
    net, card = load_network(stem, plant_fingerprint=FP, dt=5.0)
    assert card.data_hash == "h1"
    for a, b in zip(net.state_dict().values(), new.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_a_model_save_killed_while_staging_leaves_the_old_model_and_the_next_save_cleans_up(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    stem = tmp_path / "fnn"
    save_network(stem, tiny_network(0), dt=5.0, plant_fingerprint=FP, data_hash="h0")

    def save_and_die() -> None:
        monkeypatch.setattr(cio.os, "fsync", kill_after(1, os.fsync))  # the weights staged, the card not yet
        save_network(stem, tiny_network(1), dt=5.0, plant_fingerprint=FP, data_hash="h1", overwrite=True)

    killed_in_child(save_and_die)
    assert any(n.endswith(".tmp") for n in hidden(tmp_path))
    assert load_network(stem, plant_fingerprint=FP, dt=5.0)[1].data_hash == "h0"  # the old model, intact
    save_network(stem, tiny_network(2), dt=5.0, plant_fingerprint=FP, data_hash="h2", overwrite=True)
    assert hidden(tmp_path) == [] and sorted(os.listdir(tmp_path)) == ["fnn.json", "fnn.safetensors"]


# ---- data sets ----------------------------------------------------------------------------------
def test_a_generation_killed_midway_leaves_the_old_set_and_the_next_run_removes_its_folder(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = write_set(tmp_path / "set", 0)
    old = load_dataset(target).data_hash

    def generate_and_die() -> None:
        monkeypatch.setattr(BatchSimulator, "run", kill_after(2, BatchSimulator.run))  # two chunks written
        write_set(target, 1)

    killed_in_child(generate_and_die)
    (debris,) = hidden(tmp_path)
    assert debris.startswith(".set.") and (tmp_path / debris / "inputs.npy").exists()
    assert load_dataset(target).data_hash == old
    with caplog.at_level(logging.WARNING, logger="convexmpc.io"):
        write_set(target, 2)
    assert hidden(tmp_path) == [] and load_dataset(target).card["seed"] == 2
    assert any(debris in r.getMessage() and "unfinished data set" in r.getMessage() for r in caplog.records)


def test_the_swap_of_two_data_sets_never_leaves_the_path_empty(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = write_set(tmp_path / "set", 0)

    def swap_and_die() -> None:  # killed right after the atomic exchange, before the old set is deleted
        monkeypatch.setattr(folders, "_exchange", kill_after(1, folders._exchange))
        write_set(target, 1)

    killed_in_child(swap_and_die)
    assert load_dataset(target).card["seed"] == 1  # the new set, complete, at the path
    (debris,) = hidden(tmp_path)
    assert load_dataset(tmp_path / debris).card["seed"] == 0  # the old one, beside it
    assert recover_dataset(target) and hidden(tmp_path) == []


def test_without_an_atomic_exchange_the_next_run_restores_the_set_moved_aside_and_says_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = write_set(tmp_path / "set", 0)
    old = load_dataset(target).data_hash

    def swap_and_die() -> None:  # a file system without RENAME_EXCHANGE, killed between the two renames
        monkeypatch.setattr(folders, "_exchange", lambda a, b: False)
        real = os.replace

        def replace(src: str, dst: str) -> None:
            real(src, dst)
            if Path(dst).name == "set" and ".old." in str(dst):  # the old set has just been moved aside
                os.kill(os.getpid(), signal.SIGKILL)

        monkeypatch.setattr(os, "replace", replace)
        write_set(target, 1)

    killed_in_child(swap_and_die)
    assert not target.exists() and len(hidden(tmp_path)) == 2  # the old set aside, the new one unfinished
    with pytest.raises(ConfigurationError, match="interrupted generate-data left the previous data set") as info:
        load_dataset(target)
    assert str(target) in str(info.value)
    with caplog.at_level(logging.WARNING, logger="convexmpc.io"):
        done = recover_dataset(target)
    assert any("restored the previous data set" in d for d in done)
    assert any("restored the previous data set" in r.getMessage() for r in caplog.records)
    assert hidden(tmp_path) == [] and load_dataset(target).data_hash == old


def test_a_live_generation_is_left_alone(tmp_path: Path) -> None:
    build, fd = folders.build_folder(tmp_path / "set")  # holds the lock, as generate_dataset does
    try:
        (build / "inputs.npy").write_bytes(b"rows being written")
        assert recover_dataset(tmp_path / "set") == [] and build.exists()
    finally:
        os.close(fd)
    assert recover_dataset(tmp_path / "set") and not build.exists()
