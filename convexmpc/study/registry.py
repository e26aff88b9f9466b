"""The study's registries: the controllers it compares and the plants it runs them on.

One table of controllers (command-line key -> display name and factory) serves
``convexmpc compare`` and ``convexmpc faults``; the plants are those of
:func:`plants.registry.make_plant`, plus ``fmu:PATH`` for an FMU exported by
``convexmpc export-fmu``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType

from convexmpc.control.lmpc import LMPC
from convexmpc.control.ltvmpc import LTVMPC
from convexmpc.control.nlmpc import NLMPC
from convexmpc.control.nnmpc import NNMPC
from convexmpc.errors import ConfigurationError
from convexmpc.estimation.offset_free import OffsetFreeMPC
from convexmpc.model.protocol import Model, Plant
from convexmpc.sim.closed_loop import Controller
from plants.quadruple_tank import QuadrupleTank
from plants.registry import PLANT_NAMES
from plants.registry import make_plant as make_registered_plant

__all__ = ["CONTROLLERS", "DEFAULT_CONTROLLERS", "PLANT_KEYS", "ControllerFactory", "make_plant", "prediction_model"]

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
    from convexmpc.study.identify import load_shipped_model

    return NNMPC(load_shipped_model(), horizon=horizon)


def _offset_free(factory: ControllerFactory, target: str = "setpoints") -> ControllerFactory:
    def make(model: Model, horizon: int) -> Controller:
        return OffsetFreeMPC(factory(model, horizon), target=target, controlled=SETPOINT_LEVELS)

    return make


#: Controllers the comparison knows: command-line key -> (display name, factory(Torricelli model, horizon)).
#: LMPC, LTV-MPC and NLMPC predict with the Torricelli model; NN-MPC with the shipped network.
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

#: Plant keys of the study (``fmu:PATH`` besides).
PLANT_KEYS: tuple[str, ...] = PLANT_NAMES


def prediction_model() -> Model:
    """The Torricelli model the model-based controllers predict with (paper Table 1)."""
    return QuadrupleTank()


def make_plant(key: str, *, noise: bool = False) -> Plant:
    """The simulated plant: a key of :data:`PLANT_KEYS`, or ``"fmu:PATH"`` (an FMU of the fine plant).

    ``noise`` switches the fine plant's level-sensor noise and quantisation on (off by
    default, like the paper's simulated plant); the Torricelli plant is exact.
    """
    if key.startswith("fmu:"):
        from plants.fmu.plant import FMUPlant

        return FMUPlant(key[4:], parameters={"plant": "fine", "noise": noise})
    if key not in PLANT_KEYS:
        raise ConfigurationError(f"plant: unknown {key!r}; expected one of {sorted(PLANT_KEYS)} or fmu:PATH")
    return make_registered_plant(key, noise=noise)
