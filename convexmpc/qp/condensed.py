r"""The condensed form of the sparse MPC QP: the states eliminated, the inputs and slacks left.

The sparse QP of :mod:`convexmpc.qp.sparse` has the variables ``z = (X, U, s)`` and the
equality rows ``x_0 = x_m``, ``x_{k+1} = A_k x_k + B_k u_k + e_k`` (``e_k = c_k + d + d_k``).
Solving them for the states,

.. math::

    X = \Gamma U + b, \qquad b_0 = x_m,\; b_{k+1} = A_k b_k + e_k,\qquad
    \Gamma_{k,j} = A_{k-1} \cdots A_{j+1} B_j\ (j < k),

turns it into the condensed QP in ``v = (U, s)`` alone

.. math::

    \min_v\; \tfrac12 v^T H v + f^T v \quad\text{s.t.}\quad
    v_{\min} \le v \le v_{\max},\; l_G - G_X b \le (G_X \Gamma + G_U) U + G_s s \le u_G - G_X b

with ``H = [[Γᵀ H_X Γ + H_U, 0], [0, H_s]]``, ``f = [Γᵀ (H_X b + q_X) + q_U; q_s]``, where
``H_X`` (block diagonal per stage), ``H_U`` (inputs, with the rate blocks) and ``H_s``
(diagonal) are the blocks of the sparse cost matrix (an exact-Hessian SQP adds the blocks
``S`` between ``x_k`` and ``u_k``: ``H`` then gains ``ΓᵀS_X + S_Xᵀ Γ`` and ``f`` the term
``S_Xᵀ b + S_0ᵀ x_m``) and ``G`` the sparse rows that involve
states (the state bounds with their slacks, the soft upper rows, the rate rows, the general
constraints, the terminal set or equality).  The objective differs from the sparse one by
the constant ``½ bᵀ H_X b + q_Xᵀ b``.

The multipliers of the eliminated rows follow from the stationarity of the sparse
Lagrangian in the states (the adjoint recursion): with ``h_k = (H_X X + S U + q_X + G_Xᵀ μ)_k``,
``λ_{N-1} = h_N``, ``λ_{k-1} = h_k + A_kᵀ λ_k`` and the multiplier of ``x_0 = x_m`` is
``-(h_0 + A_0ᵀ λ_0)``; so a condensed solution gives the same primal and dual vectors as
the sparse QP would.

:class:`CondensedLayout` holds the index maps (built once from a
:class:`~convexmpc.qp.sparse.SparseLayout`), :class:`Prediction` the matrices ``Γ`` and
the maps from ``x_m`` and ``e`` to ``b`` for given dynamics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from convexmpc.qp.sparse import SparseLayout

__all__ = ["CondensedLayout", "Prediction"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: Below this many entries the row blocks ``G`` are dense arrays, above it sparse (CSR).
DENSE_ROWS_LIMIT = 40_000
#: ``T`` (the map from the offsets to the states, ``(N nx)²`` entries) is kept below this size.
TRANSITION_LIMIT = 160_000


@dataclass(frozen=True, eq=False)
class Prediction:
    """``X[1:] = Γ U + Φ x_m + T e`` for one set of dynamics (``T`` None when too large: recursions then).

    Attributes
    ----------
    gamma : ndarray, shape (N nx, N nu)
        Input-to-state map of the stages ``1..N``.
    phi : ndarray, shape (N nx, nx)
        ``A_{k-1} ... A_0``: the measured state's effect.
    transition : ndarray or None, shape (N nx, N nx)
        ``T_{k,j} = A_{k-1} ... A_{j+1}``: the offsets' effect (lower block triangular).
    A : ndarray, shape (N, nx, nx)
        The dynamics, for the recursions.
    """

    gamma: FloatArray
    phi: FloatArray
    transition: FloatArray | None
    A: FloatArray

    def free_response(self, x0: FloatArray, e: FloatArray) -> FloatArray:
        """``b[1:]``, shape ``(N, nx)``: the states for ``U = 0`` from ``x0`` with the offsets ``e`` ``(N, nx)``."""
        if self.transition is not None:
            return (self.phi @ x0 + self.transition @ e.reshape(-1)).reshape(e.shape)
        out = np.empty_like(e)
        x = x0
        for k in range(e.shape[0]):
            x = self.A[k] @ x + e[k]
            out[k] = x
        return out

    def adjoint(self, h: FloatArray) -> FloatArray:
        """``λ`` ``(N, nx)`` of the dynamics rows from ``h[1:]`` ``(N, nx)`` (``λ = Tᵀ h``)."""
        if self.transition is not None:
            return (self.transition.T @ h.reshape(-1)).reshape(h.shape)
        lam = np.empty_like(h)
        N = h.shape[0]
        lam[N - 1] = h[N - 1]
        for k in range(N - 1, 0, -1):
            lam[k - 1] = h[k - 1] + self.A[k].T @ lam[k]
        return lam


@dataclass(frozen=True, eq=False)
class CondensedLayout:
    """Index maps from the sparse QP to the condensed one (see the module docstring).

    Build it with :meth:`build`.
    """

    sparse: SparseLayout
    #: number of condensed variables ``N nu + n_s``, and of general rows
    nv: int
    mg: int
    #: sparse rows of the simple bounds of ``v`` (the box rows of ``U`` and ``s``), and of the general rows
    simple_rows: IntArray
    general_rows: IntArray
    #: indices (into the simple bounds followed by the general rows) of equality rows
    equality: IntArray
    #: the general rows' columns of ``x_0`` ``(mg, nx)``, of ``x_1..x_N`` ``(mg, N nx)`` (dense or CSR) and of ``v`` ``(mg, nv)``
    G_0: FloatArray
    G_X: FloatArray | sp.csr_matrix
    G_v: FloatArray
    #: where the entries of the sparse cost matrix's data go: state blocks, input block, slack diagonal
    p_state: tuple[IntArray, IntArray, IntArray, IntArray]
    p_input: tuple[IntArray, IntArray, IntArray]
    p_slack: tuple[IntArray, IntArray]
    #: and the blocks between states and inputs (exact-Hessian SQP layouts; empty otherwise)
    p_cross: tuple[IntArray, IntArray, IntArray]
    #: gather indices of the block Toeplitz matrices of time-invariant dynamics, ``(N, N)`` (N: the zero block)
    toeplitz: IntArray

    @classmethod
    def build(cls, layout: SparseLayout, Ax: FloatArray) -> CondensedLayout:
        """Index maps of ``layout``; ``Ax`` holds the sparse constraint matrix's values (its state rows are fixed)."""
        nx, nu, N = layout.nx, layout.nu, layout.horizon
        nxs = layout.n_states
        n, m = layout.n, layout.m
        nv = n - nxs
        box = nx + N * nx
        simple = box + nxs + np.arange(nv)
        general = np.concatenate([box + nx + np.arange(N * nx), np.arange(box + n, m)]).astype(np.intp)
        A = layout.A_pattern.copy()
        A.data = np.array(Ax, dtype=np.float64)
        rows = A.tocsr()[general]
        G0 = rows[:, :nx].toarray()
        GX = rows[:, nx:nxs].tocsr()
        Gv = rows[:, nxs:].toarray()
        equality = np.zeros(0, dtype=np.intp)
        if layout.terminal_row >= 0:
            t = np.arange(layout.terminal_row, layout.terminal_row + nx)
            equality = (nv + np.searchsorted(general, t)).astype(np.intp)
        G_X: FloatArray | sp.csr_matrix = GX.toarray() if general.size * nxs <= DENSE_ROWS_LIMIT else GX
        # the cost matrix's entries (upper triangle, CSC) by block
        P = layout.P_pattern
        pc = np.repeat(np.arange(P.shape[1]), np.diff(P.indptr))
        pr = P.indices.astype(np.intp)
        pos = np.arange(pr.size)
        nz = nxs + N * nu
        xs = (pr < nxs) & (pc < nxs)
        if np.any(xs & (pr // nx != pc // nx)):
            raise AssertionError("the sparse cost couples states of different stages")  # a layout bug, not user input
        us = (pr >= nxs) & (pr < nz) & (pc >= nxs) & (pc < nz)
        ss = (pr >= nz) & (pc >= nz)
        xu = (pr < nxs) & (pc >= nxs) & (pc < nz)  # (x_k, u_k) blocks of a curvature layout
        if np.any(ss & (pr != pc)) or int(xs.sum() + us.sum() + ss.sum() + xu.sum()) != pr.size:
            raise AssertionError("the sparse cost couples states, inputs and slacks")  # a layout bug
        p_state = (pos[xs], pr[xs] // nx, pr[xs] % nx, pc[xs] % nx)
        p_input = (pos[us], pr[us] - nxs, pc[us] - nxs)
        p_slack = (pos[ss], pr[ss] - nz)
        p_cross = (pos[xu], pr[xu], pc[xu] - nxs)
        k = np.arange(N)
        lag = k[:, None] - k[None, :]
        toeplitz = np.where(lag >= 0, lag, N).astype(np.intp)
        return cls(
            sparse=layout,
            nv=nv,
            mg=int(general.size),
            simple_rows=simple.astype(np.intp),
            general_rows=general,
            equality=equality,
            G_0=np.ascontiguousarray(G0),
            G_X=G_X,
            G_v=np.ascontiguousarray(Gv),
            p_state=p_state,
            p_input=p_input,
            p_slack=p_slack,
            p_cross=p_cross,
            toeplitz=toeplitz,
        )

    # ---- the cost -----------------------------------------------------------------------
    def cost_blocks(self, Px: FloatArray, damping: float = 0.0) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(H_X, H_U, H_s)``: the state blocks ``(N+1, nx, nx)``, the input block and the slack diagonal of ``P``.

        ``damping`` is added to every diagonal (the proximal term of the SQP).
        """
        lay = self.sparse
        nx, nu, N = lay.nx, lay.nu, lay.horizon
        Hx = np.zeros((N + 1, nx, nx))
        pos, k, i, j = self.p_state
        Hx[k, i, j] = Px[pos]
        Hx[k, j, i] = Px[pos]
        Hu = np.zeros((N * nu, N * nu))
        pos, i, j = self.p_input
        Hu[i, j] = Px[pos]
        Hu[j, i] = Px[pos]
        hs = np.zeros(self.nv - N * nu)
        pos, i = self.p_slack
        hs[i] = Px[pos]
        if damping:
            Hx[:, np.arange(nx), np.arange(nx)] += damping
            Hu.flat[:: N * nu + 1] += damping
            hs += damping
        return Hx, Hu, hs

    def cross_block(self, Px: FloatArray) -> FloatArray | None:
        """``S`` ``((N+1) nx, N nu)``: the cost's term ``Xᵀ S U`` between states and inputs; None without such blocks."""
        pos, i, j = self.p_cross
        if pos.size == 0:
            return None
        lay = self.sparse
        S = np.zeros((lay.n_states, lay.horizon * lay.nu))
        S[i, j] = Px[pos]
        return S

    # ---- the prediction -----------------------------------------------------------------
    def prediction(self, A: FloatArray, B: FloatArray) -> Prediction:
        """``Γ``, ``Φ`` and (small problems) ``T`` for ``A_k, B_k``: ``(nx, nx)``/``(nx, nu)`` for all stages or ``(N, ...)``."""
        lay = self.sparse
        nx, nu, N = lay.nx, lay.nu, lay.horizon
        keep_t = (N * nx) ** 2 <= TRANSITION_LIMIT
        if A.ndim == 2 and B.ndim == 2:  # time-invariant: block Toeplitz matrices from the powers of A
            powers = np.empty((N + 1, nx, nx))
            powers[0] = np.eye(nx)
            for i in range(1, N + 1):
                powers[i] = A @ powers[i - 1]
            AB = np.zeros((N + 1, nx, nu))
            AB[:N] = powers[:N] @ B
            gamma = AB[self.toeplitz].transpose(0, 2, 1, 3).reshape(N * nx, N * nu)
            phi = powers[1:].reshape(N * nx, nx)
            transition = None
            if keep_t:
                pz = np.concatenate([powers[:N], np.zeros((1, nx, nx))])
                transition = pz[self.toeplitz].transpose(0, 2, 1, 3).reshape(N * nx, N * nx)
            return Prediction(gamma, phi, transition, np.broadcast_to(A, (N, nx, nx)))
        A3 = np.broadcast_to(A, (N, nx, nx))
        B3 = np.broadcast_to(B, (N, nx, nu))
        gamma = np.zeros((N * nx, N * nu))
        phi = np.empty((N * nx, nx))
        phi[:nx] = A3[0]
        gamma[:nx, :nu] = B3[0]
        for k in range(1, N):  # row block k (state k + 1) from row block k - 1
            r, p = slice(k * nx, (k + 1) * nx), slice((k - 1) * nx, k * nx)
            gamma[r, : k * nu] = A3[k] @ gamma[p, : k * nu]
            gamma[r, k * nu : (k + 1) * nu] = B3[k]
            phi[r] = A3[k] @ phi[p]
        transition = None
        if keep_t:
            transition = np.zeros((N * nx, N * nx))
            eye = np.eye(nx)
            for k in range(N):
                r, p = slice(k * nx, (k + 1) * nx), slice((k - 1) * nx, k * nx)
                if k:
                    transition[r, : k * nx] = A3[k] @ transition[p, : k * nx]
                transition[r, k * nx : (k + 1) * nx] = eye
        return Prediction(gamma, phi, transition, np.ascontiguousarray(A3))

    def hessian(self, pred: Prediction, Hx: FloatArray, Hu: FloatArray, hs: FloatArray, out: FloatArray) -> None:
        """Write the condensed ``H`` into ``out`` ``(nv, nv)`` (its slack block is diagonal, the rest zero)."""
        lay = self.sparse
        nx, nu, N = lay.nx, lay.nu, lay.horizon
        nU = N * nu
        G3 = pred.gamma.reshape(N, nx, nU)
        HG = np.matmul(Hx[1:], G3).reshape(N * nx, nU)
        out[:nU, :nU] = pred.gamma.T @ HG
        out[:nU, :nU] += Hu
        if hs.size:
            out[nU:, nU:] = 0.0
            out[nU:, :nU] = 0.0
            out[:nU, nU:] = 0.0
            out.flat[nU * (self.nv + 1) :: self.nv + 1] = hs

    def rows(self, pred: Prediction, out: FloatArray) -> None:
        """Write the condensed general rows ``G_X Γ + G_v`` into ``out`` ``(mg, nv)`` (``x_0`` meets zero rows of ``Γ``)."""
        nU = pred.gamma.shape[1]
        out[:] = self.G_v
        out[:, :nU] += np.asarray(self.G_X @ pred.gamma)
