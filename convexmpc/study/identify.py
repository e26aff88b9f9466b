"""The identification workflow (paper sections 4.4 and 5.1): profiles, data, sweep, the shipped model.

``quick`` (default) finishes in minutes on two cores; ``paper`` uses the paper's lengths
(30 + 450 days of excitation, 100 epochs for each of the 9 networks).  The network that
ships with the package (:func:`shipped_model_path`) was produced by
``convexmpc identify`` with the settings recorded in its card.

Both workflows check their arguments before any long work (lengths finite, counts >= 1, no
silent fallback to the profile for 0), settle what an interrupted earlier run left at
their destinations (:func:`nn.dataset.recover_dataset`, :func:`nn.artifact.recover_artifact`,
:func:`convexmpc.io.recover_files`), and name the data set in errors about it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, NotFiniteError
from convexmpc.io import atomic_write_text, json_text, recover_files
from convexmpc.study import networks
from nn.excitation import ExcitationSettings
from nn.training import LRSchedule, TrainSettings
from plants.fine_tank import BatchSimulator
from plants.registry import canonical_plant

__all__ = [
    "PROFILES",
    "Profile",
    "data_simulator",
    "load_shipped_model",
    "run_generate",
    "run_identify",
    "shipped_model_path",
]


@dataclass(frozen=True)
class Profile:
    """Lengths and training settings of one identification profile."""

    name: str
    excitation: ExcitationSettings
    runs: int
    train: TrainSettings
    residual: bool = True


#: ``quick``: 1 + 15 days of excitation (276 k samples), 30 epochs; ``paper``: Table 2 and section 5.1.
PROFILES: Mapping[str, Profile] = MappingProxyType(
    {
        "quick": Profile(
            name="quick",
            excitation=ExcitationSettings(prbs_days=1.0, constant_days=15.0),
            runs=32,
            train=TrainSettings(epochs=30, progress=False),
        ),
        "paper": Profile(
            name="paper",
            excitation=ExcitationSettings.paper(),
            runs=1024,
            train=TrainSettings(epochs=100, progress=False),
        ),
    }
)


def data_simulator(plant: str = "rig", *, noise: bool | None = None) -> BatchSimulator:
    """The plant the data come from (default: the rig, every effect on, sensors included).

    See :func:`convexmpc.study.networks.data_simulator` (``noise``: the plant's data-noise
    setting by default; the ``paper`` preset's data are noise-free).
    """
    return networks.data_simulator(plant, noise=noise)


def shipped_model_path(plant: str = "rig") -> Path:
    """Stem of the network that ships for ``plant`` (``nn/models/``; default: the rig's).

    Raises
    ------
    ConfigurationError
        If no network ships for ``plant`` (see :func:`convexmpc.study.networks.choose_network`
        for the fallback the study uses).
    """
    key = canonical_plant(plant)
    if key not in networks.SHIPPED_NETWORKS:
        raise ConfigurationError(f"plant: no network ships for {key!r}; shipped: {sorted(networks.SHIPPED_NETWORKS)}")
    return networks.MODELS_DIR / networks.SHIPPED_NETWORKS[key]


def load_shipped_model(plant: str = "rig") -> Any:
    """The network shipped for ``plant`` as a :class:`nn.NetworkModel` of it (refused if stale or another plant's)."""
    return networks.load_plant_network(shipped_model_path(plant), plant)


def _profile(name: str) -> Profile:
    if name not in PROFILES:
        raise ConfigurationError(f"profile: expected one of {sorted(PROFILES)}, got {name!r}")
    return PROFILES[name]


def _count(name: str, value: object, default: int) -> int:
    """``value`` as an integer >= 1 (``default`` when None; 0 is an error, not "the default")."""
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigurationError(f"{name}: expected an integer >= 1, got {value!r}")
    return value


def _seed(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigurationError(f"seed: expected an integer >= 0, got {value!r}")
    return value


def _days(name: str, value: object) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < math.inf:
        raise ConfigurationError(f"{name}: expected a finite length >= 0 days, got {value!r}")
    return float(value)


def run_generate(
    out: str | os.PathLike[str],
    *,
    profile: str = "quick",
    runs: int | None = None,
    seed: int = 0,
    prbs_days: float | None = None,
    constant_days: float | None = None,
    overwrite: bool = False,
    progress: bool = True,
    plant: str = "rig",
    noise: bool | None = None,
) -> Any:
    """Generate the identification data set of ``profile`` (lengths overridable) into the folder ``out``.

    ``plant`` and ``noise``: the simulator the data come from (:func:`data_simulator`).

    Raises
    ------
    ConfigurationError
        For an unknown profile, ``runs`` < 1, a negative ``seed``, a length that is not a
        finite number of days >= 0 (all before any simulation), or an ``out`` that exists
        (without ``overwrite``) or is not a data set.
    """
    from nn.dataset import generate_dataset

    prof = _profile(profile)
    n_runs = _count("runs", runs, prof.runs)
    seed = _seed(seed)
    prbs_days, constant_days = _days("prbs_days", prbs_days), _days("constant_days", constant_days)
    exc = prof.excitation
    if prbs_days is not None:
        exc = replace(exc, prbs_days=prbs_days)
    if constant_days is not None:
        exc = replace(exc, constant_days=constant_days)
    sim = data_simulator(plant, noise=noise)
    return generate_dataset(sim, out, exc, runs=n_runs, seed=seed, overwrite=overwrite, progress=progress)


def run_identify(
    data: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    profile: str = "quick",
    epochs: int | None = None,
    grid: Sequence[Sequence[int]] | None = None,
    lr_schedule: LRSchedule | None = None,
    seed: int = 0,
    workers: int = 2,
    address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    plant: str = "rig",
    noise: bool | None = None,
    executor: Any = None,
) -> tuple[Any, Path]:
    """Sweep the 9 architectures (or ``grid``) on the data set ``data``; save the selected network at ``out``.

    ``epochs`` and ``lr_schedule`` override the profile's training settings.  ``plant`` and
    ``noise`` name the simulator the data must come from (:func:`data_simulator`: the data
    set's card must carry its fingerprint, which the network's card then holds);
    ``executor`` runs the sweep's jobs (default: ``workers`` local processes, or ``address``).

    Writes ``<out>.safetensors``, ``<out>.json`` (the card, with the profile and the sweep
    table) and ``<out>.sweep.json``.  Returns the sweep result and the card path.

    Before any training: the settings are checked (``epochs`` and ``workers`` >= 1, no
    silent fallback to the profile for 0), an interrupted earlier save at ``out`` is
    completed and a data set an interrupted ``generate-data`` left aside is put back (both
    logged), existing model files are refused without ``overwrite``, and the data set is
    loaded and checked (hash, every row finite and plausible).  Errors about the data name
    the data set.
    """
    from nn.architecture_sweep import check_address, sweep
    from nn.artifact import artifact_paths, recover_artifact, save_network
    from nn.dataset import load_dataset, recover_dataset

    prof = _profile(profile)
    settings = replace(prof.train, seed=_seed(seed), epochs=_count("epochs", epochs, prof.train.epochs))
    if lr_schedule is not None:
        settings = replace(settings, lr_schedule=lr_schedule)
    workers = _count("workers", workers, 2)
    if address is not None:
        address = check_address(address)
    stem = Path(out)
    paths = artifact_paths(stem)
    sweep_path = paths.card.with_name(paths.card.stem + ".sweep.json")
    recover_artifact(stem)
    recover_files([sweep_path])
    recover_dataset(data)
    # before the (long) data check and sweep: every file this run would write
    existing = [p for p in (paths.weights, paths.card, sweep_path) if p.exists()]
    if existing and not overwrite:
        raise ConfigurationError(f"out: {existing[0]} exists ({stem} already holds a model); pass --force to replace it")
    sim = data_simulator(plant, noise=noise)
    ds = load_dataset(data, plant_fingerprint=sim.fingerprint())
    try:
        result = sweep(
            ds,
            grid=grid,
            residual=prof.residual,
            settings=settings,
            executor=executor,
            address=address,
            max_workers=workers,
            progress=progress,
        )
    except (DimensionError, NotFiniteError, BoundsError) as exc:
        if str(ds.path) in str(exc):
            raise
        raise type(exc)(f"data: the data set {ds.path}: {exc}") from exc
    best = result.selected
    saved = save_network(
        stem,
        best.network(),
        dt=float(sim.dt),
        plant_fingerprint=sim.fingerprint(),
        data_hash=ds.data_hash,
        result=best,
        overwrite=overwrite,
    )
    record = {
        "plant": canonical_plant(plant),
        "plant_fingerprint": sim.fingerprint(),
        "data_noise": bool(sim.effects.sensor_noise),
        "profile": prof.name,
        "data": {"path": str(Path(data)), "rows": ds.rows, "hash": ds.data_hash, "excitation": ds.card.get("excitation")},
        "train_settings": {k: v for k, v in vars(settings).items()},
        "sweep": result.to_dict(),
    }
    text = json_text(record, nonfinite="null", default=str, what=f"the sweep record {sweep_path}")
    atomic_write_text(sweep_path, text, overwrite=overwrite)
    return result, saved.card
