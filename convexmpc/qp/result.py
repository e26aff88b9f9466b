"""The result of one QP solve, whichever backend produced it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from convexmpc.validation import is_finite

__all__ = ["QPResult"]

FloatArray = NDArray[np.float64]

_SOLVED = {"solved"}
_ACCEPTABLE = {"solved", "solved inaccurate"}


@dataclass(frozen=True, eq=False)
class QPResult:
    """One QP solve: primal ``x``, dual ``y``, status string, iterations, solve time (s)."""

    x: FloatArray
    y: FloatArray
    status: str
    iterations: int
    solve_time: float
    objective: float
    polished: bool = False
    refined: bool = False

    @property
    def description(self) -> str:
        """Status string, noting a Clarabel refinement."""
        return f"{self.status} (refined by clarabel)" if self.refined else self.status

    @property
    def exact(self) -> bool:
        """Solved and polished (an active-set-exact solution)."""
        return self.status in _SOLVED and self.polished

    @property
    def acceptable(self) -> bool:
        """Solved, or solved to reduced accuracy (finite solution available)."""
        return self.status in _ACCEPTABLE and is_finite(self.x)

    @property
    def solved(self) -> bool:
        """Solved to the requested tolerances."""
        return self.status in _SOLVED
