"""The Model protocol, its optional capabilities, and linearisations of a model's step."""

from convexmpc.model.check import check_model
from convexmpc.model.linearization import AffineModel, linearize_step, linearize_zoh, linearize_zoh_batch, steady_input, zoh
from convexmpc.model.protocol import ContinuousModel, Model, ModelPlant, Plant, step_and_jacobians
from convexmpc.model.rk4 import RK4Model

__all__ = [
    "AffineModel",
    "ContinuousModel",
    "Model",
    "ModelPlant",
    "Plant",
    "RK4Model",
    "check_model",
    "linearize_step",
    "linearize_zoh",
    "linearize_zoh_batch",
    "steady_input",
    "step_and_jacobians",
    "zoh",
]
