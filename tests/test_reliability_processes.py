"""Reliability (issue #19): child processes die with their parent; SIGKILL leaves no orphan and no debris.

Real processes, real SIGKILL: ``convexmpc generate-data`` and ``convexmpc identify`` are
started as commands, killed mid-run, and the test then checks the destination, what the
next run does with the leftovers, and (``psutil``) that no worker and no multiprocessing
resource tracker survives.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import psutil
import pytest

from convexmpc.errors import ConfigurationError
from convexmpc.processes import process_pool
from convexmpc.study.cli import main
from nn.dataset import generate_dataset, load_dataset
from nn.excitation import ExcitationSettings
from plants import BatchSimulator, FineEffects

TINY = ["--prbs-days", "0.01", "--constant-days", "0", "--runs", "2", "--no-progress"]


def _wait(condition: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


def _gone(procs: list[psutil.Process]) -> bool:
    alive = []
    for p in procs:
        try:
            if p.status() != psutil.STATUS_ZOMBIE:
                alive.append(p)
        except psutil.NoSuchProcess:
            pass
    return not alive


def _command(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from convexmpc.study.cli import main; sys.exit(main(sys.argv[1:]))", *args]


def _data_set(folder: Path, seed: int = 0) -> Path:
    sim = BatchSimulator(effects=FineEffects.all_on())  # the plant identify expects
    settings = ExcitationSettings(prbs_days=0.02, constant_days=0.0)
    return generate_dataset(sim, folder, settings, runs=2, seed=seed, chunk_steps=64, progress=False).path


def test_pool_workers_and_the_resource_tracker_die_with_a_killed_parent(tmp_path: Path) -> None:
    script = tmp_path / "parent.py"
    script.write_text(
        "import os, sys, time\n"
        "from convexmpc.processes import process_pool\n"
        "if __name__ == '__main__':\n"
        "    pool = process_pool(2)\n"
        "    pids = {f.result() for f in [pool.submit(os.getpid) for _ in range(8)]}\n"
        "    print(' '.join(map(str, sorted(pids))), flush=True)\n"
        "    time.sleep(60)\n",
        encoding="utf-8",
    )
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        workers = [psutil.Process(int(p)) for p in line.split()]
        children = psutil.Process(proc.pid).children(recursive=True)
        assert workers and {w.pid for w in workers} <= {c.pid for c in children}
        assert any("resource_tracker" in " ".join(c.cmdline()) for c in children)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        _wait(lambda: _gone(children), 5.0, "the workers and the resource tracker to exit")
    finally:
        proc.kill()


def test_pool_in_process_runs_jobs() -> None:
    with process_pool(1) as pool:
        assert pool.submit(abs, -3).result() == 3


def test_generate_data_killed_midway_keeps_the_old_set_and_the_rerun_removes_its_debris(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "set"
    assert main(["generate-data", "--out", str(out), "--seed", "1", *TINY]) == 0
    old = load_dataset(out).data_hash
    capfd.readouterr()
    proc = subprocess.Popen(
        # 17,280 rows, a few seconds of simulation: long enough to be killed while it writes
        _command("generate-data", "--out", str(out), "--force", "--prbs-days", "1", "--constant-days", "0", "--runs", "2"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:

        def writing() -> bool:
            return any(p.name.startswith(".set.") and (p / "inputs.npy").exists() for p in tmp_path.iterdir())

        _wait(writing, 60.0, "generate-data to start writing its hidden folder")
        assert proc.poll() is None, "generate-data finished before it could be killed"
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
    assert _gone(children)
    debris = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert len(debris) == 1
    assert load_dataset(out).data_hash == old  # the previous set, intact at its path
    assert main(["generate-data", "--out", str(out), "--force", "--seed", "2", *TINY]) == 0
    err = capfd.readouterr().err
    assert f"convexmpc: note: removed {tmp_path / debris[0]}" in err and "unfinished data set" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]
    assert load_dataset(out).card["seed"] == 2


def _maps_torch(p: psutil.Process) -> bool:
    try:
        return "libtorch" in Path(f"/proc/{p.pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_identify_killed_mid_sweep_leaves_no_worker_no_tracker_and_no_file(tmp_path: Path) -> None:
    data = _data_set(tmp_path / "set")
    stem = tmp_path / "models" / "fnn"
    proc = subprocess.Popen(
        _command("identify", "--data", str(data), "--out", str(stem), "--epochs", "400", "--hidden", "4", "--hidden", "5"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        parent = psutil.Process(proc.pid)

        def training() -> bool:  # a worker has unpickled its job (nn.training: torch loaded)
            kids = parent.children(recursive=True)
            return len(kids) >= 3 and any(_maps_torch(k) for k in kids if "resource_tracker" not in " ".join(k.cmdline()))

        _wait(training, 90.0, "identify's workers to start training")
        children = parent.children(recursive=True)
        assert any("resource_tracker" in " ".join(c.cmdline()) for c in children)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        _wait(lambda: _gone(children), 5.0, "identify's workers and resource tracker to exit")
    finally:
        proc.kill()
    assert not stem.parent.exists() or sorted(os.listdir(stem.parent)) == []


def test_identify_rerun_completes_a_save_killed_between_its_renames(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    from nn.artifact import load_network, save_network
    from nn.network import FNN, Architecture, Normalization
    from plants.fine_tank import BatchSimulator as Sim

    fingerprint = Sim(effects=FineEffects.all_on()).fingerprint()
    data = _data_set(tmp_path / "set")
    stem = tmp_path / "models" / "fnn"
    norm = Normalization((1.6, 2.0, 0.7, 0.7, 0.7, 0.7), (0.9, 1.1, 0.3, 0.3, 0.3, 0.3), (0.0,) * 4, (0.02,) * 4)

    def net(seed: int) -> FNN:
        return FNN(Architecture(4, 2, (3,)), norm, generator=torch.Generator().manual_seed(seed))

    save_network(stem, net(0), dt=5.0, plant_fingerprint=fingerprint, data_hash="old")
    (stem.parent / "fnn.sweep.json").write_text(json.dumps({"old": True}), encoding="utf-8")
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child: killed right after the new weights are renamed in
        real = os.replace

        def replace(src: str, dst: str) -> None:
            real(src, dst)
            os.kill(os.getpid(), signal.SIGKILL)

        monkeypatch.setattr(os, "replace", replace)
        save_network(stem, net(1), dt=5.0, plant_fingerprint=fingerprint, data_hash="new", overwrite=True)
        os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status)
    assert any(n.endswith(".journal") for n in os.listdir(stem.parent))
    # the rerun settles the leftovers first, then refuses the existing model (no --force): no training
    assert main(["identify", "--data", str(data), "--out", str(stem), "--epochs", "1", "--no-progress"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err[0].startswith("convexmpc: note: completed an interrupted write of fnn.safetensors, fnn.json")
    assert err[-1].startswith("convexmpc: error: out: ") and "--force" in err[-1]
    assert sorted(os.listdir(stem.parent)) == ["fnn.json", "fnn.safetensors", "fnn.sweep.json"]
    assert load_network(stem, plant_fingerprint=fingerprint, dt=5.0)[1].data_hash == "new"


def test_fault_suite_on_worker_processes_gives_the_serial_results() -> None:
    from convexmpc.study.benchmark import schedule_from_levels
    from convexmpc.study.registry import prediction_model
    from convexmpc.study.scenarios import run_faults

    schedule = schedule_from_levels(prediction_model(), [(600.0, 0.65, 0.65), (1200.0, 0.5, 0.75)])
    args = (["lmpc"], ["leak"], "torricelli")
    serial = run_faults(*args, schedule=schedule)
    parallel = run_faults(*args, schedule=schedule, workers=2)
    assert [(r.scenario, r.sse_mm, r.fallbacks, r.unconverged) for r in parallel] == [
        (r.scenario, r.sse_mm, r.fallbacks, r.unconverged) for r in serial
    ]


def test_comparison_on_worker_processes_gives_the_serial_trajectories() -> None:
    from convexmpc.study.benchmark import schedule_from_levels
    from convexmpc.study.compare import run_comparison
    from convexmpc.study.registry import prediction_model

    schedule = schedule_from_levels(prediction_model(), [(600.0, 0.65, 0.65), (1200.0, 0.5, 0.75)])
    args = (["lmpc", "nlmpc", "ltv"], "paper")
    _, _, serial = run_comparison(*args, schedule=schedule)
    _, _, parallel = run_comparison(*args, schedule=schedule, workers=2)
    assert [r.name for r in parallel] == [r.name for r in serial] == ["LMPC", "NLMPC", "LTV-MPC"]
    for s, p in zip(serial, parallel, strict=True):
        assert np.array_equal(p.trajectory.x, s.trajectory.x)  # the fine plant copied per worker: bit for bit
        assert np.array_equal(p.trajectory.u, s.trajectory.u)
        assert p.error.sse_mm == s.error.sse_mm


@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_comparison_refuses_a_bad_worker_count(workers: object) -> None:
    from convexmpc.study.compare import run_comparison

    with pytest.raises(ConfigurationError, match="workers"):
        run_comparison(["lmpc"], "torricelli", workers=workers)  # type: ignore[arg-type]
