"""Plants the FMU slave can host, by name (kept outside the slave so it is testable)."""

from __future__ import annotations

from convexmpc.errors import ConfigurationError
from plants.protocol import ModelPlant, Plant
from plants.quadruple_tank import QuadrupleTank

__all__ = ["PLANT_NAMES", "make_plant"]

PLANT_NAMES = ("torricelli", "fine")


def make_plant(name: str, noise: bool, dt: float) -> Plant:
    """Build the plant the FMU simulates: ``"torricelli"`` (exact model) or ``"fine"`` (multi-physics).

    ``noise`` switches the fine plant's level-sensor noise and quantisation on (all its
    physical effects are always on); the Torricelli plant is exact either way.
    """
    if name == "torricelli":
        return ModelPlant(QuadrupleTank(dt=dt))
    if name == "fine":
        from plants.fine_params import FineEffects
        from plants.fine_tank import FinePlant

        return FinePlant(effects=FineEffects.all_on() if noise else FineEffects.noise_free(), dt=dt)
    raise ConfigurationError(f"plant: expected one of {PLANT_NAMES}, got {name!r}")
