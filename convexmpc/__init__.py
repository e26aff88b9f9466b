"""convexmpc: model predictive control posed as quadratic programs.

The package is built in layers, each importing only the layers below it:

- :mod:`convexmpc.errors`, :mod:`convexmpc.io`, :mod:`convexmpc.validation`: the leaves;
- :mod:`convexmpc.model`: the Model protocol, its optional capabilities, linearisations;
- :mod:`convexmpc.qp`: the QP result, the sparse MPC layout, the OSQP backend, refinement;
- :mod:`convexmpc.control`: the problem description and the controllers (LMPC, LTVMPC,
  the SQP algorithm, NLMPC, NNMPC);
- :mod:`convexmpc.estimation`: Kalman filters, disturbance models, steady-state targets,
  :class:`OffsetFreeMPC`;
- :mod:`convexmpc.sim`: closed-loop simulation, schedules, metrics;
- :mod:`convexmpc.study`: the quadruple-tank study and the ``convexmpc`` command line.

The names below are importable from the top level; each is loaded on first use, so
``import convexmpc`` loads no QP solver.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from convexmpc._lazy import lazy_exports
from convexmpc.errors import (
    BoundsError,
    ConditioningWarning,
    ConfigurationError,
    ConvergenceWarning,
    ConvexMPCError,
    DimensionError,
    MissingDependencyError,
    NotFiniteError,
    SolverError,
    WeightError,
)

if TYPE_CHECKING:
    from convexmpc.control.constraints import LinearConstraint, VariableScaling
    from convexmpc.control.lmpc import LMPC
    from convexmpc.control.ltvmpc import LTVMPC
    from convexmpc.control.nlmpc import NLMPC, SQPController
    from convexmpc.control.nnmpc import NNMPC
    from convexmpc.control.persistence import load_controller
    from convexmpc.control.problem import MPCProblem, SoftConstraints
    from convexmpc.control.solution import Solution, SolveStatus
    from convexmpc.control.sparse_qp import Multipliers
    from convexmpc.control.sqp import SQPSettings
    from convexmpc.estimation.kalman import DisturbanceEKF, EstimatorSettings
    from convexmpc.estimation.offset_free import OffsetFreeMPC
    from convexmpc.qp.osqp_backend import OSQPSettings
    from convexmpc.sim.closed_loop import Trajectory, simulate
    from convexmpc.sim.references import ReferenceTrajectory
    from convexmpc.sim.schedule import Schedule, Segment

_EXPORTS = {
    "LinearConstraint": "convexmpc.control.constraints",
    "VariableScaling": "convexmpc.control.constraints",
    "load_controller": "convexmpc.control.persistence",
    "ReferenceTrajectory": "convexmpc.sim.references",
    "LMPC": "convexmpc.control.lmpc",
    "LTVMPC": "convexmpc.control.ltvmpc",
    "NLMPC": "convexmpc.control.nlmpc",
    "SQPController": "convexmpc.control.nlmpc",
    "NNMPC": "convexmpc.control.nnmpc",
    "MPCProblem": "convexmpc.control.problem",
    "SoftConstraints": "convexmpc.control.problem",
    "Solution": "convexmpc.control.solution",
    "SolveStatus": "convexmpc.control.solution",
    "Multipliers": "convexmpc.control.sparse_qp",
    "SQPSettings": "convexmpc.control.sqp",
    "DisturbanceEKF": "convexmpc.estimation.kalman",
    "EstimatorSettings": "convexmpc.estimation.kalman",
    "OffsetFreeMPC": "convexmpc.estimation.offset_free",
    "OSQPSettings": "convexmpc.qp.osqp_backend",
    "Trajectory": "convexmpc.sim.closed_loop",
    "simulate": "convexmpc.sim.closed_loop",
    "Schedule": "convexmpc.sim.schedule",
    "Segment": "convexmpc.sim.schedule",
}

__all__ = [
    "LMPC",
    "LTVMPC",
    "NLMPC",
    "NNMPC",
    "BoundsError",
    "ConditioningWarning",
    "ConfigurationError",
    "ConvergenceWarning",
    "ConvexMPCError",
    "DimensionError",
    "DisturbanceEKF",
    "EstimatorSettings",
    "LinearConstraint",
    "MPCProblem",
    "MissingDependencyError",
    "Multipliers",
    "NotFiniteError",
    "OSQPSettings",
    "OffsetFreeMPC",
    "ReferenceTrajectory",
    "SQPController",
    "SQPSettings",
    "Schedule",
    "Segment",
    "SoftConstraints",
    "Solution",
    "SolveStatus",
    "SolverError",
    "Trajectory",
    "VariableScaling",
    "WeightError",
    "load_controller",
    "simulate",
]

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)

__version__ = "0.1.0"
