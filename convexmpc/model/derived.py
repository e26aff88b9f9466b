"""Models made from a model: its affine linearisation, and the step of its ZOH linearisation.

They are the one-step predictors of the linear controllers, in the form of a
:class:`~convexmpc.model.protocol.Model`, so that an estimator or a steady-state target
can use exactly what the controller predicts with:

- :class:`AffineStepModel`: ``x+ = A x + B u + c`` (LMPC), with constant Jacobians;
- :class:`ZOHStepModel`: ``x+ = x + E(x, u) f(x, u)``, the exact zero-order hold of the
  linearisation at the point itself (LTV-MPC on a model with continuous dynamics).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.model.linearization import AffineModel, linearize_zoh, linearize_zoh_batch
from convexmpc.model.protocol import ContinuousModel, Model

__all__ = ["AffineStepModel", "ZOHStepModel"]

FloatArray = NDArray[np.float64]


class _BoundsOf:
    """Dimensions, sampling period and bounds taken from the model a derived model stands for."""

    def __init__(self, model: Model) -> None:
        self.nx, self.nu, self.dt = int(model.nx), int(model.nu), float(model.dt)
        self.x_min = np.asarray(model.x_min, dtype=np.float64)
        self.x_max = np.asarray(model.x_max, dtype=np.float64)
        self.u_min = np.asarray(model.u_min, dtype=np.float64)
        self.u_max = np.asarray(model.u_max, dtype=np.float64)


class AffineStepModel(_BoundsOf):
    """The affine model ``x+ = A x + B u + c`` with the bounds of ``bounds_of``, as a model.

    Parameters
    ----------
    lin
        The affine model (a linearisation).
    bounds_of
        The model whose dimensions, sampling period and bounds it takes.
    """

    #: the Jacobians do not depend on the point (a declared capability, see :func:`convexmpc.model.protocol.is_affine`)
    affine = True

    def __init__(self, lin: AffineModel, bounds_of: Model) -> None:
        super().__init__(bounds_of)
        self.lin = lin

    @property
    def A(self) -> FloatArray:
        """State matrix."""
        return self.lin.A

    @property
    def B(self) -> FloatArray:
        """Input matrix."""
        return self.lin.B

    @property
    def c(self) -> FloatArray:
        """Offset."""
        return self.lin.c

    def step(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """``A x + B u + c`` (batched over leading axes)."""
        return np.asarray(np.asarray(x) @ self.lin.A.T + np.asarray(u) @ self.lin.B.T + self.lin.c)

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(A, B)``, broadcast over the leading axes of ``x``."""
        lead = np.shape(x)[:-1]
        if not lead:
            return self.lin.A, self.lin.B
        return np.broadcast_to(self.lin.A, (*lead, self.nx, self.nx)), np.broadcast_to(self.lin.B, (*lead, self.nx, self.nu))


class ZOHStepModel(_BoundsOf):
    """LTV-MPC's one-step predictor: the exact ZOH of the linearisation at the point itself.

    ``step(x, u) = x + E(x, u) f(x, u)`` with ``E = int_0^dt e^{A_c s} ds``; its Jacobians are
    those of the ZOH model at ``(x, u)`` (``A_d, B_d``), as LTV-MPC uses them.
    """

    def __init__(self, model: ContinuousModel) -> None:
        super().__init__(model)
        self.model = model

    def step_and_jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(step(x, u), A_d, B_d)`` from one matrix exponential per point (batched)."""
        xv = np.asarray(x, dtype=np.float64)
        uv = np.asarray(u, dtype=np.float64)
        if xv.ndim == 1:
            lin = linearize_zoh(self.model, xv, uv)
            return lin.predict(lin.x_lin, lin.u_lin), lin.A, lin.B
        lead = xv.shape[:-1]
        xf, uf = xv.reshape(-1, self.nx), uv.reshape(-1, self.nu)
        A, B, c = linearize_zoh_batch(self.model, xf, uf)
        xn = np.einsum("kij,kj->ki", A, xf) + np.einsum("kij,kj->ki", B, uf) + c
        return xn.reshape(*lead, self.nx), A.reshape(*lead, self.nx, self.nx), B.reshape(*lead, self.nx, self.nu)

    def step(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """The state after one period of the ZOH model linearised at ``(x, u)``."""
        return self.step_and_jacobians(x, u)[0]

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(A_d, B_d)`` at ``(x, u)``."""
        _, a, b = self.step_and_jacobians(x, u)
        return a, b
