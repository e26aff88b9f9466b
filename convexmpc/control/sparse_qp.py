r"""The MPC problem written into the sparse QP: set up once, numbers written every step.

:class:`SparseMPCQP` owns the QP data arrays of the layout
(:class:`~convexmpc.qp.sparse.SparseLayout`), the OSQP solver object and the bookkeeping
of what changed.  A controller writes the numbers of a step through its methods

- :meth:`~SparseMPCQP.set_state`: the measured state, into the bounds ``l = u = x_m``;
- :meth:`~SparseMPCQP.set_references`: the references (outputs, inputs, terminal target,
  last applied input), into the linear cost ``q`` and the bounds of ``x_N`` and ``u_0``;
- :meth:`~SparseMPCQP.set_dynamics`, :meth:`~SparseMPCQP.set_disturbance`: ``A_k, B_k``
  into the matrix values, ``c_k + d_k`` into the bounds;
- :meth:`~SparseMPCQP.set_terminal`: the terminal weight into the cost matrix and ``q``;
- :meth:`~SparseMPCQP.set_problem`: new weights or bounds of the same structure (online);
- :meth:`~SparseMPCQP.set_curvature`: the Hessian of the dynamics' Lagrangian, convexified
  per stage (exact-Hessian SQP; a QP set up with ``curvature=True``);

then :meth:`~SparseMPCQP.flush` sends what changed to OSQP (vectors first, then matrix
values: one refactorisation), :meth:`~SparseMPCQP.warm_start` sets the start of the next
solve, and :meth:`~SparseMPCQP.solve` solves (refined by the exact path,
:func:`~convexmpc.qp.refine.solve_exact`, when OSQP gives no polished solution, see
:class:`~convexmpc.qp.osqp_backend.OSQPSettings`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf

from convexmpc.control.problem import MPCProblem, References
from convexmpc.qp.osqp_backend import OSQPBackend, OSQPSettings
from convexmpc.qp.refine import solve_exact
from convexmpc.qp.result import QPResult
from convexmpc.qp.scaling import Backend, ScaledBackend
from convexmpc.qp.sparse import SparseLayout

__all__ = ["Multipliers", "QPData", "SparseMPCQP"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class QPData:
    """The QP as OSQP holds it: ``min 1/2 z'Pz + q'z  s.t.  l <= A z <= u`` (copies).

    ``P`` is upper triangular (CSC), as OSQP takes it; the cost ``J`` of the MPC is twice
    this objective plus a constant.
    """

    P: sp.csc_matrix
    q: FloatArray
    A: sp.csc_matrix
    l: FloatArray
    u: FloatArray


@dataclass(frozen=True, eq=False)
class Multipliers:
    """Lagrange multipliers of a QP solution, scaled to the MPC cost.

    With ``L = J + λ_0ᵀ(x_0 - x_m) + Σ λ_{k+1}ᵀ(A_k x_k + B_k u_k + c_k - x_{k+1}) + νᵀ z``
    at a converged SQP point these are the multipliers of the nonlinear program.

    Attributes
    ----------
    initial : ndarray, shape (nx,)
        Of ``x_0 = x_m``.
    dynamics : ndarray, shape (N, nx)
        Of ``A_k x_k + B_k u_k + c_k - x_{k+1} = 0``.
    states : ndarray, shape (N+1, nx)
        Of the state bounds (positive: upper bound active, negative: lower).
    inputs : ndarray, shape (N, nu)
        Of the input bounds.
    """

    initial: FloatArray
    dynamics: FloatArray
    states: FloatArray
    inputs: FloatArray


class SparseMPCQP:
    """One sparse MPC QP with a fixed pattern, its numbers updated in place.

    Parameters
    ----------
    problem
        Dimensions, weights, bounds, constraints and softening.
    A, B, c
        Dynamics to set the QP up with: ``(nx, nx)``/``(nx, nu)``/``(nx,)`` for every stage, or
        one per stage (leading axis ``N``).
    P_terminal
        Terminal weight to set up with (symmetric PSD, checked by the problem).
    settings
        OSQP settings.
    curvature
        Reserve the ``(x_k, u_k)`` blocks of the cost matrix for :meth:`set_curvature`.

    Notes
    -----
    The OSQP backend equilibrates the data (OSQP's Ruiz scaling): a QP whose matrices never
    change keeps the equilibration of these setup data; one whose dynamics are written every
    step keeps the equilibration of its first update while the largest entry of each
    equilibrated matrix stays between a tenth of the smaller and ten times the larger of 1 and
    its size then (``OSQPSettings.keep_equilibration``).
    """

    def __init__(
        self,
        problem: MPCProblem,
        A: FloatArray,
        B: FloatArray,
        c: FloatArray,
        P_terminal: FloatArray,
        settings: OSQPSettings,
        *,
        curvature: bool = False,
        scale: tuple[FloatArray, FloatArray] | None = None,
    ) -> None:
        self.problem = problem
        self.settings = settings
        self.scale = scale
        self.layout = layout = SparseLayout.build(problem, curvature=curvature)
        self._Pc: FloatArray | None = None  # convexified curvature, added to the cost matrix's values
        self._qc: FloatArray | None = None  # and its linear term
        #: the last curvature in the QP, the stage block it was convexified against, and how
        #: many times it has been shifted since it was evaluated (see shift_curvature)
        self._curv_last: tuple[FloatArray, FloatArray, int] | None = None
        #: where set_curvature's stage blocks go in the cost matrix's values (empty without curvature)
        self._curv_dst, self._curv_src = _curvature_scatter(layout) if curvature else (np.zeros(0, np.intp), np.zeros(0, np.intp))
        nx, nu, N = problem.nx, problem.nu, problem.horizon
        self._Ax = layout.A_pattern.data.copy()
        layout.write_dynamics(self._Ax, A, B)
        self._c = np.array(np.broadcast_to(c, (N, nx)))
        self._d = np.zeros(nx)
        self._d_preview: FloatArray | None = None  # measured disturbance over the horizon (N, nx)
        self._P_terminal = problem.check_terminal(P_terminal)
        self._Px = layout.cost_data(self._P_terminal)
        self._q = np.zeros(layout.n)
        # the slacks' penalty (constant) and zero references; constant references later go through the views
        layout.linear_cost(self._q, np.zeros((N + 1, problem.ny)), np.zeros((N, nu)), self._P_terminal)
        self._q_stage_x, self._q_stage_u = layout.stage_cost_views(self._q)
        x_guess = np.clip(np.zeros(nx), problem.x_min, problem.x_max)
        self._l, self._u = layout.bounds(x_guess, self._c)
        pat = layout.P_pattern
        cols = np.repeat(np.arange(pat.shape[1]), np.diff(pat.indptr))
        self._diag_pos = np.flatnonzero(pat.indices == cols)  # data positions of P's diagonal, by column
        self._refs = References(np.zeros((N + 1, problem.ny)), np.zeros((N, nu)), np.zeros(nx), None, True)
        self._with_prev = False  # the cost matrix holds the rate term of stage 0
        self.rate_conflict = False
        self._stage_weights()
        self._cost_const = 0.0
        self._cost_const_stages = 0.0
        self._pending_start: tuple[FloatArray, FloatArray] | None = None
        self._damped = False
        self._damped_data: tuple[FloatArray, FloatArray] | None = None  # (Px, q) in the solver while damped
        self._q_dirty = True  # q to be sent
        self._q_refs_dirty = True  # the references' part of q to be written first
        self._qN_dirty = True
        self._lu_dirty = self._Px_dirty = self._Ax_dirty = False
        # the split of a primal vector (plain ints: split() runs on every step)
        self._nxs = layout.n_states
        self._nz = self._nxs + N * nu
        self._shape_x = (N + 1, nx)
        self._shape_u = (N, nu)
        self._setup_solver()

    def _setup_solver(self) -> None:
        """Set the solver up with the QP as written (OSQP here; the condensed form overrides it)."""
        layout = self.layout
        A_mat = layout.A_pattern.copy()
        A_mat.data = self._Ax.copy()
        P_mat = layout.P_pattern.copy()
        P_mat.data = self._Px.copy()
        self._backend: Backend
        scale, settings = self.scale, self.settings
        if scale is None:
            self._backend = OSQPBackend(P_mat, self._q, A_mat, self._l, self._u, settings)
        else:  # solve in scaled variables (convexmpc.qp.scaling); slacks keep their units
            pr = self.problem
            d = np.ones(layout.n)
            d[: layout.n_states] = np.tile(scale[0], pr.horizon + 1)
            d[layout.n_states : layout.n_states + pr.horizon * pr.nu] = np.tile(scale[1], pr.horizon)
            self._backend = ScaledBackend(
                lambda P_, q_, A_, l_, u_: OSQPBackend(P_, q_, A_, l_, u_, settings), P_mat, self._q, A_mat, self._l, self._u, d
            )

    def _stage_weights(self) -> None:
        pr = self.problem
        #: -C^T Q as it multiplies an output reference in q (Q itself when every state is tracked)
        self._Wq = pr.Q if pr.identity_outputs else pr.Q @ pr.C
        #: the stage cost block diag(C^T Q C, R) that set_curvature convexifies the curvature against
        #: (a new array whenever the weights change: shift_curvature tells them apart by identity)
        n = pr.nx + pr.nu
        self._stage_block = np.zeros((n, n))
        self._stage_block[: pr.nx, : pr.nx] = pr.state_weight
        self._stage_block[pr.nx :, pr.nx :] = pr.R
        self._stage_block = 0.5 * (self._stage_block + self._stage_block.T)  # C^T Q C is symmetric only to rounding

    # ---- what a step writes --------------------------------------------------------------
    @property
    def terminal_weight(self) -> FloatArray:
        """The terminal weight in the QP (read-only view; :meth:`set_terminal` replaces it)."""
        return self._P_terminal

    @property
    def disturbance(self) -> FloatArray:
        """The additive disturbance ``d`` of the dynamics rows (a copy; without the measured preview)."""
        return self._d.copy()

    @property
    def references(self) -> References:
        """The references in the QP."""
        return self._refs

    def set_references(self, refs: References) -> None:
        """The references of this step (see :class:`~convexmpc.control.problem.References`)."""
        pr = self.problem
        old = self._refs
        self._refs = refs
        self._q_dirty = self._q_refs_dirty = True
        if pr.terminal_equality:
            self._lu_dirty = True
        prev_changed = (old.u_prev is None) != (refs.u_prev is None) or (
            refs.u_prev is not None and old.u_prev is not None and not np.array_equal(refs.u_prev, old.u_prev)
        )
        if prev_changed and (pr.du_weight is not None or pr.rate_limited):
            self._write_first_input()

    def _write_first_input(self) -> None:
        """The rate terms of stage 0: the ``u_0`` block of the cost matrix and ``u_0``'s bounds."""
        pr = self.problem
        lay = self.layout
        u_prev = self._refs.u_prev
        if pr.du_weight is not None and (u_prev is not None) != self._with_prev:
            self._with_prev = u_prev is not None
            block = lay.input_blocks(pr.R, pr.du_weight, self._with_prev)[0]
            self._Px[lay.R_idx[0]] = block[lay.triu_u]
            self._Px_dirty = True
        if pr.rate_limited:
            nu = pr.nu
            off = pr.nx + pr.horizon * pr.nx + lay.n_states
            if u_prev is None:
                lo, hi, conflict = pr.u_min, pr.u_max, False
            else:
                lo, hi, conflict = lay.first_input_bounds(u_prev)
            self._l[off : off + nu] = lo
            self._u[off : off + nu] = hi
            self.rate_conflict = conflict
            self._lu_dirty = True

    def set_state(self, x: FloatArray) -> None:
        """The measured state ``x_0 = x``."""
        nx = self.problem.nx
        self._l[:nx] = x
        self._u[:nx] = x
        self._lu_dirty = True

    def set_dynamics(self, A: FloatArray, B: FloatArray, c: FloatArray | None) -> None:
        """``A_k``, ``B_k`` (one for all stages or one per stage) and offsets ``c_k`` (None keeps them)."""
        self.layout.write_dynamics(self._Ax, A, B)
        self._Ax_dirty = True
        self._write_offsets(c)

    def set_offsets(self, c: FloatArray) -> None:
        """New offsets ``c_k`` ``(N, nx)`` of the dynamics rows, the matrices kept (no refactorisation)."""
        self._write_offsets(c)

    def set_disturbance(self, d: FloatArray, preview: FloatArray | None = None) -> None:
        """Predict with ``x_{k+1} = A_k x_k + B_k u_k + c_k + d + d_k`` (``d``: the offset-free estimate, ``d_k``: measured)."""
        self._d = d
        self._d_preview = preview
        self._write_offsets(None)

    def set_measured_disturbance(self, preview: FloatArray | None) -> None:
        """The measured disturbance ``d_k`` over the horizon, ``(N, nx)`` (None: none)."""
        if preview is None and self._d_preview is None:
            return
        self._d_preview = preview
        self._write_offsets(None)

    def set_terminal(self, P: FloatArray) -> None:
        """A new terminal weight (values of the ``P`` matrix and the terminal part of ``q``)."""
        self._P_terminal = P
        self._Px[self.layout.P_idx] = P[self.layout.triu_x]
        self._Px_dirty = True
        self._qN_dirty = True

    def set_problem(self, problem: MPCProblem) -> None:
        """New weights and bounds of the same structure (online): written into the QP, the warm start kept.

        The caller checks that the structure (dimensions, horizon, which features are used)
        is the same.
        """
        self.problem = problem
        lay = self.layout
        object.__setattr__(lay, "problem", problem)
        self._stage_weights()
        self._Px = lay.cost_data(self._P_terminal, with_prev=self._with_prev)
        self._Px_dirty = True
        x0 = self._l[: problem.nx].copy()
        self._l, self._u = lay.bounds(x0, self._c, x_terminal=self._refs.x_terminal, u_prev=self._refs.u_prev)
        self._write_offsets(None)
        if problem.rate_limited and self._refs.u_prev is not None:
            self.rate_conflict = lay.first_input_bounds(self._refs.u_prev)[2]
        self._q_dirty = self._q_refs_dirty = True

    def _write_offsets(self, c: FloatArray | None) -> None:
        nx, N = self.problem.nx, self.problem.horizon
        if c is not None:
            self._c[:] = c
        dyn = self._c + self._d if self._d_preview is None else self._c + self._d + self._d_preview
        flat = dyn.reshape(-1)
        self._l[nx : nx + N * nx] = -flat
        self._u[nx : nx + N * nx] = -flat
        self._lu_dirty = True

    # ---- sending, starting, solving ---------------------------------------------------------
    def flush(self) -> None:
        """Send the changed numbers to OSQP (vectors, then matrix values: one refactorisation)."""
        self._write_vectors()
        lu = self._lu_dirty
        undamps = self._damped and (self._q_dirty or self._Px_dirty)  # the undamped P and q replace the damped ones
        if undamps:  # together
            self._q_dirty = self._Px_dirty = True
        if self._q_dirty or lu or self._Px_dirty or self._Ax_dirty:
            self._backend.update(
                q=self._q_sent() if self._q_dirty else None,
                l=self._l if lu else None,
                u=self._u if lu else None,
                Px=self._P_sent() if self._Px_dirty else None,
                Ax=self._Ax if self._Ax_dirty else None,
            )
            if undamps:
                self._damped = False
                self._damped_data = None
        self._q_dirty = self._qN_dirty = self._lu_dirty = self._Px_dirty = self._Ax_dirty = False

    def _write_vectors(self) -> None:
        """Write the references and the terminal target into ``q`` (and ``l, u``), marking what changed."""
        pr = self.problem
        N, nx = pr.horizon, pr.nx
        refs = self._refs
        if self._q_refs_dirty:  # references (or weights) changed: the whole linear cost
            yr, ur = refs.y, refs.u
            # constant of the cost (stage part), to report the MPC objective from OSQP's
            if refs.constant:  # one vector each, held over the horizon: write -C^T Q y_r, -R u_r into views of q
                y0, u0r = yr[0], ur[0]
                qx, qu = self._Wq.T @ y0 if self._Wq is not pr.Q else pr.Q @ y0, pr.R @ u0r
                self._q_stage_x[:] = -qx
                self._q_stage_u[:] = -qu
                qy = qx if self._Wq is pr.Q else pr.Q @ y0
                self._cost_const_stages = N * float(y0 @ qy + u0r @ qu)
                if pr.du_weight is not None and refs.u_prev is not None:
                    self._q_stage_u[0] -= pr.du_weight @ refs.u_prev
            else:
                self.layout.linear_cost(self._q, yr, ur, self._P_terminal, x_terminal=refs.x_terminal, u_prev=refs.u_prev)
                self._cost_const_stages = float(((yr[:N] @ pr.Q) * yr[:N]).sum() + ((ur @ pr.R) * ur).sum())
            if pr.du_weight is not None and refs.u_prev is not None:
                self._cost_const_stages += float(refs.u_prev @ pr.du_weight @ refs.u_prev)
            self._q_refs_dirty = False
            self._qN_dirty = True
        if self._qN_dirty:  # terminal weight (or references) changed: the terminal block only
            xN = refs.x_terminal
            pxN = self._P_terminal @ xN
            self._q[N * nx : (N + 1) * nx] = -pxN
            self._cost_const = self._cost_const_stages + float(xN @ pxN)
            self._q_dirty = True
            if self.layout.terminal_row >= 0:
                t = self.layout.terminal_row
                self._l[t : t + nx] = xN
                self._u[t : t + nx] = xN
                self._lu_dirty = True
        self._qN_dirty = False

    def _P_sent(self) -> FloatArray:
        """The cost matrix's values with the curvature (what the solver holds undamped)."""
        return self._Px if self._Pc is None else self._Px + self._Pc

    def _q_sent(self) -> FloatArray:
        return self._q if self._qc is None else self._q + self._qc

    def set_curvature(self, H: FloatArray, z_bar: FloatArray) -> FloatArray:
        r"""Add the stage Hessians ``H`` of the dynamics' Lagrangian around ``z_bar``, convexified.

        ``H`` has shape ``(N, nx+nu, nx+nu)`` (in the solver's units: half the MPC cost's),
        ``z_bar`` is the primal point of the linearisation.  The QP's objective gains
        ``1/2 (w - w_bar)^T H_k (w - w_bar)`` per stage, ``w = (x_k, u_k)``, after making
        each stage's Hessian of the Lagrangian positive semidefinite: the block
        ``M_k = diag(C^T Q C, R) + H_k`` (its input block alone at ``k = 0``, where ``x_0``
        is fixed) has its eigenvalues below ``1e-8 max(1, |lambda|_max)`` raised to that
        floor, and ``M_k`` is replaced by the result.  The rest of the cost matrix
        (terminal weight, rate terms, slacks) is PSD on its own, so the QP stays convex.
        """
        nx = self.problem.nx
        base = self._stage_block
        H = 0.5 * (H + np.swapaxes(H, -1, -2))  # a model's Hessians may be symmetric only to rounding (or not at all)
        M = base + H
        M[0, :nx, :] = 0.0
        M[0, :, :nx] = 0.0
        M[0, nx:, nx:] = base[nx:, nx:] + H[0, nx:, nx:]
        clipped = False
        if not _above_floor(M, nx):
            lam, V = np.linalg.eigh(M)
            floor = 1e-8 * np.maximum(1.0, np.abs(lam).max(axis=-1, keepdims=True))
            if (lam < floor).any():
                M = (V * np.maximum(lam, floor)[:, None, :]) @ np.swapaxes(V, -1, -2)
                clipped = True
        M[0, :nx, :] = base[:nx, :]  # stage 0: only the input block is curved (x_0 is fixed)
        M[0, nx:, :nx] = 0.0
        C = M - base  # the curvature as the QP adds it
        if clipped:  # the eigendecomposition's product is symmetric only to rounding (else C is exactly)
            C = 0.5 * (C + np.swapaxes(C, -1, -2))
        self._write_curvature(C, z_bar)
        self._curv_last = (C, base, 0)
        return C

    def shift_curvature(self, z_bar: FloatArray, max_shifts: int) -> FloatArray | None:
        r"""Put the last curvature back into the QP shifted one stage, around ``z_bar``; None if there is none to shift.

        Stage ``k`` takes the convexified block of stage ``k + 1`` of the last curvature
        (:meth:`set_curvature`, or this method), the last stage keeps its own, and stage 0
        keeps only its input block, as a shifted plan moves its stages.  Each block stays
        positive semidefinite against the stage cost: a shifted block was, and stage 0's is a
        principal submatrix of one that was.  Returns None (and changes nothing) when no
        curvature is in the QP, when the stage weights changed since it was convexified, or
        when it has been shifted ``max_shifts`` times since it was evaluated.
        """
        last = self._curv_last
        if last is None or last[1] is not self._stage_block or last[2] >= max_shifts:
            return None
        nx = self.problem.nx
        C = np.concatenate([last[0][1:], last[0][-1:]], axis=0)
        C[0, :nx, :] = 0.0
        C[0, :, :nx] = 0.0
        self._write_curvature(C, z_bar)
        self._curv_last = (C, last[1], last[2] + 1)
        return C

    def _write_curvature(self, C: FloatArray, z_bar: FloatArray) -> None:
        """Write the convexified stage blocks ``C`` around ``z_bar`` into the cost matrix's values and ``q``."""
        lay = self.layout
        nx = self.problem.nx
        Pc = self._Pc if self._Pc is not None else np.zeros_like(self._Px)
        Pc[self._curv_dst] = C.reshape(-1)[self._curv_src]
        self._Pc = Pc
        X, U = self.split(z_bar)
        qc = self._qc if self._qc is not None else np.zeros(lay.n)
        w = np.concatenate([X[:-1], U], axis=-1)
        g = (C @ w[:, :, None])[:, :, 0]
        qx, qu = self.split(qc)
        np.negative(g[:, :nx], out=qx[:-1])
        np.negative(g[:, nx:], out=qu)
        self._qc = qc
        self._Px_dirty = True
        self._q_dirty = True

    def clear_curvature(self) -> None:
        """Remove the curvature of :meth:`set_curvature` (the Gauss-Newton QP)."""
        self._curv_last = None
        if self._Pc is not None:
            self._Pc = None
            self._qc = None
            self._Px_dirty = True
            self._q_dirty = True

    def damp(self, weight: float, z_bar: FloatArray) -> None:
        """Add the proximal term ``weight/2 |z - z_bar|^2`` (OSQP units) to the QP in the solver.

        The data arrays keep the undamped QP; :meth:`undamp` restores it in the solver.
        Call after :meth:`flush`.
        """
        Px = self._P_sent().copy()
        Px[self._diag_pos] += weight
        q = self._q_sent() - weight * z_bar
        self._backend.update(Px=Px, q=q)
        self._damped = True
        self._damped_data = (Px, q)

    def undamp(self) -> None:
        """Remove the proximal term of :meth:`damp` (nothing if there is none)."""
        if self._damped:
            self._backend.update(Px=self._P_sent(), q=self._q_sent())
            self._damped = False
            self._damped_data = None

    @property
    def damped(self) -> bool:
        """True while the solver holds a proximal term."""
        return self._damped

    def warm_start(self, result: QPResult | None, *, shift: bool) -> None:
        """Start the next :meth:`solve` from ``result`` (shifted one stage with ``shift``); None: no change."""
        if result is None:
            return
        if shift:
            self._pending_start = (result.x[self.layout.shift_z], result.y[self.layout.shift_y])
        else:
            self._pending_start = (result.x, result.y)

    def cold_start(self, *, at_solve: bool = False) -> None:
        """Start from zero (forget the previous solution): now, or with ``at_solve`` at the next :meth:`solve`."""
        if at_solve:
            self._pending_start = (np.zeros(self.layout.n), np.zeros(self.layout.m))
            return
        self._pending_start = None
        self._backend.cold_start()

    def solve(self) -> QPResult:
        """Solve the QP in the solver (after the pending warm start), refined when OSQP is not exact."""
        if self._pending_start is not None:
            self._backend.warm_start(*self._pending_start)
            self._pending_start = None
        res = self._backend.solve()
        if res.exact or not self.settings.refine:
            return res
        if res.solved and not self.settings.polishing:  # ADMM to eps asked for: accurate as requested
            return res
        data = self._solver_data()
        ref = solve_exact(data.P, data.q, data.A, data.l, data.u)
        if ref.refined:  # solved, with a finite solution
            self._backend.warm_start(ref.x, ref.y)
            return replace(ref, iterations=res.iterations + ref.iterations, solve_time=res.solve_time + ref.solve_time)
        # both failed: report OSQP's status (infeasible, ...) with the refinement's if more telling
        return res if res.status != "solved" else ref

    # ---- reading results ------------------------------------------------------------------
    @property
    def objective_constant(self) -> float:
        """``J - 2 * (OSQP objective)`` at the references in the QP (the constant OSQP leaves out)."""
        return self._cost_const

    def data(self) -> QPData:
        """The undamped QP as written, curvature included (copies of the data arrays)."""
        P = self.layout.P_pattern.copy()
        P.data = self._P_sent().copy()
        A = self.layout.A_pattern.copy()
        A.data = self._Ax.copy()
        return QPData(P=P, q=self._q_sent().copy(), A=A, l=self._l.copy(), u=self._u.copy())

    def _solver_data(self) -> QPData:
        """The QP in the solver: :meth:`data`, with the proximal term of :meth:`damp` while it is there."""
        data = self.data()
        if self._damped_data is None:
            return data
        P = data.P.copy()
        P.data = self._damped_data[0].copy()
        return replace(data, P=P, q=self._damped_data[1].copy())

    def split(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Views ``X`` (N+1, nx) and ``U`` (N, nu) of a primal vector."""
        return z[: self._nxs].reshape(self._shape_x), z[self._nxs : self._nz].reshape(self._shape_u)

    def slacks(self, z: FloatArray) -> FloatArray:
        """View of all slacks of a primal vector, shape ``(n_slack,)``."""
        return z[self._nz :]

    def plan_inputs(self, res: QPResult) -> FloatArray:
        """View ``U`` (N, nu) of a solution's inputs."""
        return res.x[self._nxs : self._nz].reshape(self._shape_u)

    def dynamics_duals(self, y: FloatArray) -> FloatArray:
        """View ``(N, nx)`` of the dynamics rows' duals of ``y`` (OSQP's scaling: half the MPC's)."""
        nx, N = self.problem.nx, self.problem.horizon
        return y[nx : nx + N * nx].reshape(N, nx)

    def multipliers(self, y: FloatArray) -> Multipliers:
        """The multipliers of the dual vector ``y`` of a solve, scaled to the MPC cost."""
        pr = self.problem
        nx, nu, N = pr.nx, pr.nu, pr.horizon
        y = 2.0 * y  # OSQP minimises J / 2
        off = nx + N * nx
        states = y[off : off + (N + 1) * nx].reshape(N + 1, nx).copy()
        ns_x = pr.n_state_slack
        if ns_x:  # soft bounds: the upper bound is a row of its own
            up = off + self.layout.n
            states[1:] += y[up : up + ns_x].reshape(N, nx)
        return Multipliers(
            initial=y[:nx].copy(),
            dynamics=y[nx:off].reshape(N, nx).copy(),
            states=states,
            inputs=y[off + (N + 1) * nx : off + (N + 1) * nx + N * nu].reshape(N, nu).copy(),
        )


def _curvature_scatter(lay: SparseLayout) -> tuple[IntArray, IntArray]:
    """Positions in P's values (``dst``) of the entries of the ``(N, nx+nu, nx+nu)`` stage blocks taken (``src``, flat)."""
    nx, nu, N = lay.nx, lay.nu, lay.horizon
    n = nx + nu
    flat = np.arange(N * n * n).reshape(N, n, n)
    tx, tu = lay.triu_x, lay.triu_u
    src = [flat[:, :nx, :nx][:, tx[0], tx[1]], flat[:, nx:, nx:][:, tu[0], tu[1]], flat[:, :nx, nx:]]
    dst = [lay.Q_idx, lay.R_idx, lay.XU_idx]
    return (
        np.concatenate([np.asarray(a).reshape(-1) for a in dst]).astype(np.intp),
        np.concatenate([a.reshape(-1) for a in src]).astype(np.intp),
    )


def _above_floor(M: FloatArray, nx: int) -> bool:
    """Whether every stage block is positive definite beyond the clipping floor (no eigh needed).

    The floor of :meth:`SparseMPCQP.set_curvature` is ``1e-8 max(1, |lambda|_max)`` per
    block; the largest absolute row sum of all blocks bounds every ``|lambda|_max``, so a
    block whose smallest eigenvalue provably exceeds that bound's floor is left as it is by
    the clipping.  The proof is Gershgorin's discs (every eigenvalue is at least
    ``min_i M_ii - sum_{j != i} |M_ij|``), else a Cholesky factorisation (LAPACK's
    ``dpotrf``, per block) of the block shifted by the floor.  Stage 0 is tested on its input
    block only.  ``M`` is C-contiguous, ``(N, n, n)``.
    """
    N, n = M.shape[0], M.shape[-1]
    rows = np.abs(M).sum(axis=-1)  # (N, n)
    shift = 1e-8 * max(1.0, float(rows.max()))
    diag = M.reshape(N, n * n)[:, :: n + 1]
    disc = diag + np.abs(diag)
    disc -= rows  # M_ii - sum_{j != i} |M_ij|
    disc[0, :nx] = np.inf  # stage 0: the input block only
    if bool((disc > shift).all()):
        return True
    shifted = M.copy()
    shifted.reshape(N, n * n)[:, :: n + 1] -= shift
    if dpotrf(shifted[0, nx:, nx:])[1] != 0:
        return False
    return all(dpotrf(shifted[k])[1] == 0 for k in range(1, N))
