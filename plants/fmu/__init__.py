"""FMI 2.0 co-simulation: export the quadruple tank as an FMU, drive any FMU as a plant."""

from __future__ import annotations

from typing import TYPE_CHECKING

from convexmpc._lazy import lazy_exports

if TYPE_CHECKING:
    from plants.fmu.export import export_fmu
    from plants.fmu.plant import FMUPlant

_EXPORTS = {"FMUPlant": "plants.fmu.plant", "export_fmu": "plants.fmu.export"}

__all__ = ["FMUPlant", "export_fmu"]

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
