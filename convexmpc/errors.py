"""Exception hierarchy of convexmpc.

Every error the toolkit raises on bad input derives from :class:`ConvexMPCError`, so a
caller can catch the whole family with one ``except``.  The concrete classes also derive
from the matching built-in (``ValueError``, ``RuntimeError``) so generic handlers keep
working.  Messages name the offending argument and say what was expected.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

__all__ = [
    "EXTRAS",
    "BoundsError",
    "ConditioningWarning",
    "ConfigurationError",
    "ConvergenceWarning",
    "ConvexMPCError",
    "DimensionError",
    "MissingDependencyError",
    "NotFiniteError",
    "SolverError",
    "WeightError",
    "missing_extra",
    "warn_caller",
]


class ConvexMPCError(Exception):
    """Base class of every exception raised by convexmpc, plants and nn."""


class DimensionError(ConvexMPCError, ValueError):
    """An array argument has the wrong shape."""


class NotFiniteError(ConvexMPCError, ValueError):
    """An array argument contains NaN or infinity."""


class BoundsError(ConvexMPCError, ValueError):
    """A value lies outside the range the model or controller accepts."""


class WeightError(ConvexMPCError, ValueError):
    """A weight matrix is not symmetric positive (semi-)definite."""


class ConfigurationError(ConvexMPCError, ValueError):
    """A setting (horizon, option name, tolerance, ...) is not valid."""


class SolverError(ConvexMPCError, RuntimeError):
    """A solver could not be set up or failed in a way the caller must handle."""


class ConditioningWarning(UserWarning):
    """A QP is too ill-conditioned for its solver to be trusted.

    Issued the first time a controller's condensed QP (``backend="daqp"``) is set up or
    rebuilt (new dynamics, weights or bounds) with a condensed Hessian whose condition number
    (of its input block) exceeds :data:`convexmpc.control.condensed_qp.MAX_CONDITION`: DAQP's
    plans may then be far from the optimum although it reports them solved, and the
    controller reports them ``SOLVED_INACCURATE`` while the condition lasts.  The sparse form
    (``backend="osqp"``) does not condense and is not affected; ``backend="auto"`` takes it
    for such a QP.
    """


class ConvergenceWarning(UserWarning):
    """An iterative method (the SQP of NLMPC and NN-MPC) stopped before it converged.

    The step still returns a plan within the bounds (the best iterate), and its status says
    ``MAX_ITER``; the warning is issued once per controller and run, and can be filtered with
    :mod:`warnings` (``warnings.simplefilter("ignore", ConvergenceWarning)``).
    """


class MissingDependencyError(ConvexMPCError, ImportError):
    """An optional dependency (an extra of the package) is not installed; the message names the ``pip install``."""


#: The extras of the distribution and what each brings.
EXTRAS = {
    "nn": "torch, safetensors and numba (neural-network models, NN-MPC with the shipped network, compiled network evaluation)",
    "plot": "matplotlib (figures)",
    "fmi": "fmpy and pythonfmu (FMU export and FMU plants)",
    "cvxpy": "CVXPY (the reference formulation)",
    "dask": "dask and distributed (sweeps on a cluster)",
}


def missing_extra(package: str, extra: str, purpose: str) -> MissingDependencyError:
    """Build the error for a missing ``package`` of the extra ``extra`` (raise it ``from`` the ImportError)."""
    return MissingDependencyError(
        f"{purpose} needs {package}, which is not installed: pip install 'convexmpc[{extra}]' "
        f"(the '{extra}' extra: {EXTRAS[extra]})"
    )


_PACKAGE = str(Path(__file__).resolve().parent) + os.sep  # the separator: not a sibling such as convexmpc_extra/


def warn_caller(warning: Warning) -> None:
    """Issue ``warning`` attributed to the first frame outside the convexmpc package (the user's call)."""
    level = 2  # the caller of this function
    frame = sys._getframe(1)
    while frame.f_back is not None and str(Path(frame.f_code.co_filename).resolve()).startswith(_PACKAGE):
        frame = frame.f_back
        level += 1
    warnings.warn(warning, stacklevel=level)
