"""Which network NN-MPC predicts with: the one identified on the plant it runs on, when one ships.

Networks ship in ``nn/models/`` (:data:`SHIPPED_NETWORKS`), one per plant they were
identified on.  A network belongs to a plant through its card's plant fingerprint: the
fingerprint of the simulator its data came from (:func:`data_simulator`, with that plant's
data-noise setting).  :func:`choose_network` picks the network of the plant the study runs
on, else the rig's, and says which in :attr:`NetworkChoice.note`; :func:`load_plant_network`
loads a network *as a plant's model* and refuses one whose card names another plant
(:func:`nn.artifact.load_network` compares the fingerprints; the message names the plant the
card belongs to when it is a known one).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from convexmpc.errors import ConfigurationError
from plants.fine_tank import BatchSimulator
from plants.registry import PRESETS, canonical_plant, make_plant, make_simulator

__all__ = [
    "MODELS_DIR",
    "SHIPPED_NETWORKS",
    "NetworkChoice",
    "choose_network",
    "data_simulator",
    "known_plant_of",
    "load_plant_network",
]

#: Folder of the shipped networks.
MODELS_DIR: Path = Path(__file__).resolve().parents[2] / "nn" / "models"

#: Shipped networks: plant they were identified on -> file stem in :data:`MODELS_DIR`.
#: (``fnn_paper_15x3``: the rig's, trained with the *paper's profile*; ``fnn_paperplant_15x3``:
#: the ``paper`` preset's.)
SHIPPED_NETWORKS: Mapping[str, str] = MappingProxyType({"rig": "fnn_paper_15x3", "paper": "fnn_paperplant_15x3"})

#: The plant whose network NN-MPC uses where no network of its own ships.
FALLBACK_PLANT = "rig"


def data_simulator(plant: str = "rig", *, noise: bool | None = None) -> BatchSimulator:
    """The simulator the identification data of ``plant`` come from.

    ``noise`` (level-sensor noise and quantisation in the data): default, the preset's
    ``data_noise`` (the rig: on; the ``paper`` preset: off, as the paper's simulated data;
    ``alpha:A`` plants: off).  The Torricelli plant has no data simulator.
    """
    key = canonical_plant(plant)
    if key == "torricelli":
        raise ConfigurationError("plant: the Torricelli plant is the model itself; no network is identified on it")
    with_noise = (PRESETS[key].data_noise if key in PRESETS else False) if noise is None else bool(noise)
    return make_simulator(key, noise=with_noise)


def known_plant_of(fingerprint: str) -> str | None:
    """The named plant (with its data-noise setting, or the other one) whose data simulator has ``fingerprint``."""
    for name in PRESETS:
        if name == "torricelli":
            continue
        for noise in (PRESETS[name].data_noise, not PRESETS[name].data_noise):
            if data_simulator(name, noise=noise).fingerprint() == fingerprint:
                return name if noise == PRESETS[name].data_noise else f"{name} (noise {'on' if noise else 'off'})"
    return None


@dataclass(frozen=True)
class NetworkChoice:
    """The network NN-MPC uses on a plant.

    Attributes
    ----------
    plant : str
        The plant the study runs on (registry key, or ``fmu:PATH``).
    source : str
        The plant the network was identified on.
    path : Path
        Stem of the network's files.
    """

    plant: str
    source: str
    path: Path

    @property
    def own(self) -> bool:
        """True when the network was identified on the plant it runs on."""
        return self.source == self.plant

    @property
    def note(self) -> str:
        """One line for the output: which network, identified on which plant."""
        where = _shown(self.path)
        if self.own:
            return f"NN-MPC predicts with {where}, identified on the {self.source!r} plant"
        return f"NN-MPC predicts with {where}, identified on the {self.source!r} plant (no network ships for {self.plant!r})"


def _shown(path: Path) -> str:
    try:
        return str(path.relative_to(MODELS_DIR.parents[1]))
    except ValueError:
        return str(path)


def choose_network(plant: str) -> NetworkChoice:
    """The network of ``plant`` if one ships (:data:`SHIPPED_NETWORKS`, its card in :data:`MODELS_DIR`), else the rig's.

    ``fmu:PATH`` is an FMU of the rig (``convexmpc export-fmu``): the rig's network.
    """
    if plant.startswith("fmu:"):
        return NetworkChoice(plant, FALLBACK_PLANT, MODELS_DIR / SHIPPED_NETWORKS[FALLBACK_PLANT])
    key = canonical_plant(plant)
    own = key in SHIPPED_NETWORKS and (MODELS_DIR / f"{SHIPPED_NETWORKS[key]}.json").exists()
    source = key if own else FALLBACK_PLANT
    return NetworkChoice(key, source, MODELS_DIR / SHIPPED_NETWORKS[source])


def load_plant_network(path: str | os.PathLike[str], plant: str, *, noise: bool | None = None) -> Any:
    """The network at ``path`` as the model of ``plant`` (an :class:`nn.NetworkModel`), refused if not identified on it.

    Parameters
    ----------
    path
        Stem (or either file name) of a network saved by ``convexmpc identify``.
    plant
        The plant it must have been identified on (registry key or ``alpha:A``).
    noise
        The data-noise setting it was identified with (default: the plant's; see
        :func:`data_simulator`).

    Raises
    ------
    nn.artifact.ArtifactError
        If the card's plant fingerprint is not ``plant``'s (the message names the plant
        the card belongs to, when it is a known one), or the files are damaged.
    """
    from nn.artifact import ArtifactError, load_weights, read_card
    from nn.model import NetworkModel

    sim = data_simulator(plant, noise=noise)
    expected = sim.fingerprint()
    try:
        network, _ = load_weights(path, plant_fingerprint=expected, dt=float(sim.dt))
    except ArtifactError as exc:
        card = read_card(path)
        if card.plant_fingerprint == expected:
            raise
        other = known_plant_of(card.plant_fingerprint)
        named = f"the {other!r} plant" if other else f"an unknown plant ({card.plant_fingerprint})"
        raise ArtifactError(
            f"plant: the network at {path} was identified on {named}, not on {canonical_plant(plant)!r} "
            f"(fingerprint {expected}); load it as that plant's model, or identify one on this plant "
            "(convexmpc generate-data --plant ..., convexmpc identify --plant ...)"
        ) from exc
    return NetworkModel.like(make_plant(canonical_plant(plant)), network)
