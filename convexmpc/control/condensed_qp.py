r"""The MPC problem as a condensed QP (inputs and slacks only), solved by DAQP.

:class:`CondensedMPCQP` keeps the interface and the bookkeeping of
:class:`~convexmpc.control.sparse_qp.SparseMPCQP` (the same methods write the same numbers
into the same sparse data arrays), and solves the QP in its condensed form (see
:mod:`convexmpc.qp.condensed`): with ``v = (U, s)``

.. math::

    \min_v\; \tfrac12 v^T H v + f^T v \quad\text{s.t.}\quad
    v_{\min} \le v \le v_{\max},\qquad l_G - G_X b \le A_c v \le u_G - G_X b ,

``H = [[Γᵀ H_X Γ + H_U, 0], [0, H_s]]``, ``A_c = [G_X Γ + G_U, G_s]``, ``b`` the states for
``U = 0`` (the measured state and the offsets propagated), ``f`` and the row bounds affine
in the measured state.  Soft constraints keep their slack variables and the exact
``l1 + quadratic`` penalty, so both forms solve the same problem.

What a step recomputes depends on what changed: new dynamics (LTV-MPC, the SQP) rebuild
``Γ``, ``H`` and ``A_c``; a new terminal weight rebuilds ``H``; new references or offsets
rebuild ``f`` and the row bounds; a new measured state only adds ``F_x x_m`` and
``G_Φ x_m`` (precomputed matrices) — LMPC's step.  DAQP keeps its working set from one
solve to the next (the warm start).  A solution is returned in the sparse form's
variables and rows (``x = z = (X, U, s)``; the dual vector, with the multipliers of the
dynamics rows from the adjoint recursion, computed when first read), so controllers and
the SQP use either form unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from convexmpc.control.problem import MPCProblem
from convexmpc.control.sparse_qp import SparseMPCQP
from convexmpc.qp.checks import INVALID_DATA, bounds_problem, values_problem
from convexmpc.qp.condensed import CondensedLayout, Prediction
from convexmpc.qp.daqp_backend import DAQPBackend, DAQPSettings, daqp_status
from convexmpc.qp.osqp_backend import OSQPSettings
from convexmpc.qp.result import QPResult

__all__ = ["CondensedMPCQP", "CondensedResult"]

FloatArray = NDArray[np.float64]


class CondensedResult(QPResult):
    """A :class:`~convexmpc.qp.result.QPResult` whose dual vector ``y`` is computed when first read."""

    _dual: Any
    _y: FloatArray | None

    def __init__(self, x: FloatArray, dual: Any, status: str, iterations: int, solve_time: float, objective: float) -> None:
        for name, value in (
            ("x", x),
            ("status", status),
            ("iterations", iterations),
            ("solve_time", solve_time),
            ("objective", objective),
            ("polished", status == "solved"),
            ("refined", False),
            ("_dual", dual),
            ("_y", None),
        ):
            object.__setattr__(self, name, value)

    @property  # type: ignore[misc]
    def y(self) -> FloatArray:
        """The dual vector in the sparse QP's rows (OSQP's convention)."""
        if self._y is None:
            object.__setattr__(self, "_y", self._dual())
        assert self._y is not None
        return self._y


class CondensedMPCQP(SparseMPCQP):
    """The MPC QP of :class:`~convexmpc.control.sparse_qp.SparseMPCQP`, solved in condensed form by DAQP.

    Parameters
    ----------
    problem, A, B, c, P_terminal
        As :class:`~convexmpc.control.sparse_qp.SparseMPCQP`.
    settings
        OSQP settings (unused by the solve; kept for the interface).
    daqp_settings
        DAQP's tolerances and iteration limit.
    """

    def __init__(
        self,
        problem: MPCProblem,
        A: FloatArray,
        B: FloatArray,
        c: FloatArray,
        P_terminal: FloatArray,
        settings: OSQPSettings,
        daqp_settings: DAQPSettings | None = None,
    ) -> None:
        self.daqp_settings = daqp_settings or DAQPSettings()
        self._dyn = (np.array(A, dtype=np.float64), np.array(B, dtype=np.float64))
        self._xm = np.zeros(problem.nx)
        super().__init__(problem, A, B, c, P_terminal, settings)

    # ---- setup ------------------------------------------------------------------------------
    def _setup_solver(self) -> None:
        cl = self.cond = CondensedLayout.build(self.layout, self._Ax)
        nv, mg = cl.nv, cl.mg
        self._H = np.zeros((nv, nv))
        self._Ac = np.zeros((mg, nv))
        self._f = np.zeros(nv)
        self._lo = np.empty(nv + mg)
        self._hi = np.empty(nv + mg)
        self._weight = 0.0  # the proximal weight of damp()
        self._q_eff = self._q
        self._write_vectors()
        self._matrices()
        self._vectors()
        self._state_terms()
        self._backend_d = DAQPBackend(self._H, self._f, self._Ac, self._lo, self._hi, cl.equality, self.daqp_settings)
        self._invalid: str | None = None
        self._xm_dirty = False
        self._mat_dirty = self._vec_dirty = False
        self._q_dirty = self._qN_dirty = self._lu_dirty = self._Px_dirty = self._Ax_dirty = False

    def _matrices(self) -> None:
        """``Γ``, ``H``, ``A_c`` and the measured state's matrices ``F_x``, ``G_Φ`` for the dynamics and weights."""
        cl = self.cond
        lay = self.layout
        N, nx = lay.horizon, lay.nx
        self._pred: Prediction = cl.prediction(*self._dyn)
        Hx, Hu, hs = cl.cost_blocks(self._Px, self._weight)
        self._Hx = Hx
        cl.hessian(self._pred, Hx, Hu, hs, self._H)
        cl.rows(self._pred, self._Ac)
        gamma, phi = self._pred.gamma, self._pred.phi
        self._HG = np.matmul(Hx[1:], gamma.reshape(N, nx, -1)).reshape(N * nx, -1)  # H_X Γ
        self._Fx = self._HG.T @ phi  # f_U = F_x x_m + ...
        self._Gphi = cl.G_0 + np.asarray(cl.G_X @ phi)  # G_X b = G_Φ x_m + ...

    def _vectors(self) -> None:
        """The parts of ``f`` and of the bounds that do not depend on the measured state."""
        cl = self.cond
        lay = self.layout
        N, nx, nu = lay.horizon, lay.nx, lay.nu
        nU = N * nu
        nxs = lay.n_states
        q = self._q_eff
        e = -self._l[nx : nx + N * nx].reshape(N, nx)
        w = self._pred.free_response(np.zeros(nx), e)
        self._w = w
        r = np.matmul(self._Hx[1:], w[:, :, None])[:, :, 0].reshape(-1) + q[nx:nxs]
        self._f0 = np.empty(cl.nv)
        self._f0[:nU] = self._pred.gamma.T @ r + q[nxs : nxs + nU]
        self._f0[nU:] = q[nxs + nU :]
        gw = np.asarray(cl.G_X @ w.reshape(-1))
        nv = cl.nv
        self._lo0 = np.empty(nv + cl.mg)
        self._hi0 = np.empty(nv + cl.mg)
        self._lo0[:nv] = self._l[cl.simple_rows]
        self._hi0[:nv] = self._u[cl.simple_rows]
        self._lo0[nv:] = self._l[cl.general_rows] - gw
        self._hi0[nv:] = self._u[cl.general_rows] - gw

    def _state_terms(self) -> None:
        """``f`` and the bounds at the measured state."""
        nU = self._Fx.shape[0]
        xm = self._xm
        np.copyto(self._f, self._f0)
        self._f[:nU] += self._Fx @ xm
        nv = self.cond.nv
        t = self._Gphi @ xm
        np.copyto(self._lo, self._lo0)
        np.copyto(self._hi, self._hi0)
        self._lo[nv:] -= t
        self._hi[nv:] -= t

    # ---- what a step writes (besides the parent's data arrays) ----------------------------------
    def set_state(self, x: FloatArray) -> None:
        """The measured state ``x_0 = x``."""
        nx = self.problem.nx
        self._l[:nx] = x
        self._u[:nx] = x
        self._xm[:] = x
        self._xm_dirty = True

    def set_dynamics(self, A: FloatArray, B: FloatArray, c: FloatArray | None) -> None:
        """``A_k``, ``B_k`` (one for all stages or one per stage) and offsets ``c_k`` (None keeps them)."""
        super().set_dynamics(A, B, c)
        self._dyn = (np.array(A, dtype=np.float64), np.array(B, dtype=np.float64))

    # ---- sending, starting, solving ---------------------------------------------------------------
    def flush(self) -> None:
        """Condense what changed (see the module docstring) and send it to DAQP."""
        self._write_vectors()
        mat = self._Ax_dirty or self._Px_dirty
        vec = mat or self._q_dirty or self._lu_dirty
        self._q_dirty = self._qN_dirty = self._lu_dirty = self._Px_dirty = self._Ax_dirty = False
        self._send(mat, vec)

    def _send(self, mat: bool, vec: bool) -> None:
        if not (mat or vec or self._xm_dirty):
            return
        if mat:
            self._matrices()
        if vec:
            self._vectors()
        self._state_terms()
        self._xm_dirty = False
        problem = self._check(mat)
        self._invalid = problem
        if problem is not None:
            return
        if mat:
            self._backend_d.update(H=self._H, A=self._Ac, f=self._f, lower=self._lo, upper=self._hi)
        else:
            self._backend_d.update(f=self._f, lower=self._lo, upper=self._hi)

    def _check(self, mat: bool) -> str | None:
        """What DAQP would not take (non-finite data, crossed bounds); None when valid."""
        checks = [("f", self._f)]
        if mat:
            checks += [("H", self._H.reshape(-1)), ("A", self._Ac.reshape(-1))]
        for name, values in checks:
            problem = values_problem(name, values)
            if problem is not None:
                return problem
        return bounds_problem(self._lo, self._hi)

    def damp(self, weight: float, z_bar: FloatArray) -> None:
        """Add the proximal term ``weight/2 |z - z_bar|^2`` (``z`` the sparse variables) to the QP in the solver."""
        self._weight = float(weight)
        self._q_eff = self._q - weight * z_bar
        self._damped = True
        self._send(True, True)

    def undamp(self) -> None:
        """Remove the proximal term of :meth:`damp` (nothing if there is none)."""
        if self._damped:
            self._weight = 0.0
            self._q_eff = self._q
            self._damped = False
            self._send(True, True)

    def warm_start(self, result: QPResult | None, *, shift: bool) -> None:
        """DAQP keeps the working set of the last solve: nothing to do (the interface of the sparse form)."""

    def cold_start(self, *, at_solve: bool = False) -> None:
        """Forget the working set (now, or before the next solve: the same for DAQP)."""
        self._backend_d.cold_start()

    def solve(self) -> QPResult:
        """Solve the condensed QP; the result is in the sparse form's variables and rows."""
        lay = self.layout
        nx, N = lay.nx, lay.horizon
        if self._invalid is not None:
            nan = float("nan")
            return QPResult(np.full(lay.n, nan), np.full(lay.m, nan), f"{INVALID_DATA}: {self._invalid}", 0, 0.0, nan)
        v, lam, flag, iters, t, fval = self._backend_d.solve()
        status = daqp_status(flag)
        pred = self._pred
        nU = pred.gamma.shape[1]
        xm = self._xm
        z = np.empty(lay.n)
        z[:nx] = xm
        b1 = pred.phi @ xm + self._w.reshape(-1)
        z[nx : lay.n_states] = b1 + pred.gamma @ v[:nU]
        z[lay.n_states :] = v
        # the constant the condensed objective leaves out: 1/2 b'H_X b + q_X'b
        b = np.concatenate([xm, b1]).reshape(N + 1, nx)
        qx = self._q_eff[: lay.n_states].reshape(N + 1, nx)
        const = float(0.5 * np.einsum("ki,kij,kj->", b, self._Hx, b) + (qx * b).sum())
        if flag < 0:  # no optimum: nothing to apply
            z[:] = np.nan
        dual = _Duals(self, z, lam, pred, self._Hx, self._q_eff)
        return CondensedResult(z, dual, status, iters, t, fval + const)


