"""Reliability (issue #19): the sweep on a real Dask cluster survives a lost worker, not a lost scheduler.

A ``dask scheduler`` and two ``dask worker`` processes (no nanny, so a killed worker stays
dead) on 127.0.0.1.  One worker is SIGKILLed while it trains: the scheduler runs its job on
the other, and the sweep's result equals a local run's.  Then the scheduler is SIGKILLed
during ``convexmpc identify --dask``: one line "lost the Dask scheduler at ADDRESS", exit 2;
and a scheduler that is not there is refused before any training.

The trainer below (the real one, after leaving a mark and a pause, so that there is a
"mid-sweep" to kill in) is imported by the workers from this file: they get ``tests/`` on
their ``PYTHONPATH``.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("distributed")

import nn.architecture_sweep as arch_sweep
from convexmpc.study.cli import main
from nn.dataset import generate_dataset, load_dataset
from nn.excitation import ExcitationSettings
from nn.training import TrainResult, TrainSettings, train
from plants import BatchSimulator, FineEffects

GRID = ((3,), (4,))
SETTINGS = TrainSettings(epochs=2, progress=False)
MARKS = "CONVEXMPC_TEST_MARKS"


def marked_trainer(inputs: Any, targets: Any, *, architecture: Any, settings: Any) -> TrainResult:
    """:func:`nn.training.train`, after a mark ``<label>-<pid>`` in ``$CONVEXMPC_TEST_MARKS`` and a pause."""
    marks = os.environ.get(MARKS)
    if marks:
        (Path(marks) / f"{architecture.label}-{os.getpid()}").touch()
        time.sleep(0.5)
    return train(inputs, targets, architecture=architecture, settings=settings)


def _wait(condition: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("dask")
    marks = root / "marks"
    marks.mkdir()
    env = {**os.environ, MARKS: str(marks), "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "env": env}
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    scheduler = subprocess.Popen(
        [*dask, "--host", "127.0.0.1", "--port", "0", "--scheduler-file", str(root / "s.json"), "--no-dashboard"], **quiet
    )
    procs = [scheduler]
    try:
        _wait(lambda: (root / "s.json").exists() and (root / "s.json").stat().st_size > 0, 60.0, "the scheduler")
        time.sleep(0.2)
        address = json.loads((root / "s.json").read_text())["address"]
        worker = [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard"]
        workers = [subprocess.Popen(worker, **quiet) for _ in range(2)]
        procs += workers
        sim = BatchSimulator(effects=FineEffects.all_on())
        settings = ExcitationSettings(prbs_days=0.02, constant_days=0.0)
        data = generate_dataset(sim, root / "set", settings, runs=2, seed=0, chunk_steps=64, progress=False).path
        yield {"address": address, "scheduler": scheduler, "workers": workers, "marks": marks, "data": data, "root": root}
    finally:
        for p in procs:
            p.kill()
            p.wait(10)


def _marked_pids(marks: Path) -> set[int]:
    return {int(p.name.rsplit("-", 1)[1]) for p in marks.iterdir()}


def test_a_worker_killed_mid_sweep_changes_nothing_and_a_lost_scheduler_is_one_clean_line(
    cluster: dict[str, Any], tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    data = load_dataset(cluster["data"])
    with ThreadPoolExecutor(1) as local:
        expected = arch_sweep.sweep(data, grid=GRID, settings=SETTINGS, executor=local, progress=False)
    address, marks = cluster["address"], cluster["marks"]
    workers = {w.pid: w for w in cluster["workers"]}
    with ThreadPoolExecutor(1) as bg:
        run = bg.submit(
            arch_sweep.sweep, data, grid=GRID, settings=SETTINGS, address=address, trainer=marked_trainer, progress=False
        )
        _wait(lambda: bool(_marked_pids(marks) & set(workers)), 90.0, "a worker to start training")
        victim = workers[min(_marked_pids(marks) & set(workers))]
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        result = run.result(timeout=120)
    assert [r.hidden for r in result.rows] == [r.hidden for r in expected.rows]
    for got, want in zip(result.rows, expected.rows, strict=True):
        assert (got.mse_train, got.mse_val, got.mse_test) == pytest.approx(
            (want.mse_train, want.mse_val, want.mse_test), rel=1e-9
        )
    assert result.selected_index == expected.selected_index
    # now the scheduler goes, in the middle of `convexmpc identify --dask`
    for p in marks.iterdir():
        p.unlink()
    monkeypatch.setattr(arch_sweep, "sweep", functools.partial(arch_sweep.sweep, trainer=marked_trainer))
    capfd.readouterr()
    stem = tmp_path / "m" / "fnn"
    argv = ["identify", "--data", str(cluster["data"]), "--out", str(stem), "--epochs", "2", "--no-progress", "--dask", address]
    with ThreadPoolExecutor(1) as bg:
        cli = bg.submit(main, [*argv, "--hidden", "3"])
        _wait(lambda: bool(list(marks.iterdir())), 90.0, "identify to start training on the cluster")
        cluster["scheduler"].send_signal(signal.SIGKILL)
        cluster["scheduler"].wait(10)
        code = cli.result(timeout=60)
    time.sleep(0.5)  # anything distributed would still print after the client closed
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith(f"convexmpc: error: --dask: lost the Dask scheduler at {address} during the sweep")
    assert not stem.parent.exists() or list(stem.parent.iterdir()) == []
    # no scheduler there any more: refused before any training, in one line
    monkeypatch.setattr(arch_sweep, "DASK_TIMEOUT", 1.0)
    assert main([*argv, "--hidden", "3"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"convexmpc: error: --dask: cannot reach a Dask scheduler at {address}")
