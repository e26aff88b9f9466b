r"""Second derivatives of a model's step, weighted by multipliers (the exact-Hessian SQP's curvature).

The Hessian of the Lagrangian of the MPC problem adds, per stage, the Hessian of
``w^T step(x, u)`` in ``(x, u)`` (``w`` the multiplier of the stage's dynamics) to the
cost's.  This module gives it three ways:

- the model's own :meth:`~convexmpc.model.protocol.SecondDerivatives.weighted_hessians`
  (analytic, e.g. the quadruple tank and the network model);
- for a Runge-Kutta 4 model, :func:`rk4_weighted_hessians`: the exact Hessian of the RK4
  map from the Hessian of the right-hand side, by the second-order adjoint (node) rule

  .. math::

      \nabla^2 (w^\top \Phi) = \sum_{i} Z_i^\top\, \nabla^2(\bar k_i^\top f)(\xi_i, u)\, Z_i

  over the stage evaluations ``k_i = f(\xi_i, u)`` of every substep, with ``Z_i`` the
  Jacobian of ``(\xi_i, u)`` in ``(x, u)`` (forward pass) and ``\bar k_i`` the adjoint of
  ``k_i`` (backward pass); every other operation of the scheme is linear;
- for any other model, :func:`fd_weighted_hessians`: central differences of the
  Jacobians, ``2 (nx + nu)`` batched Jacobian evaluations, step ``1e-5`` times the larger
  of ``|z_j|`` and the variable's scale, symmetrised (error of the order of the step
  squared times the third derivative).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

__all__ = ["Hessians", "fd_weighted_hessians", "rk4_weighted_hessians", "stack_hessians", "weighted_hessians"]

FloatArray = NDArray[np.float64]

#: ``(H_xx, H_xu, H_uu)``: the blocks of a Hessian in ``(x, u)``, batched over leading axes.
Hessians = tuple[FloatArray, FloatArray, FloatArray]

#: ``jacobians(x, u) -> (d/dx, d/du)`` of a vector function of ``(x, u)``.
Jacobians = Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]]

#: ``hessians(x, u, w) -> (H_xx, H_xu, H_uu)`` of ``w^T f(x, u)``.
WeightedHessians = Callable[[FloatArray, FloatArray, FloatArray], Hessians]

#: relative step of the central differences
FD_STEP = 1e-5


def stack_hessians(h: Hessians) -> FloatArray:
    """The full symmetric matrices ``[[H_xx, H_xu], [H_xu^T, H_uu]]``, shape ``(..., nx+nu, nx+nu)``."""
    hxx, hxu, huu = h
    top = np.concatenate([hxx, hxu], axis=-1)
    bottom = np.concatenate([np.swapaxes(hxu, -1, -2), huu], axis=-1)
    return np.concatenate([top, bottom], axis=-2)


def _split(H: FloatArray, nx: int) -> Hessians:
    return H[..., :nx, :nx], H[..., :nx, nx:], H[..., nx:, nx:]


def fd_weighted_hessians(
    jacobians: Jacobians,
    x: FloatArray,
    u: FloatArray,
    w: FloatArray,
    *,
    scale: tuple[FloatArray, FloatArray] | None = None,
) -> Hessians:
    """The Hessian blocks of ``w^T g(x, u)`` by central differences of ``jacobians`` (of ``g``).

    Parameters
    ----------
    jacobians
        ``(dg/dx, dg/du)``, batched.
    x, u, w
        The point and the weights, batched over common leading axes.
    scale
        Typical magnitudes ``(x_scale, u_scale)`` of the variables (the step is
        ``1e-5 max(|z_j|, scale_j)``); 1 without.
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    nx, nu = x.shape[-1], u.shape[-1]
    sx = np.ones(nx) if scale is None else np.asarray(scale[0], dtype=np.float64)
    su = np.ones(nu) if scale is None else np.asarray(scale[1], dtype=np.float64)
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], w.shape[:-1])
    xb = np.broadcast_to(x, (*lead, nx))
    ub = np.broadcast_to(u, (*lead, nu))
    n = nx + nu
    H = np.empty((*lead, n, n))

    def grad(xx: FloatArray, uu: FloatArray) -> FloatArray:  # (A^T w, B^T w)
        a, b = jacobians(xx, uu)
        return np.concatenate([np.einsum("...ij,...i->...j", a, w), np.einsum("...ij,...i->...j", b, w)], axis=-1)

    for j in range(n):
        if j < nx:
            h = FD_STEP * np.maximum(np.abs(xb[..., j]), sx[j])
            dx = np.zeros((*lead, nx))
            dx[..., j] = h
            gp, gm = grad(xb + dx, ub), grad(xb - dx, ub)
        else:
            h = FD_STEP * np.maximum(np.abs(ub[..., j - nx]), su[j - nx])
            du = np.zeros((*lead, nu))
            du[..., j - nx] = h
            gp, gm = grad(xb, ub + du), grad(xb, ub - du)
        H[..., :, j] = (gp - gm) / (2.0 * np.asarray(h)[..., None])
    return _split(0.5 * (H + np.swapaxes(H, -1, -2)), nx)


