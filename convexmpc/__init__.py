"""convexmpc: model predictive control on sparse QPs solved by OSQP.

The controllers share ``step(x, x_ref, u_ref) -> Solution`` and ``reset()``.
The CVXPY formulation (the readable reference and test oracle) lives in
:mod:`convexmpc.cvxpy_formulation` and is not imported here, so importing the toolkit
stays fast.
"""

from convexmpc.errors import (
    BoundsError,
    ConfigurationError,
    ConvexMPCError,
    DimensionError,
    NotFiniteError,
    SolverError,
    WeightError,
)
from convexmpc.estimation import DisturbanceEKF, EstimatorSettings
from convexmpc.lmpc import LMPC
from convexmpc.ltvmpc import LTVMPC
from convexmpc.nnmpc import NNMPC
from convexmpc.offset_free import OffsetFreeMPC
from convexmpc.osqp_backend import OSQPSettings
from convexmpc.problem import MPCProblem
from convexmpc.schedule import Schedule, Segment
from convexmpc.simulation import Trajectory, simulate
from convexmpc.solution import Solution, SolveStatus
from convexmpc.sqp import Multipliers, SQPSettings
from convexmpc.sqp_controller import NLMPC, SQPController

__all__ = [
    "LMPC",
    "LTVMPC",
    "NLMPC",
    "NNMPC",
    "BoundsError",
    "ConfigurationError",
    "ConvexMPCError",
    "DimensionError",
    "DisturbanceEKF",
    "EstimatorSettings",
    "MPCProblem",
    "Multipliers",
    "NotFiniteError",
    "OSQPSettings",
    "OffsetFreeMPC",
    "SQPController",
    "SQPSettings",
    "Schedule",
    "Segment",
    "Solution",
    "SolveStatus",
    "SolverError",
    "Trajectory",
    "WeightError",
    "simulate",
]

__version__ = "0.1.0"
