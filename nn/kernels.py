r"""Compiled (numba) evaluation of a SiLU MLP: the prediction, its Jacobians and weighted Hessians.

The network is ``y = W_L s(... s(W_0 v + b_0) ...) + b_L (+ x)`` with ``v = (u, x)``,
``s(z) = z sigma(z)`` (SiLU) on the hidden layers and the residual ``+ x`` optional: the
plain MLP :class:`nn.model.NetworkModel` exports.  The weights travel as one flat array
(:func:`pack`) with a ``(L, 4)`` integer table of each layer's rows, columns and the offsets
of its weight matrix (row-major) and bias, so a call passes three arrays however deep the
network is.

For a batch of ``n`` points the kernels evaluate with scalar loops: the prediction point by
point, the Jacobians and the Hessians with the points side by side in each layer (the
innermost loops run over the points, which the compiler vectorises), every entry summed in
the same order as point by point (a single point takes the point-by-point kernels), so the
results are the same bits.  That holds with LLVM's scalar ``exp``; where numba finds Intel's
SVML (``numba.config.USING_SVML``) a vectorised ``exp`` may round otherwise.  At the
sizes of an MPC horizon (a few points, layers of tens of neurons) a call takes a small
fraction of the batched numpy path's time, whose small array operations cost more in
overhead than in arithmetic (the shipped 15x3 network, five points, the prediction with its
Jacobians: 7.6 us, 12.5 us point by point, against 55-106 us for numpy; the weighted Hessians
17 us, 20 us point by point).  The arithmetic is that of the numpy path, in another order of
summation: the results agree to rounding.

Every kernel takes the points ``v`` ``(n, nu + nx)`` (rows ``(u, x)``, finite: the caller
checks) and the packed weights.

This module imports numba; :class:`nn.model.NetworkModel` imports it, and compiles the kernels,
when a model on the compiled path is built.  Compiled code is cached on disk next to this file (numba's ``cache=True``), so
a new process compiles only when the source or numba changed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["forward", "pack", "step_and_jacobians", "weighted_hessians"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def pack(weights: Sequence[FloatArray], biases: Sequence[FloatArray]) -> tuple[FloatArray, IntArray]:
    """The layers ``(W_l, b_l)`` (``W_l`` of shape ``(out, in)``) as one flat array and its layout table.

    Row ``l`` of the table is ``(rows, columns, offset of W_l, offset of b_l)``.
    """
    parts: list[FloatArray] = []
    rows: list[tuple[int, int, int, int]] = []
    offset = 0
    for W, b in zip(weights, biases, strict=True):
        r, c = W.shape
        rows.append((r, c, offset, offset + r * c))
        parts += [np.asarray(W, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()]
        offset += r * c + r
    params = np.ascontiguousarray(np.concatenate(parts))
    params.flags.writeable = False
    layout = np.array(rows, dtype=np.int64)
    layout.flags.writeable = False
    return params, layout


@njit(cache=True, nogil=True)  # type: ignore[misc]
def _width(layout: IntArray, n_in: int) -> int:
    w = n_in
    for l in range(layout.shape[0]):
        w = max(w, layout[l, 0])
    return w


@njit(cache=True, nogil=True, inline="always")  # type: ignore[misc]
def _affine(P: FloatArray, layout: IntArray, l: int, h: FloatArray, out: FloatArray) -> None:
    """``out[:rows] = W_l h + b_l`` (layer ``l``)."""
    r, c, ow, ob = layout[l, 0], layout[l, 1], layout[l, 2], layout[l, 3]
    for i in range(r):
        acc = P[ob + i]
        base = ow + i * c
        for j in range(c):
            acc += P[base + j] * h[j]
        out[i] = acc


@njit(cache=True, nogil=True, inline="always")  # type: ignore[misc]
def _affine_points(P: FloatArray, layout: IntArray, l: int, H: FloatArray, Z: FloatArray, n: int) -> None:
    """``Z[:rows, :n] = W_l H[:columns, :n] + b_l`` (layer ``l``, the points in the columns), summed as :func:`_affine`."""
    r, c, ow, ob = layout[l, 0], layout[l, 1], layout[l, 2], layout[l, 3]
    for i in range(r):
        bi = P[ob + i]
        for p in range(n):
            Z[i, p] = bi
        base = ow + i * c
        for j in range(c):
            w = P[base + j]
            for p in range(n):
                Z[i, p] += w * H[j, p]


@njit(cache=True, nogil=True, inline="always")  # type: ignore[misc]
def _times_weights(P: FloatArray, layout: IntArray, l: int, a: FloatArray, out: FloatArray) -> None:
    """``out[:columns] = a^T W_l`` (the row vector ``a`` of length ``rows`` through layer ``l`` backwards)."""
    r, c, ow = layout[l, 0], layout[l, 1], layout[l, 2]
    for j in range(c):
        out[j] = 0.0
    for i in range(r):
        ai = a[i]
        base = ow + i * c
        for j in range(c):
            out[j] += ai * P[base + j]


@njit(cache=True, nogil=True, inline="always")  # type: ignore[misc]
def _times_weights_points(P: FloatArray, layout: IntArray, l: int, a: FloatArray, out: FloatArray, m: int) -> None:
    """``out[:columns, :m] = W_l^T a[:rows, :m]``: :func:`_times_weights` for ``m`` rows side by side, summed in its order."""
    r, c, ow = layout[l, 0], layout[l, 1], layout[l, 2]
    for j in range(c):
        for q in range(m):
            out[j, q] = 0.0
    for i in range(r):
        base = ow + i * c
        for j in range(c):
            w = P[base + j]
            for q in range(m):
                out[j, q] += a[i, q] * w


@njit(cache=True, nogil=True)  # type: ignore[misc]
def forward(v: FloatArray, P: FloatArray, layout: IntArray, residual: bool) -> FloatArray:
    """The predictions ``(n, nx)`` at the points ``v`` (``residual``: the network adds ``x``)."""
    n, n_in = v.shape
    L = layout.shape[0]
    nx = layout[L - 1, 0]
    nu = n_in - nx
    Y = np.empty((n, nx))
    wmax = _width(layout, n_in)
    h = np.empty(wmax)
    z = np.empty(wmax)
    for p in range(n):
        for j in range(n_in):
            h[j] = v[p, j]
        for l in range(L - 1):
            _affine(P, layout, l, h, z)
            for i in range(layout[l, 0]):
                h[i] = z[i] * (1.0 / (1.0 + np.exp(-z[i])))  # as step_and_jacobians: the same bits
        _affine(P, layout, L - 1, h, z)
        for i in range(nx):
            Y[p, i] = z[i] + v[p, nu + i] if residual else z[i]
    return Y


@njit(cache=True, nogil=True)  # type: ignore[misc]
def _step_and_jacobians_each(
    v: FloatArray, P: FloatArray, layout: IntArray, residual: bool
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`step_and_jacobians` one point after the other (the faster order for a single point)."""
    n, n_in = v.shape
    L = layout.shape[0]
    nx = layout[L - 1, 0]
    nu = n_in - nx
    Y = np.empty((n, nx))
    A = np.empty((n, nx, nx))
    B = np.empty((n, nx, nu))
    wmax = _width(layout, n_in)
    h = np.empty(wmax)
    z = np.empty(wmax)
    slopes = np.empty((max(L - 1, 1), wmax))  # s'(z_l)
    R = np.empty((nx, wmax))  # dy / d h_l, then dy / d v
    scaled = np.empty(wmax)
    for p in range(n):
        for j in range(n_in):
            h[j] = v[p, j]
        for l in range(L - 1):
            _affine(P, layout, l, h, z)
            for i in range(layout[l, 0]):
                s = 1.0 / (1.0 + np.exp(-z[i]))
                h[i] = z[i] * s
                slopes[l, i] = s + z[i] * (s - s * s)
        _affine(P, layout, L - 1, h, z)
        c, ow = layout[L - 1, 1], layout[L - 1, 2]
        for i in range(nx):
            Y[p, i] = z[i] + v[p, nu + i] if residual else z[i]
            for j in range(c):
                R[i, j] = P[ow + i * c + j]
        for l in range(L - 2, -1, -1):  # R <- (R diag(s'(z_l))) W_l
            r = layout[l, 0]
            for o in range(nx):
                for i in range(r):
                    scaled[i] = R[o, i] * slopes[l, i]
                _times_weights(P, layout, l, scaled, R[o])
        for o in range(nx):
            for k in range(nu):
                B[p, o, k] = R[o, k]
            for k in range(nx):
                A[p, o, k] = R[o, nu + k]
            if residual:
                A[p, o, o] += 1.0
    return Y, A, B


