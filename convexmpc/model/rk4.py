r"""A discrete model from continuous dynamics: Runge-Kutta 4 with the Jacobians of its map.

:class:`RK4Model` turns ``dx/dt = f(x, u)`` (with ``df/dx``, ``df/du``) into a
:class:`~convexmpc.model.protocol.Model`: ``step`` integrates over ``dt`` with ``substeps``
classical Runge-Kutta steps under the constant input, and ``jacobians`` are the exact
derivatives of that map (the chain rule through the four stages), so an SQP on it
converges to the optimum of the discretised problem.  It is also a
:class:`~convexmpc.model.protocol.ContinuousModel` (LMPC and LTV-MPC can discretise it
exactly by a zero-order hold).  With the Hessian of ``f`` (``f_hessians``) its
``weighted_hessians`` are exact too; without, they come from central differences of
``df/dx``, ``df/du`` at the Runge-Kutta stage points
(:func:`~convexmpc.model.second_order.rk4_weighted_hessians`).  Everything is batched
over leading axes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, ConfigurationError
from convexmpc.model.second_order import Hessians, WeightedHessians, rk4_weighted_hessians
from convexmpc.validation import check_positive_int

__all__ = ["RK4Model"]

FloatArray = NDArray[np.float64]

#: ``f(x, u) -> dx/dt`` (batched: ``x`` ``(..., nx)``, ``u`` ``(..., nu)``)
RHS = Callable[[FloatArray, FloatArray], FloatArray]
#: ``(df/dx, df/du)`` at ``(x, u)``: ``(..., nx, nx)``, ``(..., nx, nu)``
RHSJacobians = Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]


class RK4Model:
    """``x_{k+1} = RK4(f, x_k, u_k, dt)`` with exact Jacobians of the map.

    Parameters
    ----------
    f
        The right-hand side ``dx/dt = f(x, u)``, batched over leading axes.
    jacobians
        ``(df/dx, df/du)``, batched likewise.
    nx, nu
        Numbers of states and inputs.
    dt
        Sampling period (the model's time unit).
    x_min, x_max, u_min, u_max
        Bounds (``±inf`` allowed for the states; the inputs must be finite).
    substeps
        Runge-Kutta steps per ``dt``.
    nominal_state
        An operating point (where controllers set their QP up), optional.
    f_hessians
        ``f_hessians(x, u, w) -> (H_xx, H_xu, H_uu)``, the Hessian of ``w^T f(x, u)``
        (batched), for the exact-Hessian SQP; optional.
    """

    def __init__(
        self,
        f: RHS,
        jacobians: RHSJacobians,
        nx: int,
        nu: int,
        dt: float,
        x_min: ArrayLike,
        x_max: ArrayLike,
        u_min: ArrayLike,
        u_max: ArrayLike,
        *,
        substeps: int = 1,
        nominal_state: ArrayLike | None = None,
        f_hessians: WeightedHessians | None = None,
    ) -> None:
        self.nx = check_positive_int("nx", nx)
        self.nu = check_positive_int("nu", nu)
        self.substeps = check_positive_int("substeps", substeps)
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt: expected a finite positive sampling period, got {dt!r}")
        self.dt = float(dt)
        self._f, self._jac = f, jacobians
        if f_hessians is not None and not callable(f_hessians):
            raise ConfigurationError(f"f_hessians: expected a callable (x, u, w) -> (H_xx, H_xu, H_uu), got {f_hessians!r}")
        self._hess = f_hessians
        self.x_min = _vec("x_min", x_min, self.nx)
        self.x_max = _vec("x_max", x_max, self.nx)
        self.u_min = _vec("u_min", u_min, self.nu)
        self.u_max = _vec("u_max", u_max, self.nu)
        if not (np.isfinite(self.u_min).all() and np.isfinite(self.u_max).all()):
            raise BoundsError("u_min/u_max: expected finite input bounds")
        if nominal_state is not None:
            self.nominal_state = _vec("nominal_state", nominal_state, self.nx)

    # ---- continuous dynamics ---------------------------------------------------------
    def derivatives(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """``f(x, u)``."""
        return np.asarray(self._f(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)), dtype=np.float64)

    def continuous_jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(df/dx, df/du)``."""
        a, b = self._jac(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64))
        return np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)

    # ---- the discrete step ------------------------------------------------------------
    def step(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """The state after ``dt`` under the constant input ``u``."""
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            k1 = self._f(x, u)
            k2 = self._f(x + 0.5 * h * k1, u)
            k3 = self._f(x + 0.5 * h * k2, u)
            k4 = self._f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def step_and_jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(step(x, u), d step/dx, d step/du)`` by the chain rule through the Runge-Kutta stages."""
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        lead = x.shape[:-1]
        nx, nu = self.nx, self.nu
        h = self.dt / self.substeps
        Ax = np.broadcast_to(np.eye(nx), (*lead, nx, nx)).copy()  # d x / d x0
        Bx = np.zeros((*lead, nx, nu))  # d x / d u
        eye = np.eye(nx)
        for _ in range(self.substeps):
            k1 = self._f(x, u)
            a1, b1 = self._jac(x, u)
            x2 = x + 0.5 * h * k1
            k2 = self._f(x2, u)
            a2, b2 = self._jac(x2, u)
            x3 = x + 0.5 * h * k2
            k3 = self._f(x3, u)
            a3, b3 = self._jac(x3, u)
            x4 = x + h * k3
            k4 = self._f(x4, u)
            a4, b4 = self._jac(x4, u)
            # stage sensitivities to the substep's start state (dk/dx) and to u (dk/du)
            dk1x, dk1u = a1, b1
            dk2x = a2 @ (eye + 0.5 * h * dk1x)
            dk2u = b2 + 0.5 * h * a2 @ dk1u
            dk3x = a3 @ (eye + 0.5 * h * dk2x)
            dk3u = b3 + 0.5 * h * a3 @ dk2u
            dk4x = a4 @ (eye + h * dk3x)
            dk4u = b4 + h * a4 @ dk3u
            Mx = eye + (h / 6.0) * (dk1x + 2.0 * dk2x + 2.0 * dk3x + dk4x)
            Mu = (h / 6.0) * (dk1u + 2.0 * dk2u + 2.0 * dk3u + dk4u)
            Ax = Mx @ Ax
            Bx = Mx @ Bx + Mu
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x, Ax, Bx

    def jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(d step/dx, d step/du)``."""
        _, a, b = self.step_and_jacobians(x, u)
        return a, b

    def weighted_hessians(self, x: FloatArray, u: FloatArray, w: FloatArray) -> Hessians:
        """``(H_xx, H_xu, H_uu)`` of ``w^T step(x, u)`` (exact with ``f_hessians``, see the module docstring)."""
        return rk4_weighted_hessians(self._f, self._jac, self._hess, x, u, w, self.dt, self.substeps)


def _vec(name: str, value: ArrayLike, size: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,) or np.isnan(arr).any():
        raise BoundsError(f"{name}: expected shape ({size},) without NaN, got {arr!r}")
    out = arr.copy()
    out.flags.writeable = False
    return out
