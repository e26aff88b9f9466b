"""Plants behind the :class:`convexmpc.model.Model` protocol.

The Torricelli quadruple tank (:class:`QuadrupleTank`), the fine-scale plant
(:class:`FinePlant` and its batched simulator), fault models, one registry of the plants
the study knows (:func:`make_plant`), and FMU export and FMU plants (:mod:`plants.fmu`).
Importing this package loads no QP solver and no torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from convexmpc._lazy import lazy_exports

if TYPE_CHECKING:
    from plants.faults import Fault, FaultyPlant, Leak, NoiseBurst, PumpFault, SensorDropout, StuckValve
    from plants.fine_params import FineEffects, FineParameters
    from plants.fine_tank import BatchSimulator, FinePlant, simulate_batch
    from plants.fmu.plant import FMUPlant
    from plants.quadruple_tank import NOMINAL_LEVELS, QuadrupleTank, TankParameters
    from plants.registry import PLANT_NAMES, make_plant

_EXPORTS = {
    "Fault": "plants.faults",
    "FaultyPlant": "plants.faults",
    "Leak": "plants.faults",
    "NoiseBurst": "plants.faults",
    "PumpFault": "plants.faults",
    "SensorDropout": "plants.faults",
    "StuckValve": "plants.faults",
    "FineEffects": "plants.fine_params",
    "FineParameters": "plants.fine_params",
    "BatchSimulator": "plants.fine_tank",
    "FinePlant": "plants.fine_tank",
    "simulate_batch": "plants.fine_tank",
    "FMUPlant": "plants.fmu.plant",
    "NOMINAL_LEVELS": "plants.quadruple_tank",
    "QuadrupleTank": "plants.quadruple_tank",
    "PLANT_NAMES": "plants.registry",
    "make_plant": "plants.registry",
    "TankParameters": "plants.quadruple_tank",
}

__all__ = [
    "NOMINAL_LEVELS",
    "PLANT_NAMES",
    "BatchSimulator",
    "FMUPlant",
    "Fault",
    "FaultyPlant",
    "FineEffects",
    "FineParameters",
    "FinePlant",
    "Leak",
    "NoiseBurst",
    "PumpFault",
    "QuadrupleTank",
    "SensorDropout",
    "StuckValve",
    "TankParameters",
    "make_plant",
    "simulate_batch",
]

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
