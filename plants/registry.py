"""The plants the study knows, by name: one definition for the comparison, the fault suite and the FMU.

``"rig"`` (alias ``"fine"``)
    The fine-scale plant (:class:`~plants.fine_tank.FinePlant`) as built: every physical
    effect on, mismatch ``alpha = 1`` (:mod:`plants.mismatch`); level-sensor noise and
    quantisation only with ``noise=True``.
``"paper"``
    The fine plant at the mismatch :data:`PAPER_ALPHA`, *calibrated on NLMPC's 2.720 mm*:
    the one ``alpha`` at which NLMPC's ``sse_mm`` on the noise-free plant equals the
    paper's Table 5 figure (found by bisection with the project's own comparison:
    ``convexmpc calibrate``; record in ``docs/results/paper_calibration.json``).  Every other
    figure on it is a prediction.
``"torricelli"``
    The fine plant with every effect off and one RK4 substep per sample: the Torricelli
    model (:class:`~plants.quadruple_tank.QuadrupleTank`) to rounding, as a plant on which
    valve and leak faults can act.  It is exact, so ``noise`` does not apply to it.
``"alpha:A"``
    The fine plant at mismatch ``A`` in [0, 1] (the dial itself; ``alpha:1`` is the rig).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from convexmpc.errors import ConfigurationError
from plants.fine_params import FineEffects, FineParameters
from plants.fine_tank import BatchSimulator, FinePlant
from plants.mismatch import check_alpha, mismatch_effects, mismatch_parameters

__all__ = [
    "PAPER_ALPHA",
    "PLANT_NAMES",
    "PRESETS",
    "PlantPreset",
    "canonical_plant",
    "make_plant",
    "make_simulator",
    "plant_alpha",
    "plant_label",
]

#: Mismatch of the ``paper`` preset: NLMPC's noise-free sse_mm there is the paper's 2.720 mm
#: (``convexmpc calibrate``: bisection on alpha with ``run_comparison(["nlmpc"], "alpha:A")``).
PAPER_ALPHA: float = 0.25683


@dataclass(frozen=True)
class PlantPreset:
    """A named plant of the study.

    Attributes
    ----------
    name : str
        Registry key.
    alpha : float or None
        Mismatch on the dial (:mod:`plants.mismatch`); None for the Torricelli plant.
    label : str
        What every output says about the plant.
    data_noise : bool
        Whether the identification data of this plant's network carry the level-sensor
        noise and quantisation (the rig's network: yes; the paper preset's: no, as the
        paper's simulated data).
    """

    name: str
    alpha: float | None
    label: str
    data_noise: bool


#: The named plants (``fine`` is an alias of ``rig``; ``alpha:A`` keys besides).
PRESETS: Mapping[str, PlantPreset] = MappingProxyType(
    {
        "rig": PlantPreset("rig", 1.0, "rig (fine-scale plant, mismatch alpha = 1)", True),
        "paper": PlantPreset(
            "paper", PAPER_ALPHA, f"paper (fine-scale plant, alpha = {PAPER_ALPHA:g}, calibrated on NLMPC's 2.720 mm)", False
        ),
        "torricelli": PlantPreset("torricelli", None, "torricelli (the Torricelli model as a plant)", False),
    }
)

_ALIASES: Mapping[str, str] = MappingProxyType({"fine": "rig"})

#: Names :func:`make_plant` accepts (and ``alpha:A`` for a mismatch A in [0, 1]).
PLANT_NAMES: tuple[str, ...] = ("paper", "rig", "fine", "torricelli")


def canonical_plant(name: str) -> str:
    """The registry key of ``name``: aliases resolved (``fine`` -> ``rig``), ``alpha:A`` normalised.

    ``alpha:A`` at a preset's mismatch is that preset (``alpha:1`` is ``rig``, ``alpha:`` +
    :data:`PAPER_ALPHA` is ``paper``); another is written ``alpha:`` + ``repr(A)``.

    Raises
    ------
    ConfigurationError
        For a name that is none of :data:`PLANT_NAMES` nor ``alpha:A``.
    """
    if not isinstance(name, str):
        raise ConfigurationError(f"plant: expected a plant name, got {type(name).__name__}")
    if name in _ALIASES:
        return _ALIASES[name]
    if name in PRESETS:
        return name
    if name.startswith("alpha:"):
        try:
            value = float(name[6:])
        except ValueError as exc:
            raise ConfigurationError(f"plant: expected alpha:A with a number A in [0, 1], got {name!r}") from exc
        a = check_alpha(value)
        named = [k for k, p in PRESETS.items() if p.alpha == a]
        return named[0] if named else f"alpha:{a!r}"
    raise ConfigurationError(f"plant: expected one of {', '.join(PLANT_NAMES)} or alpha:A, got {name!r}")


def plant_alpha(name: str) -> float | None:
    """The mismatch ``alpha`` of plant ``name`` (None for the Torricelli plant)."""
    key = canonical_plant(name)
    return PRESETS[key].alpha if key in PRESETS else float(key[6:])


def plant_label(name: str) -> str:
    """What outputs say about plant ``name`` (the paper preset's label says it is calibrated)."""
    key = canonical_plant(name)
    return PRESETS[key].label if key in PRESETS else f"{key} (fine-scale plant on the mismatch dial)"


def _configuration(name: str, noise: bool) -> tuple[FineParameters, FineEffects, int]:
    key = canonical_plant(name)
    if key == "torricelli":
        return FineParameters(), FineEffects.all_off(), 1
    alpha = plant_alpha(key)
    if alpha is None:  # pragma: no cover - only the Torricelli plant has none
        raise ConfigurationError(f"plant: {name!r} has no mismatch alpha")
    effects = FineEffects.all_on() if noise else FineEffects.noise_free()
    return mismatch_parameters(alpha), mismatch_effects(alpha, effects), 4


def make_plant(name: str, *, noise: bool = False, dt: float = 5.0) -> FinePlant:
    """Build the plant ``name`` (see the module docstring) with sampling period ``dt`` seconds.

    Raises
    ------
    ConfigurationError
        For a name that is none of :data:`PLANT_NAMES` nor ``alpha:A``.
    BoundsError
        For ``alpha:A`` with A outside [0, 1].
    """
    params, effects, substeps = _configuration(name, noise)
    return FinePlant(params, effects, dt=dt, substeps=substeps)


def make_simulator(name: str, *, noise: bool = False, dt: float = 5.0) -> BatchSimulator:
    """The batched simulator of plant ``name`` (as :func:`make_plant`): for data sets and steady states."""
    params, effects, substeps = _configuration(name, noise)
    return BatchSimulator(params, effects, dt=dt, substeps=substeps)
