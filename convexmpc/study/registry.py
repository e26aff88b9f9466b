"""The study's registries: the controllers it compares and the plants it runs them on.

One table of controllers (command-line key -> display name and factory) serves
``convexmpc compare`` and ``convexmpc faults``; the plants are those of
:func:`plants.registry.make_plant` (``paper``, ``rig`` alias ``fine``, ``torricelli``,
``alpha:A``), plus ``fmu:PATH`` for an FMU exported by ``convexmpc export-fmu``.
Each controller predicts with :func:`prediction_model`: the Torricelli model, or for NN-MPC
the network identified on the plant it runs on (:mod:`convexmpc.study.networks`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import cast

from convexmpc.control.lmpc import LMPC
from convexmpc.control.ltvmpc import LTVMPC
from convexmpc.control.nlmpc import NLMPC
from convexmpc.control.nnmpc import NNMPC
from convexmpc.errors import ConfigurationError
from convexmpc.estimation.offset_free import OffsetFreeMPC
from convexmpc.model.protocol import Model, Plant
from convexmpc.sim.closed_loop import Controller
from plants.quadruple_tank import QuadrupleTank
from plants.registry import PLANT_NAMES, canonical_plant
from plants.registry import make_plant as make_registered_plant
from plants.registry import plant_label as registered_plant_label

__all__ = [
    "CONTROLLERS",
    "DEFAULT_CONTROLLERS",
    "DEFAULT_PLANT",
    "NETWORK_CONTROLLERS",
    "PLANT_KEYS",
    "ControllerFactory",
    "make_plant",
    "network_note",
    "plant_label",
    "prediction_model",
]

#: ``factory(model, horizon)``: a controller for the Torricelli model ``model``.
ControllerFactory = Callable[[Model, int], Controller]

#: The set-points of the quadruple tank: h1 and h2 (the levels two pumps can set).
SETPOINT_LEVELS: tuple[int, ...] = (0, 1)


def _lmpc(model: Model, horizon: int) -> Controller:
    return LMPC(model, horizon=horizon)


def _ltvmpc(model: Model, horizon: int) -> Controller:
    return LTVMPC(model, horizon=horizon)


def _nlmpc(model: Model, horizon: int) -> Controller:
    return NLMPC(model, horizon=horizon)


def _nnmpc(model: Model, horizon: int) -> Controller:
    return NNMPC(model, horizon=horizon)  # model: the network (prediction_model(key, plant))


def _offset_free(factory: ControllerFactory, target: str = "setpoints") -> ControllerFactory:
    def make(model: Model, horizon: int) -> Controller:
        return OffsetFreeMPC(factory(model, horizon), target=target, controlled=SETPOINT_LEVELS)

    return make


#: Controllers the comparison knows: command-line key -> (display name, factory(prediction model, horizon)).
#: LMPC, LTV-MPC and NLMPC predict with the Torricelli model; NN-MPC with a network
#: (:func:`prediction_model` gives each its model; :data:`NETWORK_CONTROLLERS` are the latter).
CONTROLLERS: Mapping[str, tuple[str, ControllerFactory]] = MappingProxyType(
    {
        "lmpc": ("LMPC", _lmpc),
        "ltv": ("LTV-MPC", _ltvmpc),
        "nlmpc": ("NLMPC", _nlmpc),
        "nnmpc": ("NN-MPC", _nnmpc),
        "lmpc+of": ("LMPC+OF", _offset_free(_lmpc)),
        "ltv+of": ("LTV-MPC+OF", _offset_free(_ltvmpc)),
        "nlmpc+of": ("NLMPC+OF", _offset_free(_nlmpc)),
        "nnmpc+of": ("NN-MPC+OF", _offset_free(_nnmpc)),
        # offset-free with the steady state closest to all four references (two pumps, four levels)
        "lmpc+of4": ("LMPC+OF4", _offset_free(_lmpc, "references")),
        "ltv+of4": ("LTV-MPC+OF4", _offset_free(_ltvmpc, "references")),
        "nlmpc+of4": ("NLMPC+OF4", _offset_free(_nlmpc, "references")),
        "nnmpc+of4": ("NN-MPC+OF4", _offset_free(_nnmpc, "references")),
        # ... closest in the mean absolute error (the paper's metric), not in least squares
        "lmpc+ofl1": ("LMPC+OF-L1", _offset_free(_lmpc, "references-l1")),
        "ltv+ofl1": ("LTV-MPC+OF-L1", _offset_free(_ltvmpc, "references-l1")),
        "nlmpc+ofl1": ("NLMPC+OF-L1", _offset_free(_nlmpc, "references-l1")),
        "nnmpc+ofl1": ("NN-MPC+OF-L1", _offset_free(_nnmpc, "references-l1")),
    }
)

#: What ``convexmpc compare`` runs without ``--controllers``: the paper's four.
DEFAULT_CONTROLLERS: tuple[str, ...] = ("lmpc", "ltv", "nlmpc", "nnmpc")

#: Controllers that predict with a network (the one identified on the plant, see :mod:`convexmpc.study.networks`).
NETWORK_CONTROLLERS: frozenset[str] = frozenset(k for k in CONTROLLERS if k.startswith("nnmpc"))

#: Plant keys of the study (``alpha:A`` and ``fmu:PATH`` besides).
PLANT_KEYS: tuple[str, ...] = PLANT_NAMES

#: The plant ``convexmpc compare`` runs on by default (see the README: the preset calibrated on NLMPC's 2.720 mm).
DEFAULT_PLANT = "paper"


def prediction_model(key: str | None = None, plant: str = DEFAULT_PLANT, *, network: str | None = None) -> Model:
    """The model controller ``key`` predicts with on ``plant``.

    Without ``key``, or for a model-based controller: the Torricelli model (paper Table 1).
    For NN-MPC (:data:`NETWORK_CONTROLLERS`): the network at ``network`` (a stem, loaded as
    ``plant``'s model: refused if identified on another plant), by default the one
    :func:`~convexmpc.study.networks.choose_network` picks (``plant``'s own when one ships,
    else the rig's).
    """
    if key is None or key not in NETWORK_CONTROLLERS:
        return QuadrupleTank()
    from convexmpc.study.networks import choose_network, load_plant_network

    if network is not None:
        return cast(Model, load_plant_network(network, plant))
    choice = choose_network(plant)
    return cast(Model, load_plant_network(choice.path, choice.source))


def network_note(controllers: Sequence[str], plant: str, *, network: str | None = None) -> str | None:
    """What the output says about NN-MPC's network on ``plant`` (None when no controller uses one)."""
    if not any(k in NETWORK_CONTROLLERS for k in controllers):
        return None
    if network is not None:
        return f"NN-MPC predicts with {network} (given), loaded as the {canonical_plant(plant)!r} plant's model"
    from convexmpc.study.networks import choose_network

    return choose_network(plant).note


def plant_label(key: str) -> str:
    """What outputs say about plant ``key`` (``fmu:PATH``: an FMU of the rig)."""
    if key.startswith("fmu:"):
        return f"{key} (an FMU of the rig)"
    return registered_plant_label(key)


def make_plant(key: str, *, noise: bool = False) -> Plant:
    """The simulated plant: a key of :data:`PLANT_KEYS`, ``alpha:A``, or ``"fmu:PATH"`` (an FMU of the rig).

    ``noise`` switches the fine plant's level-sensor noise and quantisation on (off by
    default, like the paper's simulated plant); the Torricelli plant is exact.
    """
    if key.startswith("fmu:"):
        from plants.fmu.plant import FMUPlant

        return FMUPlant(key[4:], parameters={"plant": "fine", "noise": noise})
    try:
        canonical_plant(key)
    except ConfigurationError as exc:
        raise ConfigurationError(f"plant: unknown {key!r}; expected one of {sorted(PLANT_KEYS)}, alpha:A or fmu:PATH") from exc
    return make_registered_plant(key, noise=noise)