@njit(cache=True, nogil=True)  # type: ignore[misc]
def step_and_jacobians(
    v: FloatArray, P: FloatArray, layout: IntArray, residual: bool
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(y, A, B)``: the predictions and the Jacobians ``dy/dx`` ``(n, nx, nx)`` and ``dy/du`` ``(n, nx, nu)``.

    By the reverse chain rule ``dy/dv = W_L diag(s'(z_{L-1})) W_{L-1} ... diag(s'(z_0)) W_0``,
    multiplied from the left: ``nx`` rows through every layer.  Several points go through each
    layer together, their values in the innermost loop (``H[j, p]``, and ``R[j, p nx + o]`` for
    the rows), which the compiler vectorises: 7 against 12 us for the horizon's five points of
    the shipped network.  Every entry is summed in the same order as one point at a time
    (:func:`_step_and_jacobians_each`, which a single point takes), so the results are the same bits.
    """
    n, n_in = v.shape
    if n < 2:
        return _step_and_jacobians_each(v, P, layout, residual)  # type: ignore[no-any-return]
    L = layout.shape[0]
    nx = layout[L - 1, 0]
    nu = n_in - nx
    Y = np.empty((n, nx))
    A = np.empty((n, nx, nx))
    B = np.empty((n, nx, nu))
    wmax = _width(layout, n_in)
    H = np.empty((wmax, n))  # layer outputs, the points last
    Z = np.empty((wmax, n))  # pre-activations
    slopes = np.empty((max(L - 1, 1), wmax, n))  # s'(z_l)
    m = n * nx
    R = np.empty((wmax, m))  # R[j, p nx + o] = d y_o / d h_j at point p, then d y_o / d v_j
    Rn = np.empty((wmax, m))
    for p in range(n):
        for j in range(n_in):
            H[j, p] = v[p, j]
    for l in range(L):
        _affine_points(P, layout, l, H, Z, n)
        if l < L - 1:
            for i in range(layout[l, 0]):
                for p in range(n):
                    zi = Z[i, p]
                    s = 1.0 / (1.0 + np.exp(-zi))
                    H[i, p] = zi * s
                    slopes[l, i, p] = s + zi * (s - s * s)
    c, ow = layout[L - 1, 1], layout[L - 1, 2]
    for p in range(n):
        for i in range(nx):
            Y[p, i] = Z[i, p] + v[p, nu + i] if residual else Z[i, p]
    for j in range(c):
        for p in range(n):
            for o in range(nx):
                R[j, p * nx + o] = P[ow + o * c + j]
    for l in range(L - 2, -1, -1):  # R <- W_l^T (diag(s'(z_l)) R), point by point
        for i in range(layout[l, 0]):
            for p in range(n):
                s = slopes[l, i, p]
                for o in range(nx):
                    R[i, p * nx + o] *= s
        _times_weights_points(P, layout, l, R, Rn, m)
        R, Rn = Rn, R
    for p in range(n):
        for o in range(nx):
            for k in range(nu):
                B[p, o, k] = R[k, p * nx + o]
            for k in range(nx):
                A[p, o, k] = R[nu + k, p * nx + o]
            if residual:
                A[p, o, o] += 1.0
    return Y, A, B


@njit(cache=True, nogil=True)  # type: ignore[misc]
def weighted_hessians(v: FloatArray, w: FloatArray, P: FloatArray, layout: IntArray) -> FloatArray:
    """The Hessians ``(n, nx + nu, nx + nu)`` of ``w_p^T y(v_p)`` in ``(x, u)`` order, exactly symmetric.

    ``sum_l J_l^T diag(a_l s''(z_l)) J_l`` with ``J_l = dz_l/d(x, u)``, ``a_l`` the adjoint of
    the ``l``-th hidden output and ``s''(z) = s (1 - s) (2 + z - 2 z s)``, ``s = sigma(z)``;
    ``w`` is ``(n, nx)``.  Several points go through each layer together, their values in the
    innermost loops, summed in the order of one point at a time
    (:func:`_weighted_hessians_each`, which a single point takes): the same bits.
    """
    n, n_in = v.shape
    if n < 2:
        return _weighted_hessians_each(v, w, P, layout)  # type: ignore[no-any-return]
    L = layout.shape[0]
    nx = layout[L - 1, 0]
    nu = n_in - nx
    wmax = _width(layout, n_in)
    Hb = np.zeros((n_in, n_in, n))  # the Hessians, the points last
    Hh = np.empty((wmax, n))  # layer outputs
    zs = np.empty((L - 1, wmax, n))
    d1 = np.empty((L - 1, wmax, n))  # s'(z_l)
    d2 = np.empty((L - 1, wmax, n))  # s''(z_l)
    J = np.empty((L - 1, wmax, n_in, n))  # d z_l / d(x, u)
    adj = np.empty((wmax, n))
    nxt = np.empty((wmax, n))
    scaled = np.empty((wmax, n))
    curv = np.empty(n)
    perm = np.empty(n_in, dtype=np.int64)  # column of v for each (x, u) index
    for k in range(nx):
        perm[k] = nu + k
    for k in range(nu):
        perm[nx + k] = k
    for p in range(n):
        for j in range(n_in):
            Hh[j, p] = v[p, j]
    m = n_in * n
    slope = np.empty((wmax, m))  # s'(z_{l-1}) of column j at the point of entry q = k n + p of J
    for l in range(L - 1):
        _affine_points(P, layout, l, Hh, zs[l], n)
        r, c, ow = layout[l, 0], layout[l, 1], layout[l, 2]
        if l > 0:
            for j in range(c):
                for k in range(n_in):
                    for p in range(n):
                        slope[j, k * n + p] = d1[l - 1, j, p]
        for i in range(r):
            base = ow + i * c
            if l == 0:
                for k in range(n_in):
                    wk = P[base + perm[k]]
                    for p in range(n):
                        J[0, i, k, p] = wk
            else:
                Jl, Jp = J[l, i].reshape(m), J[l - 1].reshape(wmax, m)
                for q in range(m):
                    Jl[q] = 0.0
                for j in range(c):
                    wj = P[base + j]
                    for q in range(m):
                        Jl[q] += (wj * slope[j, q]) * Jp[j, q]
        for i in range(r):
            for p in range(n):
                zi = zs[l, i, p]
                s = 1.0 / (1.0 + np.exp(-zi))
                Hh[i, p] = zi * s
                d1[l, i, p] = s + zi * (s - s * s)
                d2[l, i, p] = (s - s * s) * (2.0 + zi - 2.0 * zi * s)
    for i in range(nx):
        for p in range(n):
            scaled[i, p] = w[p, i]
    _times_weights_points(P, layout, L - 1, scaled, adj, n)  # adjoint of the last hidden output: w^T W_L
    for l in range(L - 2, -1, -1):
        r = layout[l, 0]
        for i in range(r):
            for p in range(n):
                curv[p] = adj[i, p] * d2[l, i, p]
            for a in range(n_in):
                for b in range(a, n_in):
                    for p in range(n):
                        if curv[p] != 0.0:  # a point without curvature here adds nothing, as point by point
                            Hb[a, b, p] += (curv[p] * J[l, i, a, p]) * J[l, i, b, p]
        if l > 0:
            for i in range(r):
                for p in range(n):
                    scaled[i, p] = adj[i, p] * d1[l, i, p]
            _times_weights_points(P, layout, l, scaled, nxt, n)
            adj, nxt = nxt, adj
    H = np.empty((n, n_in, n_in))
    for p in range(n):
        for a in range(n_in):
            for b in range(a, n_in):
                H[p, a, b] = Hb[a, b, p]
                H[p, b, a] = Hb[a, b, p]
    return H


@njit(cache=True, nogil=True)  # type: ignore[misc]
def _weighted_hessians_each(v: FloatArray, w: FloatArray, P: FloatArray, layout: IntArray) -> FloatArray:
    """:func:`weighted_hessians` one point after the other (the faster order for a single point)."""
    n, n_in = v.shape
    L = layout.shape[0]
    nx = layout[L - 1, 0]
    nu = n_in - nx
    H = np.zeros((n, n_in, n_in))
    wmax = _width(layout, n_in)
    h = np.empty(wmax)
    zs = np.empty((L - 1, wmax))
    d1 = np.empty((L - 1, wmax))  # s'(z_l)
    d2 = np.empty((L - 1, wmax))  # s''(z_l)
    J = np.empty((L - 1, wmax, n_in))  # d z_l / d(x, u)
    adj = np.empty(wmax)
    scaled = np.empty(wmax)
    perm = np.empty(n_in, dtype=np.int64)  # column of v for each (x, u) index
    for k in range(nx):
        perm[k] = nu + k
    for k in range(nu):
        perm[nx + k] = k
    for p in range(n):
        for j in range(n_in):
            h[j] = v[p, j]
        for l in range(L - 1):
            _affine(P, layout, l, h, zs[l])
            r, c, ow = layout[l, 0], layout[l, 1], layout[l, 2]
            for i in range(r):
                base = ow + i * c
                if l == 0:
                    for k in range(n_in):
                        J[0, i, k] = P[base + perm[k]]
                else:
                    for k in range(n_in):
                        J[l, i, k] = 0.0
                    for j in range(c):
                        wij = P[base + j] * d1[l - 1, j]
                        for k in range(n_in):
                            J[l, i, k] += wij * J[l - 1, j, k]
            for i in range(r):
                zi = zs[l, i]
                s = 1.0 / (1.0 + np.exp(-zi))
                h[i] = zi * s
                d1[l, i] = s + zi * (s - s * s)
                d2[l, i] = (s - s * s) * (2.0 + zi - 2.0 * zi * s)
        _times_weights(P, layout, L - 1, w[p], adj)  # adjoint of the last hidden output: w^T W_L
        for l in range(L - 2, -1, -1):
            r = layout[l, 0]
            for i in range(r):
                curv = adj[i] * d2[l, i]
                if curv != 0.0:
                    for a in range(n_in):
                        ja = curv * J[l, i, a]
                        for b in range(a, n_in):
                            H[p, a, b] += ja * J[l, i, b]
            if l > 0:
                for i in range(r):
                    scaled[i] = adj[i] * d1[l, i]
                _times_weights(P, layout, l, scaled, adj)
        for a in range(n_in):
            for b in range(a + 1, n_in):
                H[p, b, a] = H[p, a, b]
    return H
