"""Checks of QP data before they reach a solver (whose C code would print and keep stale data).

Each function returns None when the data are valid, else a short description of the first
bad entry (for a status string or an error message).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from convexmpc.validation import is_finite

__all__ = ["INVALID_DATA", "bounds_problem", "qp_data_problem", "values_problem"]

FloatArray = NDArray[np.float64]


#: Status of a solve refused because its data are not valid (the solver was not called).
INVALID_DATA = "invalid data"


def values_problem(name: str, values: FloatArray) -> str | None:
    """None if every entry of ``values`` is finite, else which entry is not (no floating-point warning either way)."""
    if is_finite(values):
        return None
    i = int(np.flatnonzero(~np.isfinite(values))[0])
    return f"{name}[{i}] = {float(values[i])!r} is not finite"


def bounds_problem(l: FloatArray, u: FloatArray) -> str | None:
    """None if ``l <= u`` everywhere (a NaN fails the comparison), else the first row where not."""
    ok = l <= u
    if np.count_nonzero(ok) == ok.size:
        return None
    i = int(np.flatnonzero(~ok)[0])
    if np.isnan(l[i]) or np.isnan(u[i]):
        return f"l[{i}] = {float(l[i])!r}, u[{i}] = {float(u[i])!r}: a bound is NaN"
    return f"l[{i}] = {float(l[i])!r} > u[{i}] = {float(u[i])!r} (bounds beyond ±1e30 are clipped to the solver's infinity)"


def qp_data_problem(P_values: FloatArray, q: FloatArray, A_values: FloatArray, l: FloatArray, u: FloatArray) -> str | None:
    """The first problem of a QP ``min 1/2 z'Pz + q'z, l <= Az <= u`` given by its matrix values (None: valid)."""
    for name, values in (("P", P_values), ("q", q), ("A", A_values)):
        problem = values_problem(name, values)
        if problem is not None:
            return problem
    return bounds_problem(l, u)
