"""Dynamical models behind one protocol (:class:`plants.protocol.Model`)."""

from plants.fine_params import FineEffects, FineParameters
from plants.fine_tank import BatchSimulator, FinePlant, simulate_batch
from plants.linearization import AffineModel, linearize_step, linearize_zoh, zoh
from plants.protocol import ContinuousModel, Model, ModelPlant, Plant, step_and_jacobians
from plants.quadruple_tank import NOMINAL_LEVELS, QuadrupleTank, TankParameters

__all__ = [
    "NOMINAL_LEVELS",
    "AffineModel",
    "BatchSimulator",
    "ContinuousModel",
    "FineEffects",
    "FineParameters",
    "FinePlant",
    "Model",
    "ModelPlant",
    "Plant",
    "QuadrupleTank",
    "TankParameters",
    "linearize_step",
    "linearize_zoh",
    "simulate_batch",
    "step_and_jacobians",
    "zoh",
]
