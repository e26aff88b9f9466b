"""Identification data sets: one-step pairs recorded from a batched plant simulator.

A data set is a folder holding ``inputs.npy`` (M, nu + nx) — rows ``cat(u_k, y_k)`` — and
``targets.npy`` (M, nx) — rows ``y_{k+1}`` — as float32, with ``y`` the *measured* levels
(sensor noise and quantisation included when the plant has them), and ``card.json``:
plant fingerprint, dt, seed, excitation settings, row count and a sha256 of the arrays.

Generation runs the excitation through :class:`plants.fine_tank.BatchSimulator` (or any
simulator with its ``reset``/``run``/``measure``/``fingerprint`` methods) in time chunks,
writing rows into memory-mapped files, so the paper-size set (~8.3 M rows) never sits in
memory.  The folder is built under a temporary name and renamed when complete; an
existing data set is not replaced unless asked.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError
from nn.arrays import hash_arrays
from nn.excitation import ExcitationSettings, excitation

__all__ = ["CARD_VERSION", "DataSet", "generate_dataset", "load_dataset"]

CARD_VERSION = 1


@dataclass(frozen=True, eq=False)
class DataSet:
    """A loaded data set: memory-mapped ``inputs``, ``targets`` and the ``card``."""

    path: Path
    inputs: NDArray[np.float32]
    targets: NDArray[np.float32]
    card: dict[str, Any]

    @property
    def rows(self) -> int:
        """Number of one-step pairs."""
        return int(self.inputs.shape[0])

    @property
    def data_hash(self) -> str:
        """sha256 of the arrays (as recorded in the card)."""
        return str(self.card["data_hash"])


def generate_dataset(
    simulator: Any,
    out: str | os.PathLike[str],
    settings: ExcitationSettings | None = None,
    *,
    runs: int = 16,
    seed: int = 0,
    chunk_steps: int = 2048,
    overwrite: bool = False,
    progress: bool = True,
) -> DataSet:
    """Simulate the excitation on ``runs`` parallel plants and write the one-step pairs to ``out``.

    Parameters
    ----------
    simulator
        A batched simulator (``plants.fine_tank.BatchSimulator``): ``reset(x0 (B, 4), seed=)``,
        ``run(inputs (T, B, 2)) -> (true, measured)``, ``measure()``, ``fingerprint()``,
        ``dt``, ``params.tank`` (for the input bounds).
    out
        Folder to create.
    settings
        Excitation (default: the quick profile of :class:`~nn.excitation.ExcitationSettings`).
    runs
        Independent runs simulated side by side; the experiment's length is split across
        them (each run: a PRBS phase, then a random-constant phase).
    seed
        Seeds the excitation, the initial levels and the sensor noise.
    chunk_steps
        Time steps simulated and written per chunk (bounds the memory use).
    overwrite
        Replace an existing data set at ``out``.
    progress
        Show a progress bar.
    """
    settings = settings or ExcitationSettings()
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigurationError(f"out: {target} exists; pass overwrite=True (--force) to replace it")
    if abs(float(simulator.dt) - settings.dt) > 1e-12:
        raise ConfigurationError(f"settings.dt: {settings.dt} s differs from the simulator's dt = {simulator.dt} s")
    tank = simulator.params.tank
    u_min, u_max = np.array(tank.q_min), np.array(tank.q_max)
    inputs_seq = excitation(settings, u_min, u_max, runs=runs, seed=seed)
    steps = inputs_seq.shape[0]
    rng = np.random.default_rng([seed, 1])
    x0 = rng.uniform(0.3, 1.0, size=(runs, 4))
    simulator.reset(x0, seed=seed)
    rows = steps * runs
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    t_start = time.perf_counter()
    try:
        inp = np.lib.format.open_memmap(tmp / "inputs.npy", mode="w+", dtype=np.float32, shape=(rows, 6))
        tgt = np.lib.format.open_memmap(tmp / "targets.npy", mode="w+", dtype=np.float32, shape=(rows, 4))
        y_prev = simulator.measure()
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=steps, desc="generate-data", unit="step", leave=False)
        row = 0
        for t0 in range(0, steps, chunk_steps):
            u = inputs_seq[t0 : t0 + chunk_steps]
            _, measured = simulator.run(u)
            tc = u.shape[0]
            prev = np.concatenate([y_prev[None], measured[:-1]], axis=0)  # y_k, (tc, B, 4)
            n = tc * runs
            inp[row : row + n, :2] = u.reshape(n, 2)
            inp[row : row + n, 2:] = prev.reshape(n, 4)
            tgt[row : row + n] = measured.reshape(n, 4)
            row += n
            y_prev = measured[-1]
            if bar is not None:
                bar.update(tc)
        if bar is not None:
            bar.close()
        inp.flush()
        tgt.flush()
        digest = hash_arrays(inp, tgt)
        del inp, tgt
        card = {
            "card_version": CARD_VERSION,
            "kind": "convexmpc one-step data set",
            "plant_fingerprint": simulator.fingerprint(),
            "dt": float(simulator.dt),
            "seed": int(seed),
            "runs": int(runs),
            "steps_per_run": int(steps),
            "rows": int(rows),
            "columns": {"inputs": ["qa", "qb", "y1", "y2", "y3", "y4"], "targets": ["y1", "y2", "y3", "y4"]},
            "units": {"q": "m3/h", "y": "m"},
            "levels": "measured",
            "effects": {k: bool(v) for k, v in vars(simulator.effects).items()} if hasattr(simulator, "effects") else None,
            "excitation": settings.to_dict(),
            "data_hash": digest,
            "seconds": time.perf_counter() - t_start,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        (tmp / "card.json").write_text(json.dumps(card, indent=2) + "\n")
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return load_dataset(target, verify=False)


def load_dataset(path: str | os.PathLike[str], *, plant_fingerprint: str | None = None, verify: bool = True) -> DataSet:
    """Open a data set (memory-mapped) and check it.

    Raises
    ------
    ConfigurationError
        Missing or corrupt files, shapes that disagree with the card, a hash mismatch
        (``verify``), or a plant fingerprint other than ``plant_fingerprint``.
    """
    folder = Path(path)
    card_path = folder / "card.json"
    if not card_path.is_file():
        raise ConfigurationError(f"path: {folder} is not a data set (no card.json)")
    try:
        card = json.loads(card_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"path: {card_path} is not valid JSON (truncated or corrupt): {exc}") from exc
    for key in ("plant_fingerprint", "dt", "rows", "data_hash"):
        if key not in card:
            raise ConfigurationError(f"path: {card_path} lacks '{key}'; not a convexmpc data set card")
    try:
        inputs = np.load(folder / "inputs.npy", mmap_mode="r")
        targets = np.load(folder / "targets.npy", mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise ConfigurationError(f"path: {folder} has missing or corrupt arrays ({exc})") from exc
    rows = int(card["rows"])
    if inputs.shape != (rows, 6) or targets.shape != (rows, 4):
        raise ConfigurationError(
            f"path: arrays of shapes {inputs.shape}, {targets.shape} do not match the card's {rows} rows (truncated?)"
        )
    if plant_fingerprint is not None and card["plant_fingerprint"] != plant_fingerprint:
        raise ConfigurationError(
            f"plant_fingerprint: the data set was generated from plant {card['plant_fingerprint']}, expected {plant_fingerprint}"
        )
    if verify and hash_arrays(inputs, targets) != card["data_hash"]:
        raise ConfigurationError(f"path: the arrays in {folder} do not match the card's data_hash (modified or corrupt)")
    return DataSet(path=folder, inputs=inputs, targets=targets, card=card)
