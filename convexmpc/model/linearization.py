"""Affine discrete models: Jacobian linearisation and exact zero-order-hold discretisation.

The linear MPCs predict with an affine model ``x_{k+1} = A x_k + B u_k + c``.  Around a
point ``(x0, u0)`` that is not an equilibrium, the constant ``c`` carries the residual
derivative ``f(x0, u0)`` so the prediction from ``x0`` is exact to first order; it is not
dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.model.expm import expm
from convexmpc.model.protocol import ContinuousModel, Model, SteadyInput, as_continuous, derivatives_and_jacobians

__all__ = [
    "AffineModel",
    "choose_discretization",
    "linearize",
    "linearize_step",
    "linearize_zoh",
    "linearize_zoh_batch",
    "steady_input",
    "zoh",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class AffineModel:
    """Discrete affine model ``x_{k+1} = A x_k + B u_k + c`` obtained around ``(x_lin, u_lin)``."""

    A: FloatArray
    B: FloatArray
    c: FloatArray
    x_lin: FloatArray
    u_lin: FloatArray
    dt: float

    def predict(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """Return ``A x + B u + c``."""
        return self.A @ x + self.B @ u + self.c


def zoh(a: FloatArray, b: FloatArray, dt: float, f0: FloatArray | None = None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation of ``dx/dt = a x + b u + f0``.

    Parameters
    ----------
    a, b
        Continuous state and input matrices, shapes ``(nx, nx)`` and ``(nx, nu)``.
    dt
        Sampling period in seconds.
    f0
        Constant drift, shape ``(nx,)`` (zero if omitted).

    Returns
    -------
    Ad, Bd, Ed
        ``Ad = e^{a dt}``, ``Bd = int_0^dt e^{a s} ds b`` and ``Ed = int_0^dt e^{a s} ds f0``,
        all from one matrix exponential of the augmented matrix ``[[a, b, f0], [0, 0, 0]]``.
    """
    nx, nu = b.shape
    m = np.zeros((nx + nu + 1, nx + nu + 1))
    m[:nx, :nx] = a
    m[:nx, nx : nx + nu] = b
    if f0 is not None:
        m[:nx, -1] = f0
    e = expm(m * dt)
    return e[:nx, :nx], e[:nx, nx : nx + nu], e[:nx, -1]


def linearize_zoh(model: ContinuousModel, x0: FloatArray, u0: FloatArray) -> AffineModel:
    """Linearise the continuous dynamics at ``(x0, u0)`` and discretise exactly (ZOH).

    With ``A_c, B_c`` the Jacobians and ``f0 = f(x0, u0)``, the deviation model
    ``d/dt dx = A_c dx + B_c du + f0`` is discretised exactly, which gives
    ``x_{k+1} = Ad x_k + Bd u_k + c`` with ``c = x0 - Ad x0 - Bd u0 + Ed``.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    u0 = np.asarray(u0, dtype=np.float64)
    f0, ac, bc = derivatives_and_jacobians(model, x0, u0)
    ad, bd, ed = zoh(ac, bc, model.dt, f0)
    c = x0 - ad @ x0 - bd @ u0 + ed
    return AffineModel(A=ad, B=bd, c=c, x_lin=x0.copy(), u_lin=u0.copy(), dt=model.dt)


def linearize_step(model: Model, x0: FloatArray, u0: FloatArray) -> AffineModel:
    """First-order Taylor model of the discrete step at ``(x0, u0)``.

    ``x_{k+1} = A x_k + B u_k + c`` with ``A, B = model.jacobians(x0, u0)`` and
    ``c = step(x0, u0) - A x0 - B u0``.  Works for any :class:`~convexmpc.model.protocol.Model`.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    u0 = np.asarray(u0, dtype=np.float64)
    a, b = model.jacobians(x0, u0)
    c = model.step(x0, u0) - a @ x0 - b @ u0
    return AffineModel(A=a, B=b, c=c, x_lin=x0.copy(), u_lin=u0.copy(), dt=model.dt)


