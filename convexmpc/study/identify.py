"""The identification workflow (paper sections 4.4 and 5.1): profiles, data, sweep, the shipped model.

``quick`` (default) finishes in minutes on two cores; ``paper`` uses the paper's lengths
(30 + 450 days of excitation, 100 epochs for each of the 9 networks).  The network that
ships with the package (:func:`shipped_model_path`) was produced by
``convexmpc identify`` with the settings recorded in its card.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

from convexmpc.errors import ConfigurationError
from convexmpc.io import atomic_write_text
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
    """
    from nn.dataset import generate_dataset

    prof = _profile(profile)
    exc = prof.excitation
    if prbs_days is not None:
        exc = replace(exc, prbs_days=prbs_days)
    if constant_days is not None:
        exc = replace(exc, constant_days=constant_days)
    sim = data_simulator(plant, noise=noise)
    return generate_dataset(sim, out, exc, runs=runs or prof.runs, seed=seed, overwrite=overwrite, progress=progress)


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
    """
    from nn.architecture_sweep import sweep
    from nn.artifact import artifact_paths, save_network
    from nn.dataset import load_dataset

    prof = _profile(profile)
    stem = Path(out)
    paths = artifact_paths(stem)
    sweep_path = paths.card.with_name(paths.card.stem + ".sweep.json")
    # before the (long) data check and sweep: every file this run would write
    existing = [p for p in (paths.weights, paths.card, sweep_path) if p.exists()]
    if existing and not overwrite:
        raise ConfigurationError(f"out: {existing[0]} exists ({stem} already holds a model); pass --force to replace it")
    sim = data_simulator(plant, noise=noise)
    ds = load_dataset(data, plant_fingerprint=sim.fingerprint())
    settings = replace(prof.train, seed=seed, epochs=epochs or prof.train.epochs)
    if lr_schedule is not None:
        settings = replace(settings, lr_schedule=lr_schedule)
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
        "sweep": json.loads(result.to_json()),
    }
    atomic_write_text(sweep_path, json.dumps(record, indent=2, default=str) + "\n", overwrite=overwrite)
    return result, saved.card
