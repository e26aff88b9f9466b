"""Dynamical models behind one protocol (:class:`plants.protocol.Model`)."""

from plants.linearization import AffineModel, linearize_step, linearize_zoh, zoh
from plants.protocol import ContinuousModel, Model, ModelPlant, Plant, step_and_jacobians
from plants.quadruple_tank import NOMINAL_LEVELS, QuadrupleTank, TankParameters

__all__ = [
    "NOMINAL_LEVELS",
    "AffineModel",
    "ContinuousModel",
    "Model",
    "ModelPlant",
    "Plant",
    "QuadrupleTank",
    "TankParameters",
    "linearize_step",
    "linearize_zoh",
    "step_and_jacobians",
    "zoh",
]