def steady_input(model: Model, x: FloatArray, *, iterations: int = 20) -> FloatArray:
    """Input that makes ``x`` as close to an equilibrium as the bounds allow.

    Minimises ``|f(x, u)|`` (continuous models) or ``|step(x, u) - x|`` (discrete ones)
    over ``u`` in the input box by projected Gauss-Newton.  For dynamics affine in ``u``
    (the quadruple tank) one iteration is exact; a model may provide its own
    ``steady_input_lstsq(x)``, which is used when present.
    """
    x = np.asarray(x, dtype=np.float64)
    lo = np.asarray(model.u_min, dtype=np.float64)
    hi = np.asarray(model.u_max, dtype=np.float64)
    if isinstance(model, SteadyInput):
        return np.clip(np.asarray(model.steady_input_lstsq(x), dtype=np.float64), lo, hi)
    u = 0.5 * (lo + hi)
    continuous = as_continuous(model)
    for _ in range(iterations):
        if continuous is not None:
            r = continuous.derivatives(x, u)
            _, jb = continuous.continuous_jacobians(x, u)
        else:
            r = model.step(x, u) - x
            _, jb = model.jacobians(x, u)
        du, *_ = np.linalg.lstsq(jb, -r, rcond=None)
        u_new = np.clip(u + du, lo, hi)
        if np.max(np.abs(u_new - u)) < 1e-12:
            u = u_new
            break
        u = u_new
    return u


def linearize_zoh_batch(model: ContinuousModel, x0: FloatArray, u0: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """ZOH linearisations at many points at once: ``x0`` (K, nx), ``u0`` (K, nu).

    Returns ``A`` (K, nx, nx), ``B`` (K, nx, nu), ``c`` (K, nx) with the same meaning as
    :func:`linearize_zoh` (one stacked matrix exponential).
    """
    x0 = np.asarray(x0, dtype=np.float64)
    u0 = np.asarray(u0, dtype=np.float64)
    f0, ac, bc = derivatives_and_jacobians(model, x0, u0)
    k, nx = x0.shape
    nu = u0.shape[-1]
    m = np.zeros((k, nx + nu + 1, nx + nu + 1))
    m[:, :nx, :nx] = ac
    m[:, :nx, nx : nx + nu] = bc
    m[:, :nx, -1] = f0
    e = expm(m * model.dt)
    ad, bd, ed = e[:, :nx, :nx], e[:, :nx, nx : nx + nu], e[:, :nx, -1]
    c = x0 - np.einsum("kij,kj->ki", ad, x0) - np.einsum("kij,kj->ki", bd, u0) + ed
    return ad, bd, c


def linearize(model: Model, discretization: str, x0: FloatArray, u0: FloatArray) -> AffineModel:
    """The affine model at ``(x0, u0)`` by ``discretization``: :func:`linearize_zoh` (``"zoh"``) or :func:`linearize_step`.

    Raises
    ------
    ConfigurationError
        For ``"zoh"`` on a model without continuous dynamics.
    """
    if discretization == "zoh":
        continuous = as_continuous(model)
        if continuous is None:
            raise ConfigurationError("discretization: 'zoh' needs a model with derivatives() and continuous_jacobians()")
        return linearize_zoh(continuous, x0, u0)
    return linearize_step(model, x0, u0)


def choose_discretization(model: Model, discretization: str | None) -> str:
    """``"zoh"`` or ``"step"``: the requested one, or ZOH when the model has continuous dynamics.

    Raises
    ------
    ConfigurationError
        For another value, or ``"zoh"`` on a model without ``derivatives()`` and
        ``continuous_jacobians()``.
    """
    if discretization not in (None, "zoh", "step"):
        raise ConfigurationError(f"discretization: expected 'zoh', 'step' or None, got {discretization!r}")
    has_ct = as_continuous(model) is not None
    method = discretization or ("zoh" if has_ct else "step")
    if method == "zoh" and not has_ct:
        raise ConfigurationError("discretization: 'zoh' needs a model with derivatives() and continuous_jacobians()")
    return method