def weighted_hessians(
    model: object,
    x: FloatArray,
    u: FloatArray,
    w: FloatArray,
    *,
    scale: tuple[FloatArray, FloatArray] | None = None,
) -> Hessians:
    """The Hessian blocks of ``w^T model.step(x, u)``: the model's own, else central differences of its Jacobians."""
    own = getattr(model, "weighted_hessians", None)
    if own is not None:
        hxx, hxu, huu = own(x, u, w)
        return np.asarray(hxx, dtype=np.float64), np.asarray(hxu, dtype=np.float64), np.asarray(huu, dtype=np.float64)
    jac: Jacobians = model.jacobians  # type: ignore[attr-defined]
    return fd_weighted_hessians(jac, x, u, w, scale=scale)


def rk4_weighted_hessians(
    f: Callable[[FloatArray, FloatArray], FloatArray],
    jacobians: Jacobians,
    f_hessians: WeightedHessians | None,
    x: FloatArray,
    u: FloatArray,
    w: FloatArray,
    dt: float,
    substeps: int = 1,
) -> Hessians:
    """The exact Hessian blocks of ``w^T RK4(x, u)`` (``substeps`` classical steps over ``dt``).

    Parameters
    ----------
    f, jacobians
        The right-hand side ``dx/dt = f(x, u)`` and its Jacobians, batched.
    f_hessians
        ``(H_xx, H_xu, H_uu)`` of ``v^T f(x, u)``; None: central differences of
        ``jacobians`` at each stage point (the RK4 structure stays exact).
    x, u, w
        The point and the weights of the step's output, batched.
    dt, substeps
        The scheme, as :class:`~convexmpc.model.rk4.RK4Model`.
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    nx, nu = x.shape[-1], u.shape[-1]
    n = nx + nu
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], w.shape[:-1])
    xs = np.broadcast_to(x, (*lead, nx)).copy()
    ub = np.broadcast_to(u, (*lead, nu))
    hes: WeightedHessians = f_hessians if f_hessians is not None else (lambda a, b, v: fd_weighted_hessians(jacobians, a, b, v))
    h = dt / substeps
    e = np.zeros((nx, n))
    e[:, :nx] = np.eye(nx)
    D = np.broadcast_to(e, (*lead, nx, n)).copy()  # d x_s / d (x, u) at the substep start
    nodes: list[tuple[list[FloatArray], list[FloatArray], list[FloatArray]]] = []  # per substep: points, D_xi, a_i
    coef = (0.5 * h, 0.5 * h, h)
    for _ in range(substeps):
        pts: list[FloatArray] = []
        Ds: list[FloatArray] = []
        As: list[FloatArray] = []
        xi, Dxi = xs, D
        ks: list[FloatArray] = []
        Dks: list[FloatArray] = []
        for i in range(4):
            k = np.asarray(f(xi, ub), dtype=np.float64)
            a, b = jacobians(xi, ub)
            Dk = np.einsum("...ij,...jk->...ik", a, Dxi)
            Dk[..., :, nx:] += b
            pts.append(xi)
            Ds.append(Dxi)
            As.append(np.asarray(a, dtype=np.float64))
            ks.append(k)
            Dks.append(Dk)
            if i < 3:
                xi = xs + coef[i] * k
                Dxi = D + coef[i] * Dk
        xs = xs + (h / 6.0) * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])
        D = D + (h / 6.0) * (Dks[0] + 2.0 * Dks[1] + 2.0 * Dks[2] + Dks[3])
        nodes.append((pts, Ds, As))
    total = np.zeros((*lead, n, n))
    wbar = w
    eye_u = np.zeros((nu, n))
    eye_u[:, nx:] = np.eye(nu)
    for pts, Ds, As in reversed(nodes):
        a2, a3, a4 = As[1], As[2], As[3]
        k4 = (h / 6.0) * wbar
        k3 = (h / 3.0) * wbar + h * np.einsum("...ji,...j->...i", a4, k4)
        k2 = (h / 3.0) * wbar + 0.5 * h * np.einsum("...ji,...j->...i", a3, k3)
        k1 = (h / 6.0) * wbar + 0.5 * h * np.einsum("...ji,...j->...i", a2, k2)
        adj = (k1, k2, k3, k4)
        for i in range(4):
            G = stack_hessians(hes(pts[i], ub, adj[i]))
            Z = np.concatenate([Ds[i], np.broadcast_to(eye_u, (*lead, nu, n))], axis=-2)
            total += np.einsum("...ji,...jk,...kl->...il", Z, G, Z)
        # the adjoint of the substep's start state: the weight of the substep before
        wbar = wbar + sum(np.einsum("...ji,...j->...i", As[i], adj[i]) for i in range(4))
    return _split(0.5 * (total + np.swapaxes(total, -1, -2)), nx)
