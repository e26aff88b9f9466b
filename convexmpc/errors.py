"""Exception hierarchy of convexmpc.

Every error the toolkit raises on bad input derives from :class:`ConvexMPCError`, so a
caller can catch the whole family with one ``except``.  The concrete classes also derive
from the matching built-in (``ValueError``, ``RuntimeError``) so generic handlers keep
working.  Messages name the offending argument and say what was expected.
"""

from __future__ import annotations

__all__ = [
    "BoundsError",
    "ConfigurationError",
    "ConvexMPCError",
    "DimensionError",
    "NotFiniteError",
    "SolverError",
    "WeightError",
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
