"""Identification data sets: one-step pairs recorded from a batched plant simulator.

A data set is a folder holding ``inputs.npy`` (M, nu + nx) — rows ``cat(u_k, y_k)`` — and
``targets.npy`` (M, nx) — rows ``y_{k+1}`` — as float32, with ``y`` the *measured* levels
(sensor noise and quantisation included when the plant has them), and ``card.json``:
plant fingerprint, dt, seed, excitation settings, row count, a sha256 of the arrays and the
plant's ``bounds`` (input bounds, levels from 0 to the tank rims) that make a value plausible.

Generation runs the excitation through :class:`plants.fine_tank.BatchSimulator` (or any
simulator with its ``reset``/``run``/``measure``/``fingerprint`` methods) in time chunks,
writing rows into memory-mapped files, so the paper-size set (~8.3 M rows) never sits in
memory.  The folder is built under a hidden name and put in place when complete (see
:mod:`nn.dataset_folders`: an existing set is swapped out in one atomic step, modes kept);
an existing data set is not replaced unless asked, and a folder that is not a data set is
never replaced.  What a killed generation leaves is settled by :func:`recover_dataset`,
which :func:`generate_dataset` and ``convexmpc identify`` call first.

:func:`load_dataset` refuses, with :class:`~convexmpc.errors.ConfigurationError` naming
the file and what is wrong, a missing, empty, truncated or corrupt ``card.json`` or
array file, a card with missing keys or values of the wrong type, arrays whose shape or
dtype disagree with the card, and (``verify``) arrays whose sha256 differs from the card's;
and (``verify``) with :class:`~convexmpc.errors.NotFiniteError` or
:class:`~convexmpc.errors.BoundsError` naming the data set and the first bad row, a value
that is NaN or infinite or lies outside the card's ``bounds`` widened by
:data:`PLAUSIBLE_MARGIN` of each column's range (:meth:`DataSet.check_values`, which
training runs too).  A card without ``bounds`` (written before they were recorded) is
checked for finite values only.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.io import atomic_write_text, json_text, read_json
from nn.arrays import Range, check_rows, hash_arrays
from nn.dataset_folders import FILES, build_folder, keep_modes, leftovers, recover_dataset, replace_folder
from nn.excitation import ExcitationSettings, excitation

__all__ = ["CARD_VERSION", "PLAUSIBLE_MARGIN", "DataSet", "generate_dataset", "load_dataset", "recover_dataset"]


CARD_VERSION = 1

#: Columns of ``inputs.npy`` (nu + nx) and ``targets.npy`` (nx).
_WIDTHS = {"inputs.npy": 6, "targets.npy": 4}
#: Plausible values lie within the card's bounds widened by this fraction of each column's range.
PLAUSIBLE_MARGIN = 0.05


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

    def plausible(self) -> Range | None:
        """Plausible values per column: the card's ``bounds`` widened by :data:`PLAUSIBLE_MARGIN` (None: no bounds)."""
        bounds = self.card.get("bounds")
        if not isinstance(bounds, dict):
            return None
        try:
            parts = [np.asarray(bounds[k][m], dtype=np.float64) for k in ("inputs", "targets") for m in ("min", "max")]
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigurationError(f"path: {self.path / 'card.json'} has malformed 'bounds' ({exc}) (corrupt card)") from exc
        widths = (self.inputs.shape[1], self.inputs.shape[1], self.targets.shape[1], self.targets.shape[1])
        if any(p.shape != (w,) or not np.isfinite(p).all() for p, w in zip(parts, widths, strict=True)):
            raise ConfigurationError(f"path: {self.path / 'card.json'} has 'bounds' of wrong shapes or not finite (corrupt card)")
        lo_in, hi_in, lo_t, hi_t = parts
        m_in, m_t = PLAUSIBLE_MARGIN * (hi_in - lo_in), PLAUSIBLE_MARGIN * (hi_t - lo_t)
        return lo_in - m_in, hi_in + m_in, lo_t - m_t, hi_t + m_t

    def check_values(self) -> None:
        """Scan every row: finite, and plausible (:meth:`plausible`); the error names the data set and the row.

        Raises
        ------
        NotFiniteError
            For the first row holding NaN or infinity.
        BoundsError
            For the first row holding a value outside :meth:`plausible`.
        """
        cols = self.card.get("columns")
        names = None
        if isinstance(cols, dict) and isinstance(cols.get("inputs"), list) and isinstance(cols.get("targets"), list):
            if len(cols["inputs"]) == self.inputs.shape[1] and len(cols["targets"]) == self.targets.shape[1]:
                names = (tuple(map(str, cols["inputs"])), tuple(map(str, cols["targets"])))
        check_rows(self.inputs, self.targets, what=f"the data set {self.path}", plausible=self.plausible(), columns=names)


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
        Replace an existing data set at ``out`` (a folder holding other files than a
        data set's, or a file, is never replaced).
    progress
        Show a progress bar.

    Returns
    -------
    DataSet
        The new data set, opened from ``out``.

    Raises
    ------
    ConfigurationError
        If ``out`` exists and ``overwrite`` is false, or ``out`` is not a data-set folder,
        or the settings do not fit the simulator.  On any error ``out`` is left as it was.
    """
    settings = settings or ExcitationSettings()
    target = Path(out)
    recover_dataset(target)
    _check_target(target, overwrite)
    if abs(float(simulator.dt) - settings.dt) > 1e-12:
        raise ConfigurationError(f"settings.dt: {settings.dt} s differs from the simulator's dt = {simulator.dt} s")
    tank = simulator.params.tank
    u_min, u_max = np.array(tank.q_min), np.array(tank.q_max)
    rims = [round(float(h), 9) for h in getattr(simulator.params, "tank_height", tank.h_max)]
    inputs_seq = excitation(settings, u_min, u_max, runs=runs, seed=seed)
    steps = inputs_seq.shape[0]
    rng = np.random.default_rng([seed, 1])
    x0 = rng.uniform(0.3, 1.0, size=(runs, 4))
    simulator.reset(x0, seed=seed)
    rows = steps * runs
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp, lock = build_folder(target)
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
            "bounds": {  # what a plausible value is: the input bounds, levels from empty to the rim
                "inputs": {"min": [*u_min.tolist(), 0.0, 0.0, 0.0, 0.0], "max": [*u_max.tolist(), *rims]},
                "targets": {"min": [0.0] * 4, "max": rims},
            },
            "data_hash": digest,
            "seconds": time.perf_counter() - t_start,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        atomic_write_text(tmp / "card.json", json_text(card, what=f"the card of {target}"))
        _check_target(target, overwrite)  # again: the folder may have appeared while we simulated
        keep_modes(target, tmp)
        replace_folder(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        os.close(lock)
    return load_dataset(target, verify=False)


def _check_target(target: Path, overwrite: bool) -> None:
    """Refuse an existing ``target`` unless ``overwrite``, and always one that is not a data-set folder."""
    if not target.exists():
        return
    if not overwrite:
        raise ConfigurationError(f"out: {target} exists; pass overwrite=True (--force) to replace it")
    if not target.is_dir():
        raise ConfigurationError(f"out: {target} is a file, not a data-set folder; refusing to replace it")
    foreign = sorted(p.name for p in target.iterdir() if p.name not in FILES)
    if foreign:
        raise ConfigurationError(
            f"out: {target} is not a data-set folder (it holds {foreign[:5]}); refusing to replace it, "
            "even with overwrite (--force): choose a new folder"
        )


def load_dataset(path: str | os.PathLike[str], *, plant_fingerprint: str | None = None, verify: bool = True) -> DataSet:
    """Open a data set (memory-mapped) and check it.

    Parameters
    ----------
    path
        The data-set folder written by :func:`generate_dataset`.
    plant_fingerprint
        Expected plant fingerprint (None: not checked).
    verify
        Recompute the sha256 of the arrays and compare it with the card's, and check every
        value (:meth:`DataSet.check_values`); both read every row.

    Returns
    -------
    DataSet
        Memory-mapped arrays and the card.

    Raises
    ------
    ConfigurationError
        Missing, empty, truncated or corrupt files, a card with missing keys or wrong
        types, shapes or dtypes that disagree with the card, a hash mismatch (``verify``),
        or a plant fingerprint other than ``plant_fingerprint``.  The message names the file.
    NotFiniteError, BoundsError
        (``verify``) A row holding NaN or infinity, or an implausible value; the message
        names the data set and the row.
    """
    folder = Path(path)
    if not folder.is_dir():
        what = "does not exist" if not folder.exists() else "is a file"
        _, asides = leftovers(folder) if not folder.exists() else ([], [])
        hint = (
            f"; an interrupted generate-data left the previous data set in {asides[0]}: "
            "nn.dataset.recover_dataset (or the next generate-data or identify on this path) puts it back"
            if asides
            else ""
        )
        raise ConfigurationError(f"path: {folder} {what}; expected a data-set folder (inputs.npy, targets.npy, card.json){hint}")
    card_path = folder / "card.json"
    card = _read_card(card_path)
    rows = card["rows"]
    inputs = _open_array(folder / "inputs.npy", rows)
    targets = _open_array(folder / "targets.npy", rows)
    if plant_fingerprint is not None and card["plant_fingerprint"] != plant_fingerprint:
        raise ConfigurationError(
            f"plant_fingerprint: the data set {folder} was generated from plant {card['plant_fingerprint']}, "
            f"expected {plant_fingerprint}"
        )
    if verify and hash_arrays(inputs, targets) != card["data_hash"]:
        raise ConfigurationError(
            f"path: the arrays in {folder} (inputs.npy, targets.npy) do not match the data_hash of {card_path} "
            "(modified or corrupt); regenerate the data set"
        )
    ds = DataSet(path=folder, inputs=inputs, targets=targets, card=card)
    if verify:
        ds.check_values()  # a matching hash says the files are as written, not that their values make sense
    return ds


def _read_card(card_path: Path) -> dict[str, Any]:
    """Parse and type-check ``card.json``."""
    if not card_path.exists():
        raise ConfigurationError(f"path: {card_path.parent} is not a data set (no card.json)")
    if not card_path.is_file():
        raise ConfigurationError(f"path: {card_path} is not a regular file (a folder?)")
    card = read_json(card_path)
    if not isinstance(card, dict):
        raise ConfigurationError(f"path: {card_path} holds a JSON {type(card).__name__}, expected an object (corrupt card)")
    for key in ("plant_fingerprint", "dt", "rows", "data_hash"):
        if key not in card:
            raise ConfigurationError(f"path: {card_path} lacks '{key}'; not a convexmpc data set card")
    checks = {
        "plant_fingerprint": isinstance(card["plant_fingerprint"], str),
        "data_hash": isinstance(card["data_hash"], str),
        "rows": isinstance(card["rows"], int) and not isinstance(card["rows"], bool) and card["rows"] >= 0,
        "dt": isinstance(card["dt"], (int, float))
        and not isinstance(card["dt"], bool)
        and math.isfinite(card["dt"])
        and card["dt"] > 0,
    }
    expected = {
        "plant_fingerprint": "a string",
        "data_hash": "a string",
        "rows": "an integer >= 0",
        "dt": "a finite positive number",
    }
    for key, ok in checks.items():
        if not ok:
            raise ConfigurationError(f"path: {card_path} has '{key}' = {card[key]!r}; expected {expected[key]} (corrupt card)")
    return card


def _open_array(file: Path, rows: int) -> NDArray[np.float32]:
    """Memory-map one ``.npy`` file and check it is float32 with the card's rows and the format's columns."""
    if not file.exists():
        raise ConfigurationError(f"path: {file} is missing; a data set holds {', '.join(FILES)}")
    if not file.is_file():
        raise ConfigurationError(f"path: {file} is not a regular file (a folder?)")
    if file.stat().st_size == 0:
        raise ConfigurationError(f"path: {file} is empty (0 bytes); regenerate the data set")
    try:
        arr = np.load(file, mmap_mode="r", allow_pickle=False)
    except Exception as exc:  # numpy raises assorted types (ValueError, EOFError, SyntaxError, ...) on damaged headers
        raise ConfigurationError(f"path: {file} is truncated or corrupt, not a readable .npy array ({exc})") from exc
    if not isinstance(arr, np.ndarray):  # e.g. an .npz archive under the .npy name
        raise ConfigurationError(f"path: {file} is not a single .npy array")
    shape = (rows, _WIDTHS[file.name])
    if arr.shape != shape:
        raise ConfigurationError(
            f"path: {file} holds an array of shape {arr.shape}, the card's {rows} rows need {shape} (truncated?)"
        )
    if arr.dtype != np.float32:
        raise ConfigurationError(f"path: {file} holds {arr.dtype} values, expected float32")
    return arr
