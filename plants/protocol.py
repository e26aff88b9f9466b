"""The model protocol every plant and prediction model satisfies.

A *model* is a discrete-time system ``x_{k+1} = step(x_k, u_k)`` over a sampling
period ``dt`` with box bounds on states and inputs, and the Jacobians of that step.
Controllers only ever use this protocol, so a user's own model drops in.

``step`` and ``jacobians`` accept batches: ``x`` of shape ``(..., nx)`` and ``u`` of
shape ``(..., nu)`` give ``x_next`` of shape ``(..., nx)`` and Jacobians of shapes
``(..., nx, nx)`` and ``(..., nx, nu)``.  The SQP core linearises a whole horizon in one
call this way.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["Model", "ContinuousModel", "step_and_jacobians"]

FloatArray = NDArray[np.float64]


@runtime_checkable
class Model(Protocol):
    """A discrete-time model ``x_next = step(x, u)`` with bounds and Jacobians."""

    @property
    def nx(self) -> int:
        """Number of states."""
        ...

    @property
    def nu(self) -> int:
        """Number of inputs."""
        ...

    @property
    def dt(self) -> float:
        """Sampling period of :meth:`step` in seconds."""
        ...

    @property
    def x_min(self) -> FloatArray:
        """Lower state bounds, shape ``(nx,)``."""
        ...

    @property
    def x_max(self) -> FloatArray:
        """Upper state bounds, shape ``(nx,)``."""
        ...

    @property
    def u_min(self) -> FloatArray:
        """Lower input bounds, shape ``(nu,)``."""
        ...

    @property
    def u_max(self) -> FloatArray:
        """Upper input bounds, shape ``(nu,)``."""
        ...

    def step(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """Advance the state by one sampling period ``dt`` under the constant input ``u``."""
        ...

    def jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return ``(d step/d x, d step/d u)`` at ``(x, u)``."""
        ...


@runtime_checkable
class ContinuousModel(Model, Protocol):
    """A model that also exposes its continuous-time dynamics ``dx/dt = f(x, u)``.

    Such a model can be linearised and discretised exactly with a zero-order hold
    (:func:`plants.linearization.linearize_zoh`), as the paper does for LMPC and LTV-MPC.
    """

    def derivatives(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """Return ``f(x, u)``, the time derivative of the state."""
        ...

    def continuous_jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return ``(df/dx, df/du)`` at ``(x, u)``."""
        ...


def step_and_jacobians(model: Model, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return ``(step(x, u), A, B)``, in one pass where the model offers it.

    A model may define ``step_and_jacobians(x, u)`` to share work between the step and
    its sensitivities (the quadruple tank's RK4 does); otherwise both methods are called.
    """
    combined = getattr(model, "step_and_jacobians", None)
    if combined is not None:
        x_next, a, b = combined(x, u)
        return x_next, a, b
    a, b = model.jacobians(x, u)
    return model.step(x, u), a, b
