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
    #: the solver of the exact path that gave this answer where OSQP did not finish
    #: (``"daqp"`` or ``"clarabel"``, :func:`convexmpc.qp.refine.solve_exact`), else None
    refined_by: str | None = None

    @property
    def refined(self) -> bool:
        """True if the answer is the exact path's (:attr:`refined_by`), not the first solver's."""
        return self.refined_by is not None

    @property
    def description(self) -> str:
        """Status string, noting a refinement and by which solver."""
        return f"{self.status} (refined by {self.refined_by})" if self.refined_by is not None else self.status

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
