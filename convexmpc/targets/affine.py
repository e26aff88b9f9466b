"""Steady-state targets of a fixed affine model, with the factors that do not change cached."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from convexmpc.model.derived import AffineStepModel
from convexmpc.targets.l1_lp import L1Memo, l1_box, vertex_geometry
from convexmpc.targets.references import affine_l1_target, affine_references_target
from convexmpc.targets.setpoint import affine_setpoint_target, setpoint_system
from convexmpc.targets.steady import Controlled

__all__ = ["AffineTargets"]

FloatArray = NDArray[np.float64]


class AffineTargets:
    """Steady-state targets of a fixed affine model ``x+ = A x + B u + c`` (LMPC's), with cached factors.

    The steady states of an affine model are ``x = M u + m`` with ``M = (I - A)^{-1} B``;
    ``M``, the inverse of the set-point system and the least-squares gain do not change from
    step to step, so each target costs a few matrix-vector products.
    """

    def __init__(self, model: AffineStepModel, controlled: Controlled) -> None:
        self.lin = lin = model.lin
        self.controlled = controlled
        self.nx, self.nu = model.nx, model.nu
        self.x_min, self.x_max, self.u_min, self.u_max = model.x_min, model.x_max, model.u_min, model.u_max
        #: bounds of ``z = (x, u)`` (read by the target functions of :mod:`convexmpc.targets.setpoint`)
        self.z_min = np.concatenate([self.x_min, self.u_min])
        self.z_max = np.concatenate([self.x_max, self.u_max])
        nx = self.nx
        J = setpoint_system(lin.A, lin.B, controlled)  # square when as many controlled variables as inputs
        self._Jinv: FloatArray | None = (
            np.asarray(np.linalg.inv(J), dtype=np.float64) if J is not None and np.linalg.cond(J) < 1e12 else None
        )
        try:
            Minv = np.linalg.inv(np.eye(nx) - lin.A)
            self._M: FloatArray | None = np.asarray(Minv @ lin.B, dtype=np.float64)  # steady states x = M u + m
            self._Minv, self._m0 = Minv, Minv @ lin.c
        except np.linalg.LinAlgError:
            self._M = None
        self._gain_W: FloatArray | None = None
        self._gain_of: object = None
        self._gain: FloatArray | None = None

    def references_target(self, x_ref: FloatArray, d: FloatArray, W: FloatArray) -> tuple[FloatArray, FloatArray, bool]:
        """The steady state closest to ``x_ref`` (``W``-weighted least squares) inside the bounds.

        As :func:`~convexmpc.targets.references.affine_references_target`, faster:
        ``x = M u + m`` with ``M = (I - A)^{-1} B``, ``m = (I - A)^{-1} (c + d)``; the
        unconstrained optimum ``u = (M^T W M)^{-1} M^T W (x_ref - m)`` with ``M`` and the
        gain cached (per ``W``), and the general function when that leaves the bounds.
        """
        M = self._M
        if M is not None:
            same = W is self._gain_of and not W.flags.writeable  # the controller's read-only Q, as every step
            if not same and (self._gain_W is None or not np.array_equal(self._gain_W, W)):
                H = M.T @ W @ M
                # Q too weak in the directions the inputs move: no unique optimum, no closed form
                self._gain = None if np.linalg.cond(H) > 1e12 else np.asarray(np.linalg.solve(H, M.T @ W), dtype=np.float64)
                self._gain_W = np.array(W)
            self._gain_of = W
            if self._gain is not None:
                m = self._m0 + self._Minv @ d
                u = self._gain @ (x_ref - m)
                x = M @ u + m
                z = np.concatenate([x, u])
                if (z >= self.z_min).all() and (z <= self.z_max).all():
                    return x, u, True
        return affine_references_target(self.lin, x_ref, d, W, self)

    def l1_target(
        self, x_ref: FloatArray, d: FloatArray, w: FloatArray, memo: L1Memo | None = None
    ) -> tuple[FloatArray, FloatArray, bool]:
        """The steady state with the least ``w``-weighted absolute distance to ``x_ref``.

        As :func:`~convexmpc.targets.references.affine_l1_target`, with ``M`` cached: one
        linear programme over the steady states ``x = M u + m``.
        """
        if self._M is not None:
            m = self._m0 + self._Minv @ d
            memo = memo if memo is not None else L1Memo()
            if memo.fixed_M is not self._M:  # the enumeration's geometry, computed once for this M
                memo.fixed_M, memo.geometry = self._M, vertex_geometry(self._M)
            u = l1_box(self._M, m, x_ref, w, self, memo=memo)
            if u is not None:
                return self._M @ u + m, u, True
        return affine_l1_target(self.lin, x_ref, d, w, self)

    def target(self, setpoints: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray, bool]:
        """The steady state with ``C x_s = setpoints``, inside the bounds.

        As :func:`~convexmpc.targets.setpoint.affine_setpoint_target`: one matrix-vector
        product with the cached inverse; the closest steady state when the exact one leaves
        the bounds (``exact`` False).
        """
        return affine_setpoint_target(self.lin, self.controlled, setpoints, d, self, inverse=self._Jinv)
