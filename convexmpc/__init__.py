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
from convexmpc.lmpc import LMPC
from convexmpc.osqp_backend import OSQPSettings
from convexmpc.problem import MPCProblem
from convexmpc.solution import Solution, SolveStatus

__all__ = [
    "BoundsError",
    "ConfigurationError",
    "ConvexMPCError",
    "DimensionError",
    "LMPC",
    "MPCProblem",
    "NotFiniteError",
    "OSQPSettings",
    "Solution",
    "SolveStatus",
    "SolverError",
    "WeightError",
]

__version__ = "0.1.0"
