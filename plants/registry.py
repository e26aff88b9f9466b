"""The plants the study knows, by name: one definition for the comparison, the fault suite and the FMU.

``"fine"``
    The fine-scale plant (:class:`~plants.fine_tank.FinePlant`): every physical effect on;
    level-sensor noise and quantisation only with ``noise=True``.
``"torricelli"``
    The fine plant with every effect off and one RK4 substep per sample: the Torricelli
    model (:class:`~plants.quadruple_tank.QuadrupleTank`) to rounding, as a plant on which
    valve and leak faults can act.  It is exact, so ``noise`` does not apply to it.
"""

from __future__ import annotations

from convexmpc.errors import ConfigurationError
from plants.fine_params import FineEffects
from plants.fine_tank import FinePlant

__all__ = ["PLANT_NAMES", "make_plant"]

#: Names :func:`make_plant` accepts.
PLANT_NAMES: tuple[str, ...] = ("fine", "torricelli")


def make_plant(name: str, *, noise: bool = False, dt: float = 5.0) -> FinePlant:
    """Build the plant ``name`` (see the module docstring) with sampling period ``dt`` seconds.

    Raises
    ------
    ConfigurationError
        For a name not in :data:`PLANT_NAMES`.
    """
    if name == "fine":
        return FinePlant(effects=FineEffects.all_on() if noise else FineEffects.noise_free(), dt=dt)
    if name == "torricelli":
        return FinePlant(effects=FineEffects.all_off(), dt=dt, substeps=1)
    raise ConfigurationError(f"plant: expected one of {', '.join(PLANT_NAMES)}, got {name!r}")
