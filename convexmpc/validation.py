"""Argument checks shared by every public entry point.

Each function returns a clean ``float64`` array (or raises a
:mod:`convexmpc.errors` exception naming the argument, the expected shape and what it got).
They are cheap enough for a controller's ``step`` (a few microseconds for the small
vectors of an MPC).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, NotFiniteError, WeightError

__all__ = [
    "as_matrix",
    "as_trajectory",
    "as_vector",
    "check_in_box",
    "check_positive_int",
    "check_psd",
    "inside",
    "is_finite",
]

FloatArray = NDArray[np.float64]


def _as_float(name: str, value: ArrayLike) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric array, got {type(value).__name__} ({exc})") from exc
    return arr


def _all_finite(arr: FloatArray) -> bool:
    """True proves every entry of ``arr`` finite; False asks for the entry-by-entry check.

    A sum is finite only if every term is (a NaN or an infinity makes it NaN or infinite),
    so a finite sum proves the entries finite; a sum that overflows gives False for finite
    entries, which the exact check then clears.  Small vectors (the states and inputs of a
    step) are summed as Python floats: a few hundred nanoseconds, where a numpy reduction
    costs microseconds.
    """
    if arr.size <= _PYTHON_SUM_SIZE:
        return math.isfinite(sum(arr.tolist() if arr.ndim == 1 else arr.ravel().tolist()))
    return bool(_COUNT(_ISFINITE(arr)) == arr.size)


def is_finite(arr: ArrayLike) -> bool:
    """True if every entry of ``arr`` (an array or nested sequence of numbers) is finite; no floating-point warning.

    For a real float array the fast check of :func:`_all_finite` comes first (a Python sum
    for small arrays), the entry-by-entry one only when the sum is not finite.
    """
    a = arr if isinstance(arr, np.ndarray) else np.asarray(arr)
    if a.dtype.kind == "f" and _all_finite(a):
        return True
    return bool(_COUNT(_ISFINITE(a)) == a.size)


def inside(arr: FloatArray, lower: FloatArray, upper: FloatArray) -> bool:
    """True if ``lower <= arr <= upper`` entry by entry (a NaN is outside); ``arr``'s shape, the bounds broadcast."""
    n = arr.size
    return bool(_COUNT(arr >= lower) == n and _COUNT(arr <= upper) == n)


_COUNT = np.count_nonzero  # of a boolean array: faster than a logical_and reduce or ndarray.all()
_ISFINITE = np.isfinite
#: Up to this many entries :func:`_all_finite` sums Python floats instead of calling numpy.
_PYTHON_SUM_SIZE = 32


def _check_finite(name: str, arr: FloatArray) -> None:
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))
        raise NotFiniteError(f"{name}: expected finite values, got NaN or inf at index {tuple(int(i) for i in bad[0])}")


def as_vector(name: str, value: ArrayLike, size: int, *, finite: bool = True) -> FloatArray:
    """Return ``value`` as a float vector of shape ``(size,)``.

    Raises
    ------
    DimensionError
        If the shape is not ``(size,)``.
    NotFiniteError
        If ``finite`` and an entry is NaN or infinite.
    """
    arr = _as_float(name, value)
    if arr.shape != (size,):
        raise DimensionError(f"{name}: expected shape ({size},), got {arr.shape}")
    if finite and not _all_finite(arr):
        _check_finite(name, arr)
    return arr


def as_matrix(name: str, value: ArrayLike, shape: tuple[int, int], *, finite: bool = True) -> FloatArray:
    """Return ``value`` as a float matrix of the given shape (see :func:`as_vector`)."""
    arr = _as_float(name, value)
    if arr.shape != shape:
        raise DimensionError(f"{name}: expected shape {shape}, got {arr.shape}")
    if finite:
        _check_finite(name, arr)
    return arr


def as_trajectory(name: str, value: ArrayLike, length: int, size: int) -> FloatArray:
    """Return a reference as a ``(length, size)`` array.

    A single vector of shape ``(size,)`` is held constant over the ``length`` points;
    an array of shape ``(length, size)`` is taken as a preview trajectory.
    """
    arr = _as_float(name, value)
    if arr.shape == (size,):
        _check_finite(name, arr)
        out = np.empty((length, size))  # a copy, not np.broadcast_to: ten times faster on these sizes
        out[:] = arr
        return out
    if arr.shape == (length, size):
        _check_finite(name, arr)
        return arr.copy()  # the caller may change its array later: the controller keeps its own
    raise DimensionError(f"{name}: expected shape ({size},) or ({length}, {size}), got {arr.shape}")


def check_in_box(name: str, arr: FloatArray, lower: FloatArray, upper: FloatArray, *, tol: float = 1e-9) -> None:
    """Raise :class:`BoundsError` if ``arr`` leaves ``[lower, upper]`` (elementwise, last axis)."""
    if not ((arr < lower - tol).any() or (arr > upper + tol).any()):
        return
    low = arr < lower - tol
    high = arr > upper + tol
    idx = np.argwhere(low | high)[0]
    i = int(idx[-1])
    val = float(arr[tuple(idx)])
    raise BoundsError(
        f"{name}: entry {tuple(int(j) for j in idx)} = {val:.6g} is outside [{float(lower[i]):.6g}, {float(upper[i]):.6g}]"
    )


def check_psd(name: str, matrix: FloatArray, *, strict: bool = False, tol: float = 1e-10) -> FloatArray:
    """Check that ``matrix`` is symmetric positive semi-definite (definite if ``strict``).

    Returns the symmetrised matrix ``(M + M.T) / 2``.
    """
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise DimensionError(f"{name}: expected a square matrix, got shape {matrix.shape}")
    _check_finite(name, matrix)
    scale = max(1.0, float(np.abs(matrix).max(initial=0.0)))
    if not np.allclose(matrix, matrix.T, atol=1e-9 * scale, rtol=0.0):
        raise WeightError(f"{name}: expected a symmetric matrix, max |M - M.T| = {np.abs(matrix - matrix.T).max():.3g}")
    sym = 0.5 * (matrix + matrix.T)
    eig_min = float(np.linalg.eigvalsh(sym).min()) if sym.size else 0.0
    if strict and eig_min <= tol * scale:
        raise WeightError(f"{name}: expected a positive definite matrix, smallest eigenvalue {eig_min:.3g}")
    if eig_min < -tol * scale:
        raise WeightError(f"{name}: expected a positive semi-definite matrix, smallest eigenvalue {eig_min:.3g}")
    return sym


def check_positive_int(name: str, value: Any, *, minimum: int = 1, expected: str = "") -> int:
    """Return ``value`` (a Python or numpy integer, not a bool) as an ``int >= minimum`` or raise :class:`ConfigurationError`.

    ``expected`` prefixes what the message says is expected (e.g. ``"None (by the QP's size) or "``).
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ConfigurationError(f"{name}: expected {expected}an integer >= {minimum}, got {value!r}")
    return int(value)
