"""Small dense linear algebra through LAPACK directly.

The systems an MPC step solves outside its QP (a Newton step of a steady-state target, a
Kalman gain, a Lyapunov equation) have a handful of unknowns.  For them the argument
handling of :mod:`numpy.linalg` costs several times the factorisation itself; calling
LAPACK's ``dgesv`` through :mod:`scipy.linalg.lapack` gives the same solution (LAPACK's
LU with partial pivoting) without it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dgesv

from convexmpc.errors import DimensionError

__all__ = ["max_abs", "solve"]

FloatArray = NDArray[np.float64]


def solve(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """``x`` with ``a x = b``: ``a`` square ``(n, n)``, ``b`` ``(n,)`` or ``(n, k)``.

    The solution of :func:`numpy.linalg.solve` for a single system, by LAPACK's ``dgesv``.
    Non-finite data give a non-finite solution, as there.

    Raises
    ------
    numpy.linalg.LinAlgError
        If ``a`` is exactly singular (a zero pivot), as :func:`numpy.linalg.solve` does.
    DimensionError
        If ``a`` is not square or ``b`` has another number of rows (the shapes in the message).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or b.ndim not in (1, 2) or b.shape[0] != a.shape[0]:
        raise DimensionError(f"a, b: expected a square (n, n) matrix and (n,) or (n, k) right sides, got {a.shape} and {b.shape}")
    if a.shape[0] == 0:  # no unknowns (LAPACK refuses n = 0)
        return np.zeros(b.shape)
    _, _, x, info = dgesv(a, b)
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    if info < 0:  # pragma: no cover - an argument LAPACK refuses (shapes are checked by the wrapper)
        raise ValueError(f"dgesv: argument {-info} is invalid")
    return np.asarray(x, dtype=np.float64)


def max_abs(a: FloatArray) -> float:
    """``max |a|`` over every entry (0 for an empty array).

    By the ufunc's reduce: ``ndarray.max`` adds a Python wrapper that costs more than the
    reduction on the few numbers of an MPC step.
    """
    return float(_MAX(_ABS(a), axis=None, initial=0.0))


_MAX, _ABS = np.maximum.reduce, np.abs
