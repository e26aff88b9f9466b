r"""Sparse QP layout of the MPC problem (states and inputs as decision variables).

The QP is OSQP's standard form

.. math::  \min_z \tfrac12 z^T P z + q^T z \quad \text{s.t.}\quad l \le A z \le u

with ``z = (x_0, ..., x_N, u_0, ..., u_{N-1}, s)``: the slacks ``s`` of the softened
constraints last (those of soft state bounds, ``N nx``, then one per row and stage of the
soft general rows).  Rows of ``A``, in this order (those of a feature only when it is used):

=============================  ====================================  ==================================
rows                           constraint                            bounds
=============================  ====================================  ==================================
``nx``                         ``x_0``                                ``l = u = x_m``
``N nx``                       ``A_k x_k + B_k u_k - x_{k+1}``        ``l = u = -(c_k + d_k)``
``(N+1) nx``                   ``x_k`` (hard) / ``x_k + s_k`` (soft)  ``[x_min, x_max]`` / ``[x_min, inf)``;
                                                                     none for ``k = 0``
``N nu``                       ``u_k``                                input bounds (for ``u_0`` intersected
                                                                     with ``u_{-1} +`` the rate limits)
``n_s``                        ``s``                                  ``[0, inf)``
``N nx`` (soft state bounds)   ``x_k - s_k``                          ``(-inf, x_max]``
``(N-1) nu`` (rate limits)     ``u_k - u_{k-1}``, ``k = 1..N-1``      ``[du_min, du_max]``
per row group, stage and row   ``E x_k + F u_k`` (+ ``s`` if soft)    ``[l, h]`` (hard) / ``[l, inf)``
(soft groups twice)            ``E x_k + F u_k - s``                  ``(-inf, h]``
``nx`` (``terminal="equality"``)  ``x_N``                             ``l = u = x_s``
=============================  ====================================  ==================================

The cost matrix holds ``C^T Q C`` on the stage states, the terminal weight on ``x_N``,
``R`` (plus the rate weight ``S`` twice, or once at the ends) on the inputs, ``-S`` between
consecutive inputs, and the quadratic slack weights; the slack penalty's l1 part is ``l1/2``
in ``q`` (OSQP minimises ``J / 2``).

The matrices are built once, with every entry of every ``A_k``, ``B_k`` block and every
upper-triangular entry of the weight blocks stored (explicit zeros included), so later
steps change values only: the index maps below say where each block lives in the CSC
``data`` arrays, and OSQP refactorises without a new setup.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["OCPDescription", "RowGroupLayout", "SparseLayout"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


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
    def soft(self) -> Any:
        """Softening of the state bounds (None: hard)."""
        ...

    @property
    def du_weight(self) -> FloatArray | None:
        """Rate weight S."""
        ...

    @property
    def du_min(self) -> FloatArray | None:
        """Lower rate limits."""
        ...

    @property
    def du_max(self) -> FloatArray | None:
        """Upper rate limits."""
        ...

    @property
    def terminal_equality(self) -> bool:
        """``x_N = x_s``."""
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
    def Q(self) -> FloatArray:
        """Stage output weight."""
        ...

    @property
    def R(self) -> FloatArray:
        """Stage input weight."""
        ...

    @property
    def C(self) -> FloatArray:
        """Output matrix ``(ny, nx)``."""
        ...

    @property
    def state_weight(self) -> FloatArray:
        """``C^T Q C``."""
        ...

    @property
    def n_state_slack(self) -> int:
        """Slacks of soft state bounds."""
        ...

    @property
    def n_slack(self) -> int:
        """All slacks."""
        ...

    @property
    def row_groups(self) -> Sequence[Any]:
        """Groups of general rows (``E``, ``F``, ``lower``, ``upper``, ``stages``, ``soft``, ``m``)."""
        ...

    def slack_weights(self) -> tuple[FloatArray, FloatArray]:
        """``(l1, quadratic)`` per slack."""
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
class RowGroupLayout:
    """Where a group of general rows lives: its rows of ``A`` (lower-side block, and upper-side block if soft) and slacks."""

    rows: IntArray  # (S, m): rows of E x_k + F u_k (+ s) per stage
    upper_rows: IntArray | None  # (S, m): rows of E x_k + F u_k - s (soft only)
    slacks: IntArray | None  # (S, m): slack variables (soft only)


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
    #: data positions in ``P`` (upper triangle): stage blocks ``(N, nt)``, terminal ``(nt,)``, input blocks ``(N, ntu)``
    Q_idx: IntArray
    P_idx: IntArray
    R_idx: IntArray
    #: data positions in ``P`` of the slack diagonal ``(n_s,)`` (empty without soft constraints)
    S_idx: IntArray
    #: data positions in ``P`` of the blocks between ``u_k`` and ``u_{k+1}``, ``(N-1, nu, nu)`` (rate weight only)
    rate_idx: IntArray
    #: data positions in ``P`` of the blocks between ``x_k`` and ``u_k``, ``(N, nx, nu)`` (``curvature`` layouts only)
    XU_idx: IntArray
    #: row/column index pairs of the upper triangles of an ``nx x nx`` and an ``nu x nu`` block
    triu_x: tuple[IntArray, IntArray]
    triu_u: tuple[IntArray, IntArray]
    #: permutations giving the shifted warm start ``z[shift_z]``, ``y[shift_y]``
    shift_z: IntArray
    shift_y: IntArray
    #: first rows of the rate-limit block and of the terminal block (``-1`` when absent)
    rate_row: int
    terminal_row: int
    groups: tuple[RowGroupLayout, ...]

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
        """Number of slack variables at the end of ``z`` (0 without soft constraints)."""
        return self.problem.n_slack

    @classmethod
    def build(cls, problem: OCPDescription, *, curvature: bool = False) -> SparseLayout:
        """Build the sparsity patterns and index maps for ``problem``.

        With ``curvature`` the cost matrix also has the ``(x_k, u_k)`` blocks, for the
        Hessian of the dynamics' Lagrangian (exact-Hessian SQP).
        """
        nx, nu, N = problem.nx, problem.nu, problem.horizon
        nxs = (N + 1) * nx
        ns_x = problem.n_state_slack
        ns = problem.n_slack
        nz = nxs + N * nu  # states and inputs; the slacks follow
        n = nz + ns
        ar = np.arange
        groups = [g for g in problem.row_groups]
        rate_rows = (N - 1) * nu if problem.du_min is not None else 0
        equality = problem.terminal_equality

        # ---- constraint matrix: rows in the order of the module docstring ----
        rows: list[IntArray] = []
        cols: list[IntArray] = []
        vals: list[FloatArray] = []

        def add(r: IntArray, c: IntArray, v: float | FloatArray) -> None:
            rows.append(np.asarray(r, dtype=np.intp).ravel())
            cols.append(np.asarray(c, dtype=np.intp).ravel())
            vals.append(np.broadcast_to(np.asarray(v, dtype=np.float64), rows[-1].shape).ravel())

        add(ar(nx), ar(nx), 1.0)  # x_0 = x_m
        ii, jj = np.meshgrid(ar(nx), ar(nx), indexing="ij")
        iu, ju = np.meshgrid(ar(nx), ar(nu), indexing="ij")
        a_start = sum(r.size for r in rows)
        for k in range(N):  # A_k blocks
            add(nx + k * nx + ii, k * nx + jj, 0.0)
        b_start = sum(r.size for r in rows)
        for k in range(N):  # B_k blocks
            add(nx + k * nx + iu, nxs + k * nu + ju, 0.0)
        b_end = sum(r.size for r in rows)
        add(nx + ar(N * nx), nx + ar(N * nx), -1.0)  # -x_{k+1}
        box = nx + N * nx
        add(box + ar(n), ar(n), 1.0)  # box rows on all of z
        row = box + n
        if ns_x:
            add(box + nx + ar(ns_x), nz + ar(ns_x), 1.0)  # + s_k in the lower-bound row of x_1..x_N
            upper = row + ar(ns_x)  # x_k - s_k <= x_max
            add(upper, nx + ar(ns_x), 1.0)
            add(upper, nz + ar(ns_x), -1.0)
            row += ns_x
        rate_row = row if rate_rows else -1
        if rate_rows:
            r = row + ar(rate_rows)
            add(r, nxs + nu + ar(rate_rows), 1.0)  # u_k, k = 1..N-1
            add(r, nxs + ar(rate_rows), -1.0)  # - u_{k-1}
            row += rate_rows
        layouts = []
        slack = nz + ns_x
        for g in groups:
            S, m = len(g.stages), g.m
            g_rows = (row + ar(S * m)).reshape(S, m)
            row += S * m
            g_upper = g_slacks = None
            if g.soft:
                g_upper = (row + ar(S * m)).reshape(S, m)
                row += S * m
                g_slacks = (slack + ar(S * m)).reshape(S, m)
                slack += S * m
            for j, k in enumerate(g.stages):
                for target in (g_rows,) if g_upper is None else (g_rows, g_upper):
                    rr = np.repeat(target[j], nx)
                    add(rr, np.tile(k * nx + ar(nx), m), np.asarray(g.E).ravel())
                    if g.uses_input:
                        add(np.repeat(target[j], nu), np.tile(nxs + k * nu + ar(nu), m), np.asarray(g.F).ravel())
                if g_upper is not None and g_slacks is not None:
                    add(g_rows[j], g_slacks[j], 1.0)
                    add(g_upper[j], g_slacks[j], -1.0)
            layouts.append(RowGroupLayout(rows=g_rows, upper_rows=g_upper, slacks=g_slacks))
        terminal_row = row if equality else -1
        if equality:
            add(row + ar(nx), N * nx + ar(nx), 1.0)
            row += nx
        m_rows = row
        a_pat, a_pos = _csc_with_map(rows, cols, (m_rows, n))
        data = np.zeros(a_pat.nnz)
        data[a_pos] = np.concatenate(vals)
        a_pat.data = data
        A_idx = a_pos[a_start:b_start].reshape(N, nx, nx)
        B_idx = a_pos[b_start:b_end].reshape(N, nx, nu)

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
        n_rate = (N - 1) * nu * nu if problem.du_weight is not None else 0
        if n_rate:
            ri, rj = np.meshgrid(ar(nu), ar(nu), indexing="ij")
            for k in range(N - 1):  # (u_k, u_{k+1}) blocks: above the diagonal
                prow.append((nxs + k * nu + ri).ravel())
                pcol.append((nxs + (k + 1) * nu + rj).ravel())
        n_cross = N * nx * nu if curvature else 0
        if n_cross:
            ci, cj = np.meshgrid(ar(nx), ar(nu), indexing="ij")
            for k in range(N):  # (x_k, u_k) blocks: x columns come first, so the rows are the states
                prow.append((k * nx + ci).ravel())
                pcol.append((nxs + k * nu + cj).ravel())
        p_pat, p_pos = _csc_with_map(prow, pcol, (n, n))
        ntx, ntu = tx[0].size, tu[0].size
        o = 0
        q_idx = p_pos[: N * ntx].reshape(N, ntx)
        o = N * ntx
        pt_idx = p_pos[o : o + ntx]
        o += ntx
        r_idx = p_pos[o : o + N * ntu].reshape(N, ntu)
        o += N * ntu
        s_idx = p_pos[o : o + ns]
        o += ns
        rate_idx = p_pos[o : o + n_rate].reshape(max(N - 1, 0) if n_rate else 0, nu, nu)
        o += n_rate
        xu_idx = p_pos[o : o + n_cross].reshape(N if n_cross else 0, nx, nu)
        p_pat.data = np.zeros(p_pat.nnz)

        # ---- warm-start shifts: drop stage 0, repeat the last stage ----
        xs = np.minimum(ar(N + 1) + 1, N)
        us = np.minimum(ar(N) + 1, N - 1)
        ds = np.minimum(ar(N) + 1, N - 1)  # stage shift of N blocks (inputs, dynamics, slacks)
        shift_s = [(ds[:, None] * nx + ar(nx)).ravel()[:ns_x]]
        for lay in layouts:
            if lay.slacks is not None:
                S = lay.slacks.shape[0]
                shift_s.append(lay.slacks[np.minimum(ar(S) + 1, S - 1)].ravel() - nz)
        shift_slack = np.concatenate(shift_s)
        shift_z = np.concatenate(
            [(xs[:, None] * nx + ar(nx)).ravel(), nxs + (us[:, None] * nu + ar(nu)).ravel(), nz + shift_slack]
        )
        y_parts = [
            ar(nx),  # multiplier of x_0 = x_m: keep (it is re-estimated at once)
            nx + (ds[:, None] * nx + ar(nx)).ravel(),
            box + shift_z,
            box + n + shift_s[0],
        ]
        if rate_rows:
            rs = np.minimum(ar(N - 1) + 1, N - 2) if N > 1 else ar(0)
            y_parts.append(rate_row + (rs[:, None] * nu + ar(nu)).ravel())
        for lay in layouts:
            S = lay.rows.shape[0]
            nxt = np.minimum(ar(S) + 1, S - 1)
            y_parts.append(lay.rows[nxt].ravel())
            if lay.upper_rows is not None:
                y_parts.append(lay.upper_rows[nxt].ravel())
        if equality:
            y_parts.append(terminal_row + ar(nx))
        shift_y = np.concatenate(y_parts)
        return cls(
            problem=problem,
            n=n,
            m=m_rows,
            P_pattern=p_pat,
            A_pattern=a_pat,
            A_idx=A_idx,
            B_idx=B_idx,
            Q_idx=q_idx,
            P_idx=pt_idx,
            R_idx=r_idx,
            S_idx=s_idx.astype(np.intp),
            rate_idx=rate_idx.astype(np.intp),
            XU_idx=xu_idx.astype(np.intp),
            triu_x=(tx[0].astype(np.intp), tx[1].astype(np.intp)),
            triu_u=(tu[0].astype(np.intp), tu[1].astype(np.intp)),
            shift_z=shift_z.astype(np.intp),
            shift_y=shift_y.astype(np.intp),
            rate_row=rate_row,
            terminal_row=terminal_row,
            groups=tuple(layouts),
        )

    # ---- numbers ----------------------------------------------------------------------
    def input_blocks(self, R: FloatArray, S: FloatArray | None, with_prev: bool) -> FloatArray:
        """The diagonal input blocks ``(N, nu, nu)``: ``R`` plus the rate weight of the terms ``u_k`` is in.

        ``u_k`` is in the rate terms of stages ``k`` (if ``k >= 1``, or with a known
        ``u_{-1}``: ``with_prev``) and ``k + 1`` (if ``k <= N - 2``).
        """
        N = self.horizon
        blocks = np.broadcast_to(R, (N, self.nu, self.nu)).copy()
        if S is not None:
            count = np.ones(N)
            count[-1] = 0.0
            count[1:] += 1.0
            if with_prev:
                count[0] += 1.0
            blocks += count[:, None, None] * S
        return blocks

    def cost_data(self, P_terminal: FloatArray, *, with_prev: bool = False) -> FloatArray:
        """Values of the upper-triangular ``P`` data array for the problem's weights and ``P_terminal``."""
        pr = self.problem
        data = np.zeros(self.P_pattern.nnz)
        data[self.Q_idx] = pr.state_weight[self.triu_x]
        if pr.du_weight is None:
            data[self.R_idx] = pr.R[self.triu_u]
        else:
            blocks = self.input_blocks(pr.R, pr.du_weight, with_prev)
            data[self.R_idx] = blocks[:, self.triu_u[0], self.triu_u[1]]
            data[self.rate_idx] = -pr.du_weight
        data[self.P_idx] = P_terminal[self.triu_x]
        if self.n_slack:
            data[self.S_idx] = pr.slack_weights()[1]
        return data

    def write_dynamics(self, Ax: FloatArray, A: FloatArray, B: FloatArray) -> None:
        """Write ``A_k`` (shape ``(nx, nx)`` or ``(N, nx, nx)``) and ``B_k`` into the ``A`` data array."""
        Ax[self.A_idx] = A
        Ax[self.B_idx] = B

    def bounds(
        self, x0: FloatArray, c: FloatArray, *, x_terminal: FloatArray | None = None, u_prev: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Bound vectors ``l, u`` for the measured state ``x0``, offsets ``c`` ((nx,) or (N, nx)), ``x_s`` and ``u_{-1}``."""
        pr = self.problem
        nx, nu, N = self.nx, self.nu, self.horizon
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
        nz = self.n_states + N * nu
        lo[off + self.n_states : off + nz] = np.tile(pr.u_min, N)
        hi[off + self.n_states : off + nz] = np.tile(pr.u_max, N)
        u0 = slice(off + self.n_states, off + self.n_states + nu)
        if u_prev is not None and pr.du_min is not None and pr.du_max is not None:
            lo[u0], hi[u0] = self.first_input_bounds(u_prev)[:2]
        ns, ns_x = self.n_slack, pr.n_state_slack
        lo[off + nz : off + nz + ns] = 0.0  # s >= 0
        hi[off + nz : off + nz + ns] = np.inf
        row = off + self.n
        if ns_x:
            hi[off + nx : off + self.n_states] = np.inf  # x_k + s_k >= x_min
            lo[row : row + ns_x] = -np.inf  # x_k - s_k <= x_max
            hi[row : row + ns_x] = np.tile(pr.x_max, N)
        if self.rate_row >= 0 and pr.du_min is not None and pr.du_max is not None:
            r = slice(self.rate_row, self.rate_row + (N - 1) * nu)
            lo[r] = np.tile(pr.du_min, N - 1)
            hi[r] = np.tile(pr.du_max, N - 1)
        for g, lay in zip(pr.row_groups, self.groups, strict=True):
            S = lay.rows.shape[0]
            if lay.upper_rows is None:
                lo[lay.rows] = np.broadcast_to(g.lower, (S, g.m))
                hi[lay.rows] = np.broadcast_to(g.upper, (S, g.m))
            else:
                lo[lay.rows] = np.broadcast_to(g.lower, (S, g.m))
                hi[lay.rows] = np.inf
                lo[lay.upper_rows] = -np.inf
                hi[lay.upper_rows] = np.broadcast_to(g.upper, (S, g.m))
        if self.terminal_row >= 0:
            xt = np.zeros(nx) if x_terminal is None else x_terminal
            lo[self.terminal_row : self.terminal_row + nx] = xt
            hi[self.terminal_row : self.terminal_row + nx] = xt
        return lo, hi

    def first_input_bounds(self, u_prev: FloatArray) -> tuple[FloatArray, FloatArray, bool]:
        """Bounds of ``u_0``: the input box intersected with ``u_{-1} + [du_min, du_max]``; True if they conflict.

        Where the two cannot both hold (the bounds changed online) the input bound wins: the
        nearest end of the input box is taken.
        """
        pr = self.problem
        assert pr.du_min is not None and pr.du_max is not None
        lo = np.maximum(pr.u_min, u_prev + pr.du_min)
        hi = np.minimum(pr.u_max, u_prev + pr.du_max)
        bad = lo > hi
        if bad.any():
            near = np.clip(u_prev, pr.u_min, pr.u_max)
            lo = np.where(bad, near, lo)
            hi = np.where(bad, near, hi)
            return lo, hi, True
        return lo, hi, False

    def linear_cost(
        self,
        q: FloatArray,
        y_ref: FloatArray,
        u_ref: FloatArray,
        P_terminal: FloatArray,
        *,
        x_terminal: FloatArray | None = None,
        u_prev: FloatArray | None = None,
    ) -> None:
        """Write ``q`` for references ``y_ref`` (N+1, ny), ``u_ref`` (N, nu), the terminal target and ``u_{-1}``, in place."""
        pr = self.problem
        nx, N = self.nx, self.horizon
        W = pr.Q if pr.state_weight is pr.Q else pr.Q @ pr.C  # -C^T Q y in the stage rows
        q[: N * nx] = -(y_ref[:N] @ W).ravel()
        xt = (y_ref[N] if y_ref.shape[1] == nx else np.zeros(nx)) if x_terminal is None else x_terminal
        q[N * nx : (N + 1) * nx] = -(P_terminal @ xt)
        nxs = self.n_states
        qu = q[nxs : nxs + N * self.nu]
        qu[:] = -(u_ref @ pr.R).ravel()
        if pr.du_weight is not None and u_prev is not None:
            qu[: self.nu] -= pr.du_weight @ u_prev
        if self.n_slack:
            q[nxs + N * self.nu :] = 0.5 * pr.slack_weights()[0]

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
        """View of all slacks of a primal vector, shape ``(n_slack,)``."""
        return z[self.n - self.n_slack :]

    def state_slacks(self, z: FloatArray) -> FloatArray:
        """View ``(N, nx)`` of the slacks of soft state bounds; shape ``(0, nx)`` for hard bounds."""
        nz = self.n_states + self.horizon * self.nu
        return z[nz : nz + self.problem.n_state_slack].reshape(-1, self.nx)