class _Duals:
    """The sparse dual vector of a condensed solution (the adjoint recursion of :mod:`convexmpc.qp.condensed`)."""

    def __init__(
        self, qp: CondensedMPCQP, z: FloatArray, lam: FloatArray, pred: Prediction, Hx: FloatArray, q: FloatArray
    ) -> None:
        self.qp, self.z, self.lam, self.pred, self.Hx, self.q = qp, z, lam, pred, Hx, q

    def __call__(self) -> FloatArray:
        qp = self.qp
        lay, cl = qp.layout, qp.cond
        nx, N, nv = lay.nx, lay.horizon, cl.nv
        y = np.zeros(lay.m)
        lam = self.lam
        if not np.isfinite(self.z).all():
            return np.full(lay.m, np.nan)
        y[cl.simple_rows] = lam[:nv]
        mu = lam[nv:]
        y[cl.general_rows] = mu
        X = self.z[: lay.n_states].reshape(N + 1, nx)
        h = np.matmul(self.Hx, X[:, :, None])[:, :, 0] + self.q[: lay.n_states].reshape(N + 1, nx)
        h[0] += cl.G_0.T @ mu
        h[1:] += np.asarray(cl.G_X.T @ mu).reshape(N, nx)
        lam_dyn = self.pred.adjoint(h[1:])
        y[nx : nx + N * nx] = lam_dyn.reshape(-1)
        y[:nx] = -(h[0] + self.pred.A[0].T @ lam_dyn[0])
        return y
