"""The model protocol every plant and prediction model satisfies, and its optional capabilities.

A *model* (:class:`Model`) is a discrete-time system ``x_{k+1} = step(x_k, u_k)`` over a
sampling period ``dt`` with box bounds on states and inputs, and the Jacobians of that step.
Controllers only ever use this protocol, so a user's own model drops in.

``step`` and ``jacobians`` accept batches: ``x`` of shape ``(..., nx)`` and ``u`` of
shape ``(..., nu)`` give ``x_next`` of shape ``(..., nx)`` and Jacobians of shapes
``(..., nx, nx)`` and ``(..., nx, nu)``.  The SQP core linearises a whole horizon in one
call this way.

Optional capabilities, each a protocol of its own, are used where a model declares them
and replaced by the documented fallback where it does not:

=============================  ======================================  ==============================================
capability                     what it adds                            fallback
=============================  ======================================  ==============================================
:class:`ContinuousModel`       ``derivatives``, ``continuous_jacobians``  the discrete step is linearised (no ZOH)
:class:`FusedDerivatives`      ``derivatives_and_jacobians``            ``derivatives`` and ``continuous_jacobians``
:class:`FusedStep`             ``step_and_jacobians``                   ``step`` and ``jacobians``
:class:`OperatingPoint`        ``nominal_state``                        the middle of the finite state bounds
:class:`SteadyInput`           ``steady_input_lstsq(x)``                projected Gauss-Newton on the dynamics
:class:`AffineDynamics`        ``affine = True``, ``A``, ``B``, ``c``   the Jacobians are evaluated at each point
:class:`SecondDerivatives`     ``weighted_hessians(x, u, w)``           central differences of the Jacobians
=============================  ======================================  ==============================================
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "AffineDynamics",
    "ContinuousModel",
    "FusedDerivatives",
    "FusedStep",
    "Model",
    "ModelPlant",
    "OperatingPoint",
    "Plant",
    "SecondDerivatives",
    "SteadyInput",
    "as_continuous",
    "derivatives_and_jacobians",
    "is_affine",
    "step_and_jacobians",
]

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
    (:func:`convexmpc.model.linearization.linearize_zoh`), as the paper does for LMPC and LTV-MPC.
    """

    def derivatives(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """Return ``f(x, u)``, the time derivative of the state."""
        ...

    def continuous_jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return ``(df/dx, df/du)`` at ``(x, u)``."""
        ...


@runtime_checkable
class FusedStep(Protocol):
    """A model that computes its step and its Jacobians in one pass."""

    def step_and_jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return ``(step(x, u), d step/d x, d step/d u)`` (batched as :meth:`Model.step`)."""
        ...


@runtime_checkable
class FusedDerivatives(Protocol):
    """A continuous-time model that computes ``f`` and its Jacobians in one pass."""

    def derivatives_and_jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return ``(f(x, u), df/dx, df/du)``."""
        ...


@runtime_checkable
class OperatingPoint(Protocol):
    """A model with a representative state: where the controllers set their QP up and LMPC linearises."""

    @property
    def nominal_state(self) -> FloatArray:
        """The operating point, shape ``(nx,)``."""
        ...


@runtime_checkable
class SteadyInput(Protocol):
    """A model that knows the input closest to holding a state at rest."""

    def steady_input_lstsq(self, x: FloatArray) -> FloatArray:
        """The input minimising the state's rate of change at ``x`` (before the input bounds)."""
        ...


@runtime_checkable
class SecondDerivatives(Protocol):
    """A model that gives the second derivatives of its step, weighted by multipliers.

    ``weighted_hessians(x, u, w)`` returns the Hessian of ``w^T step(x, u)`` in ``(x, u)`` as
    its blocks ``(H_xx, H_xu, H_uu)``, shapes ``(..., nx, nx)``, ``(..., nx, nu)`` and
    ``(..., nu, nu)``, batched over the leading axes of ``x``, ``u`` and ``w`` (``w`` has
    the shape of the step's output).  The exact-Hessian SQP calls it with the multipliers
    of the dynamics; :func:`convexmpc.model.second_order.weighted_hessians` falls back to
    finite differences of the Jacobians for a model without it.
    """

    def weighted_hessians(self, x: FloatArray, u: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(H_xx, H_xu, H_uu)`` of ``w^T step(x, u)``."""
        ...


@runtime_checkable
class AffineDynamics(Protocol):
    """A model whose step is affine, ``x+ = A x + B u + c``: its Jacobians are constant."""

    affine: bool

    @property
    def A(self) -> FloatArray:
        """State matrix, shape ``(nx, nx)``."""
        ...

    @property
    def B(self) -> FloatArray:
        """Input matrix, shape ``(nx, nu)``."""
        ...

    @property
    def c(self) -> FloatArray:
        """Offset, shape ``(nx,)``."""
        ...


def step_and_jacobians(model: Model, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return ``(step(x, u), A, B)``, in one pass where the model offers it (:class:`FusedStep`).

    The capability is looked up by attribute (a protocol ``isinstance`` costs about 10 µs,
    more than a step of a small model).
    """
    fused = getattr(model, "step_and_jacobians", None)
    if fused is not None:
        out: tuple[FloatArray, FloatArray, FloatArray] = fused(x, u)
        return out
    a, b = model.jacobians(x, u)
    return model.step(x, u), a, b


def derivatives_and_jacobians(model: ContinuousModel, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return ``(f, df/dx, df/du)``, in one pass where the model offers it (:class:`FusedDerivatives`)."""
    fused = getattr(model, "derivatives_and_jacobians", None)
    if fused is not None:
        out: tuple[FloatArray, FloatArray, FloatArray] = fused(x, u)
        return out
    a, b = model.continuous_jacobians(x, u)
    return model.derivatives(x, u), a, b


def as_continuous(model: Model) -> ContinuousModel | None:
    """``model`` as a :class:`ContinuousModel` if it declares continuous dynamics, else None."""
    return model if isinstance(model, ContinuousModel) else None


def is_affine(model: object) -> bool:
    """True if ``model`` declares affine dynamics (:class:`AffineDynamics` with ``affine`` true)."""
    return bool(getattr(model, "affine", False)) and isinstance(model, AffineDynamics)


@runtime_checkable
class Plant(Protocol):
    """A simulated process that the closed loop drives: stateful, measured, advanced by ``dt``.

    The fine-scale tank and FMU co-simulation are plants; any :class:`Model` becomes one
    through :class:`ModelPlant`.  ``nx`` is the number of *measured* states (the levels),
    which may be fewer than the plant's internal states.
    """

    @property
    def nx(self) -> int:
        """Number of measured states."""
        ...

    @property
    def nu(self) -> int:
        """Number of inputs."""
        ...

    @property
    def dt(self) -> float:
        """Time advanced by :meth:`advance`, seconds."""
        ...

    def reset(self, x0: FloatArray, *, seed: int | None = None) -> None:
        """Start from measured-state values ``x0`` (internal states at their steady values); seed the noise."""
        ...

    def advance(self, u: FloatArray) -> None:
        """Hold input ``u`` for ``dt`` seconds."""
        ...

    def true_state(self) -> FloatArray:
        """The true values of the measured states now."""
        ...

    def measure(self) -> FloatArray:
        """What the sensors read now (noise, quantisation, ...)."""
        ...


class ModelPlant:
    """A :class:`Model` used as a :class:`Plant`: exact state feedback, no noise.

    Parameters
    ----------
    model
        The model whose ``step`` advances the state.
    """

    def __init__(self, model: Model) -> None:
        self.model = model
        self._x = np.zeros(model.nx)

    @property
    def nx(self) -> int:
        return int(self.model.nx)

    @property
    def nu(self) -> int:
        return int(self.model.nu)

    @property
    def dt(self) -> float:
        return float(self.model.dt)

    @property
    def u_min(self) -> FloatArray:
        return self.model.u_min

    @property
    def u_max(self) -> FloatArray:
        return self.model.u_max

    def reset(self, x0: FloatArray, *, seed: int | None = None) -> None:
        """Set the state to ``x0`` (``seed`` is accepted and unused: the model is exact)."""
        self._x = np.array(x0, dtype=np.float64)

    def advance(self, u: FloatArray) -> None:
        """``x <- model.step(x, u)``."""
        self._x = np.asarray(self.model.step(self._x, u), dtype=np.float64)

    def true_state(self) -> FloatArray:
        """The state (a copy)."""
        return self._x.copy()

    def measure(self) -> FloatArray:
        """The state (a copy): exact measurement."""
        return self._x.copy()
