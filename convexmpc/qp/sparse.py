r"""Sparse QP layout of the MPC problem (states and inputs as decision variables).

The QP is OSQP's standard form

.. math::  \min_z \tfrac12 z^T P z + q^T z \quad \text{s.t.}\quad l \le A z \le u

with ``z = (x_0, ..., x_N, u_0, ..., u_{N-1})`` for hard state bounds, and
``z = (x_0, ..., x_N, u_0, ..., u_{N-1}, s_1, ..., s_N)`` with the slacks of soft state
bounds (:class:`convexmpc.control.problem.SoftConstraints`).  Rows of ``A``:

=========================  ====================================  ==============================
rows                       constraint                            bounds
=========================  ====================================  ==============================
``nx``                     ``x_0``                                ``l = u = x_m``
``N nx``                   ``A_k x_k + B_k u_k - x_{k+1}``        ``l = u = -c_k``
``(N+1) nx``               ``x_k`` (hard) / ``x_k + s_k`` (soft)  ``[x_min, x_max]`` (hard),
                                                                 ``[x_min, inf)`` (soft);
                                                                 none for k = 0
``N nu``                   ``u_k``                                input bounds
``N nx`` (soft only)       ``s_k``                                ``[0, inf)``
``N nx`` (soft only)       ``x_k - s_k``                          ``(-inf, x_max]``
=========================  ====================================  ==============================

The slack penalty ``l1 1^T s + quadratic s^T s`` (of the cost ``J``; OSQP minimises
``J / 2``) puts ``quadratic`` on the slack diagonal of ``P`` and ``l1 / 2`` in ``q``.

The matrices are built once, with every entry of every ``A_k``, ``B_k`` block and every
upper-triangular entry of the weight blocks stored (explicit zeros included), so later
steps change values only: the index maps below say where each block lives in the CSC
``data`` arrays, and OSQP refactorises without a new setup.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["OCPDescription", "SlackPenalty", "SparseLayout"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


class SlackPenalty(Protocol):
    """Weights of the exact penalty on the slacks of soft state bounds."""

    @property
    def l1(self) -> float:
        """Weight of the summed violation."""
        ...

    @property
    def quadratic(self) -> float:
        """Weight of the squared violation."""
        ...


class OCPDescription(Protocol):
    """What the layout reads of an optimal control problem (:class:`convexmpc.control.problem.MPCProblem` is one)."""

    @property
    def nx(self) -> int:
        """Number of states."""
        ...

    @property
    def nu(self) -> int:
        """Number of inputs."""
        ...

    @property
    def horizon(self) -> int:
        """Prediction horizon N."""
        ...

    @property
    def n_slack(self) -> int:
        """Number of slack variables (0 for hard state bounds)."""
        ...

    @property
    def Q(self) -> FloatArray:
        """Stage state weight, shape ``(nx, nx)``."""
        ...

    @property
    def R(self) -> FloatArray:
        """Stage input weight, shape ``(nu, nu)``."""
        ...

    @property
    def x_min(self) -> FloatArray:
        """Lower state bounds."""
        ...

    @property
    def x_max(self) -> FloatArray:
        """Upper state bounds."""
        ...

    @property
    def u_min(self) -> FloatArray:
        """Lower input bounds."""
        ...

    @property
    def u_max(self) -> FloatArray:
        """Upper input bounds."""
        ...

    @property
    def soft(self) -> SlackPenalty | None:
        """Slack penalty of soft state bounds, None for hard bounds."""
        ...


def _csc_with_map(rows: list[IntArray], cols: list[IntArray], shape: tuple[int, int]) -> tuple[sp.csc_matrix, IntArray]:
    """Build a CSC pattern from entry lists; return it and the data position of each entry."""
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    tags = np.arange(1, r.size + 1, dtype=np.float64)
    mat = sp.csc_matrix((tags, (r, c)), shape=shape)
    mat.sort_indices()
    if mat.nnz != r.size:
        raise AssertionError("duplicate entries in the QP pattern")  # a layout bug, not user input
    pos = np.empty(r.size, dtype=np.intp)
    pos[mat.data.astype(np.intp) - 1] = np.arange(r.size)
    return mat, pos


@dataclass(frozen=True, eq=False)
class SparseLayout:
    """Pattern, index maps and warm-start shifts of the sparse MPC QP.

    Build it with :meth:`build`; it holds no solver and no per-step numbers.
    """

    problem: OCPDescription
    n: int
    m: int
    P_pattern: sp.csc_matrix
    A_pattern: sp.csc_matrix
    #: data positions in ``A``: ``A_idx[k, i, j]`` of ``(A_k)_{ij}``; ``B_idx[k, i, j]`` of ``(B_k)_{ij}``
    A_idx: IntArray
    B_idx: IntArray
    #: data positions in ``P`` (upper triangle): stage ``Q`` blocks ``(N, nt)``, terminal ``(nt,)``, ``R`` blocks ``(N, ntu)``
    Q_idx: IntArray
    P_idx: IntArray
    R_idx: IntArray
    #: data positions in ``P`` of the slack diagonal ``(N nx,)`` (empty for hard bounds)
    S_idx: IntArray
    #: row/column index pairs of the upper triangles of an ``nx x nx`` and an ``nu x nu`` block
    triu_x: tuple[IntArray, IntArray]
    triu_u: tuple[IntArray, IntArray]
    #: permutations giving the shifted warm start ``z[shift_z]``, ``y[shift_y]``
    shift_z: IntArray
    shift_y: IntArray

    @property
    def nx(self) -> int:
        return self.problem.nx

    @property
    def nu(self) -> int:
        return self.problem.nu

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    @property
    def n_states(self) -> int:
        """Number of state variables ``(N+1) nx`` at the front of ``z``."""
        return (self.horizon + 1) * self.nx

    @property
    def n_slack(self) -> int:
        """Number of slack variables ``N nx`` at the end of ``z`` (0 for hard state bounds)."""
        return self.problem.n_slack

    @classmethod
    def build(cls, problem: OCPDescription) -> SparseLayout:
        """Build the sparsity patterns and index maps for ``problem``."""
        nx, nu, N = problem.nx, problem.nu, problem.horizon
        nxs = (N + 1) * nx
        ns = problem.n_slack
        nz = nxs + N * nu  # states and inputs; the slacks follow
        n = nz + ns
        m = nx + N * nx + n + ns
        ar = np.arange

        # ---- constraint matrix ----
        rows: list[IntArray] = []
        cols: list[IntArray] = []
        rows.append(ar(nx))  # x_0 = x_m
        cols.append(ar(nx))
        ii, jj = np.meshgrid(ar(nx), ar(nx), indexing="ij")
        iu, ju = np.meshgrid(ar(nx), ar(nu), indexing="ij")
        a_start = sum(r.size for r in rows)
        for k in range(N):  # A_k blocks
            rows.append((nx + k * nx + ii).ravel())
            cols.append((k * nx + jj).ravel())
        b_start = sum(r.size for r in rows)
        for k in range(N):  # B_k blocks
            rows.append((nx + k * nx + iu).ravel())
            cols.append((nxs + k * nu + ju).ravel())
        neg_start = sum(r.size for r in rows)
        rows.append(nx + ar(N * nx))  # -x_{k+1}
        cols.append(nx + ar(N * nx))
        box_start = sum(r.size for r in rows)
        rows.append(nx + N * nx + ar(n))  # box rows on all of z
        cols.append(ar(n))
        if ns:
            xrow = nx + N * nx + nx + ar(ns)  # box rows of x_1..x_N
            rows.append(xrow)  # + s_k in the lower-bound row
            cols.append(nz + ar(ns))
            upper = nx + N * nx + n + ar(ns)  # x_k - s_k <= x_max
            rows.append(upper)
            cols.append(nx + ar(ns))
            rows.append(upper)
            cols.append(nz + ar(ns))
        a_pat, a_pos = _csc_with_map(rows, cols, (m, n))
        data = np.zeros(a_pat.nnz)
        data[a_pos[:a_start]] = 1.0
        data[a_pos[neg_start:box_start]] = -1.0
        data[a_pos[box_start:]] = 1.0
        if ns:
            data[a_pos[-ns:]] = -1.0  # the -s_k of the upper rows
        a_pat.data = data
        A_idx = a_pos[a_start:b_start].reshape(N, nx, nx)
        B_idx = a_pos[b_start:neg_start].reshape(N, nx, nu)

        # ---- cost matrix (upper triangle) ----
        tx = np.triu_indices(nx)
        tu = np.triu_indices(nu)
        prow: list[IntArray] = []
        pcol: list[IntArray] = []
        for k in range(N + 1):
            prow.append(k * nx + tx[0])
            pcol.append(k * nx + tx[1])
        for k in range(N):
            prow.append(nxs + k * nu + tu[0])
            pcol.append(nxs + k * nu + tu[1])
        prow.append(nz + ar(ns))  # slack diagonal
        pcol.append(nz + ar(ns))
        p_pat, p_pos = _csc_with_map(prow, pcol, (n, n))
        ntx, ntu = tx[0].size, tu[0].size
        q_idx = p_pos[: N * ntx].reshape(N, ntx)
        pt_idx = p_pos[N * ntx : (N + 1) * ntx]
        r_idx = p_pos[(N + 1) * ntx : (N + 1) * ntx + N * ntu].reshape(N, ntu)
        s_idx = p_pos[(N + 1) * ntx + N * ntu :]
        p_pat.data = np.zeros(p_pat.nnz)

        # ---- warm-start shifts: drop stage 0, repeat the last stage ----
        xs = np.minimum(ar(N + 1) + 1, N)
        us = np.minimum(ar(N) + 1, N - 1)
        ds = np.minimum(ar(N) + 1, N - 1)  # stage shift of N blocks (inputs, dynamics, slacks)
        shift_s = (ds[:, None] * nx + ar(nx)).ravel()[:ns]
        shift_z = np.concatenate([(xs[:, None] * nx + ar(nx)).ravel(), nxs + (us[:, None] * nu + ar(nu)).ravel(), nz + shift_s])
        shift_y = np.concatenate(
            [
                ar(nx),  # multiplier of x_0 = x_m: keep (it is re-estimated at once)
                nx + (ds[:, None] * nx + ar(nx)).ravel(),
                nx + N * nx + shift_z,
                nx + N * nx + n + shift_s,
            ]
        )
        layout = cls(
            problem=problem,
            n=n,
            m=m,
            P_pattern=p_pat,
            A_pattern=a_pat,
            A_idx=A_idx,
            B_idx=B_idx,
            Q_idx=q_idx,
            P_idx=pt_idx,
            R_idx=r_idx,
            S_idx=s_idx.astype(np.intp),
            triu_x=(tx[0].astype(np.intp), tx[1].astype(np.intp)),
            triu_u=(tu[0].astype(np.intp), tu[1].astype(np.intp)),
            shift_z=shift_z.astype(np.intp),
            shift_y=shift_y.astype(np.intp),
        )
        return layout

    # ---- numbers ----------------------------------------------------------------------
    def cost_data(self, P_terminal: FloatArray) -> FloatArray:
        """Values of the upper-triangular ``P`` data array for the problem's Q, R and ``P_terminal``."""
        pr = self.problem
        data = np.zeros(self.P_pattern.nnz)
        data[self.Q_idx] = pr.Q[self.triu_x]
        data[self.R_idx] = pr.R[self.triu_u]
        data[self.P_idx] = P_terminal[self.triu_x]
        if pr.soft is not None:
            data[self.S_idx] = pr.soft.quadratic
        return data

    def write_dynamics(self, Ax: FloatArray, A: FloatArray, B: FloatArray) -> None:
        """Write ``A_k`` (shape ``(nx, nx)`` or ``(N, nx, nx)``) and ``B_k`` into the ``A`` data array."""
        Ax[self.A_idx] = A
        Ax[self.B_idx] = B

    def bounds(self, x0: FloatArray, c: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bound vectors for measured state ``x0`` and offsets ``c`` ((nx,) or (N, nx))."""
        pr = self.problem
        nx, N = self.nx, self.horizon
        lo = np.empty(self.m)
        hi = np.empty(self.m)
        lo[:nx] = x0
        hi[:nx] = x0
        dyn = np.broadcast_to(-np.asarray(c), (N, nx)).ravel()
        lo[nx : nx + N * nx] = dyn
        hi[nx : nx + N * nx] = dyn
        off = nx + N * nx
        lo[off : off + nx] = -np.inf
        hi[off : off + nx] = np.inf
        lo[off + nx : off + self.n_states] = np.tile(pr.x_min, N)
        hi[off + nx : off + self.n_states] = np.tile(pr.x_max, N)
        nz = self.n_states + N * self.nu
        lo[off + self.n_states : off + nz] = np.tile(pr.u_min, N)
        hi[off + self.n_states : off + nz] = np.tile(pr.u_max, N)
        ns = self.n_slack
        if ns:
            hi[off + nx : off + self.n_states] = np.inf  # x_k + s_k >= x_min
            lo[off + nz : off + nz + ns] = 0.0  # s_k >= 0
            hi[off + nz : off + nz + ns] = np.inf
            lo[off + nz + ns :] = -np.inf  # x_k - s_k <= x_max
            hi[off + nz + ns :] = np.tile(pr.x_max, N)
        return lo, hi

    def linear_cost(self, q: FloatArray, x_ref: FloatArray, u_ref: FloatArray, P_terminal: FloatArray) -> None:
        """Write ``q`` for references ``x_ref`` (N+1, nx) and ``u_ref`` (N, nu) in place."""
        pr = self.problem
        nx, N = self.nx, self.horizon
        q[: N * nx] = -(x_ref[:N] @ pr.Q).ravel()
        q[N * nx : (N + 1) * nx] = -(P_terminal @ x_ref[N])
        nxs = self.n_states
        q[nxs : nxs + N * self.nu] = -(u_ref @ pr.R).ravel()
        if pr.soft is not None:
            q[nxs + N * self.nu :] = 0.5 * pr.soft.l1

    def stage_cost_views(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Views ``(N, nx)`` and ``(N, nu)`` of the stage parts of ``q`` (states 0..N-1, inputs), for in-place writes."""
        nx, nu, N, nxs = self.nx, self.nu, self.horizon, self.n_states
        return q[: N * nx].reshape(N, nx), q[nxs : nxs + N * nu].reshape(N, nu)

    def split(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return views ``X`` (N+1, nx) and ``U`` (N, nu) of a primal vector."""
        nxs = self.n_states
        nz = nxs + self.horizon * self.nu
        return z[:nxs].reshape(self.horizon + 1, self.nx), z[nxs:nz].reshape(self.horizon, self.nu)

    def slacks(self, z: FloatArray) -> FloatArray:
        """View ``S`` (N, nx) of the slacks of a primal vector; shape ``(0, nx)`` for hard bounds."""
        return z[self.n - self.n_slack :].reshape(-1, self.nx)
