"""The optimal control problem, described once and checked in one place.

An :class:`MPCProblem` holds everything that fixes the *structure* of the QP: dimensions,
horizon, weights and bounds.  The numbers that change from step to step (measured state,
references, linearisations, terminal weight) are not part of it; they are written into
the QP by the controllers.  All shape and definiteness checks of the weights and bounds
happen here, with messages that give the shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, DimensionError
from convexmpc.validation import check_positive_int, check_psd

__all__ = ["MPCProblem"]

FloatArray = NDArray[np.float64]


def _bound(name: str, value: ArrayLike, size: int) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric vector of shape ({size},), got {value!r}") from exc
    if arr.shape == ():
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise DimensionError(f"{name}: expected shape ({size},), got {arr.shape}")
    if np.isnan(arr).any():
        raise BoundsError(f"{name}: expected numbers or +-inf, got NaN")
    out = arr.copy()
    out.flags.writeable = False
    return out


def _weight(name: str, value: ArrayLike, size: int, *, strict: bool) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric ({size}, {size}) matrix or ({size},) diagonal, got {value!r}") from exc
    if arr.ndim == 1 and arr.shape == (size,):
        arr = np.diag(arr)
    if arr.shape != (size, size):
        raise DimensionError(f"{name}: expected shape ({size}, {size}) (or a diagonal of shape ({size},)), got {arr.shape}")
    out = check_psd(name, arr, strict=strict)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class MPCProblem:
    r"""Structure of the tracking MPC problem (paper eqs. 2-8).

    .. math::

        \min_{x, u}\; (x_N - x^r_N)^T P (x_N - x^r_N)
            + \sum_{k=0}^{N-1} (x_k - x^r_k)^T Q (x_k - x^r_k) + (u_k - u^r_k)^T R (u_k - u^r_k)

        \text{s.t.}\; x_{k+1} = A_k x_k + B_k u_k + c_k,\; x_0 = x_m,\;
            x_{\min} \le x_k \le x_{\max}\ (k \ge 1),\; u_{\min} \le u_k \le u_{\max}

    The initial state is not constrained by the state bounds (it is measured, not chosen).

    Parameters
    ----------
    nx, nu
        Numbers of states and inputs.
    horizon
        Prediction horizon ``N >= 1``.
    Q, R
        Stage weights, symmetric positive semi-definite (R positive definite);
        a vector is taken as a diagonal.
    x_min, x_max, u_min, u_max
        Box bounds (``±inf`` allowed for the states).
    """

    nx: int
    nu: int
    horizon: int
    Q: FloatArray
    R: FloatArray
    x_min: FloatArray
    x_max: FloatArray
    u_min: FloatArray
    u_max: FloatArray

    def __post_init__(self) -> None:
        nx = check_positive_int("nx", self.nx)
        nu = check_positive_int("nu", self.nu)
        check_positive_int("horizon", self.horizon)
        object.__setattr__(self, "Q", _weight("Q", self.Q, nx, strict=False))
        object.__setattr__(self, "R", _weight("R", self.R, nu, strict=True))
        for name, size in (("x_min", nx), ("x_max", nx), ("u_min", nu), ("u_max", nu)):
            object.__setattr__(self, name, _bound(name, getattr(self, name), size))
        if (self.x_min > self.x_max).any():
            raise BoundsError(f"x_min/x_max: expected x_min <= x_max, got {self.x_min} and {self.x_max}")
        if (self.u_min > self.u_max).any():
            raise BoundsError(f"u_min/u_max: expected u_min <= u_max, got {self.u_min} and {self.u_max}")
        if not (np.isfinite(self.u_min).all() and np.isfinite(self.u_max).all()):
            raise BoundsError("u_min/u_max: expected finite input bounds (a controller must return a bounded input)")

    def check_terminal(self, P: ArrayLike) -> FloatArray:
        """Validate a terminal weight: shape ``(nx, nx)``, symmetric PSD; returns it symmetrised."""
        return _weight("P", P, self.nx, strict=False)
