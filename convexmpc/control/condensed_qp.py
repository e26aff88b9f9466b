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
from scipy.linalg.lapack import dpocon, dpotrf

from convexmpc.control.problem import MPCProblem
from convexmpc.control.sparse_qp import SparseMPCQP
from convexmpc.errors import ConditioningWarning, warn_caller
from convexmpc.qp.checks import INVALID_DATA, bounds_problem, values_problem
from convexmpc.qp.condensed import CondensedLayout, Prediction
from convexmpc.qp.daqp_backend import DAQPBackend, DAQPSettings, daqp_status
from convexmpc.qp.osqp_backend import OSQPSettings
from convexmpc.qp.result import QPResult
from convexmpc.validation import is_finite

__all__ = ["MAX_CONDITION", "CondensedMPCQP", "CondensedResult"]

FloatArray = NDArray[np.float64]

#: Largest condition number of the condensed Hessian's input block (``Γᵀ H_X Γ + H_U``; LAPACK's
#: 1-norm estimate, ``dpocon``) for which DAQP's plans are trusted.  Measured
#: (``benchmarks/condition_calibration.py``) on unstable systems with the default weights and
#: soft bounds, DAQP's first inputs against the sparse form's polished OSQP plans over 4
#: closed-loop steps: Jordan blocks ``A = [[ρ, 1], [0, ρ]]``, ``B = (0, 1)`` and 40 random
#: systems (nx = 4, nu = 2, spectral radius 1.02-1.3, N = 20-100).  Up to 4.7e8 every plan was
#: within 3e-9; of the five between 1.5e9 and 8.3e9 four were within 3e-8 and one (8.3e9) 8.5e-3 off; from
#: 5.3e10 on every one was 0.06-1.1 off while DAQP reported it solved.  The tank's is below 1e2
#: (N = 5-50), the scaling study's stable random systems' at most about 1e4.
MAX_CONDITION = 1e9


class CondensedResult(QPResult):
    """A :class:`~convexmpc.qp.result.QPResult` of the condensed QP, in the sparse form's variables and rows.

    ``v`` (the inputs and slacks) is what DAQP returned; the primal vector ``x`` (the states
    from the prediction), the objective and the dual vector ``y`` (the adjoint recursion)
    are computed when first read.
    """

    v: FloatArray
    _data: _Frozen
    _xm: FloatArray
    _fval: float
    _flag: int
    _lam: FloatArray

    def __init__(
        self,
        v: FloatArray,
        data: _Frozen,
        xm: FloatArray,
        fval: float,
        flag: int,
        lam: FloatArray,
        status: str,
        iterations: int,
        solve_time: float,
    ) -> None:
        self.__dict__.update(
            v=v,
            _data=data,
            _xm=xm,
            _fval=fval,
            _flag=flag,
            _lam=lam,
            status=status,
            iterations=iterations,
            solve_time=solve_time,
            polished=status == "solved",
        )

    def _get(self, name: str) -> Any:
        value = self.__dict__.get(name)
        if value is None:
            value = self.__dict__[name] = getattr(self._data, name)(self)
        return value

    @property  # type: ignore[misc]
    def x(self) -> FloatArray:
        """The sparse primal vector ``z = (X, U, s)``."""
        return self._get("x")  # type: ignore[no-any-return]

    @property  # type: ignore[misc]
    def objective(self) -> float:
        """The sparse QP's objective ``1/2 z'Pz + q'z``."""
        return self._get("objective")  # type: ignore[no-any-return]

    @property  # type: ignore[misc]
    def y(self) -> FloatArray:
        """The dual vector in the sparse QP's rows (OSQP's convention)."""
        return self._get("y")  # type: ignore[no-any-return]

    @property
    def acceptable(self) -> bool:
        """Solved, or solved on an ill-conditioned QP, with finite inputs and slacks ``v``."""
        return (self.status == "solved" or self.status == "solved inaccurate") and is_finite(self.v)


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
        *,
        curvature: bool = False,
        warn_condition: bool = True,
    ) -> None:
        self.daqp_settings = daqp_settings or DAQPSettings()
        self._dyn = (np.array(A, dtype=np.float64), np.array(B, dtype=np.float64))
        #: LAPACK's estimate of the condition number of the condensed Hessian's input block,
        #: updated whenever the condensed matrices are rebuilt (inf for non-finite data)
        self.condition = 1.0
        self._warn_condition = warn_condition  # until the first warning
        super().__init__(problem, A, B, c, P_terminal, settings, curvature=curvature)

    # ---- setup ------------------------------------------------------------------------------
    def _setup_solver(self) -> None:
        cl = self.cond = CondensedLayout.build(self.layout, self._Ax)
        self._n_inputs = self._nz - self._nxs  # N nu: the inputs lead v
        nv, mg, nx = cl.nv, cl.mg, self.layout.nx
        self._H = np.zeros((nv, nv))
        self._Ac = np.zeros((mg, nv))
        # f, the lower and the upper bounds in one buffer: affine in the measured state
        self._data = np.zeros(nv + 2 * (nv + mg))
        self._f = self._data[:nv]
        self._lo = self._data[nv : 2 * nv + mg]
        self._hi = self._data[2 * nv + mg :]
        self._tmp = np.zeros(self._data.size)
        self._xv = np.zeros(nx + nv)  # (x_m, v): the primal vector z is affine in it
        self._weight = 0.0  # the proximal weight of damp()
        self._q_damp: FloatArray | None = None  # and its linear term, weight * z_bar
        self._q_used = self._q  # the sparse q of the condensed data (curvature and damping included)
        self._write_vectors()
        self._matrices()
        self._vectors()
        self._state_terms()
        self._frozen = _Frozen(self)
        self._backend_d = DAQPBackend(self._H, self._f, self._Ac, self._lo, self._hi, cl.equality, self.daqp_settings)
        self._invalid: str | None = self._check(True)
        self._xm_dirty = False
        self._q_dirty = self._qN_dirty = self._lu_dirty = self._Px_dirty = self._Ax_dirty = False

    def _matrices(self) -> None:
        """``Γ``, ``H``, ``A_c`` and the matrices of the measured state's terms, for the dynamics and weights."""
        cl = self.cond
        lay = self.layout
        N, nx, n = lay.horizon, lay.nx, lay.n
        nv, mg, nxs = cl.nv, cl.mg, lay.n_states
        self._pred: Prediction = cl.prediction(*self._dyn)
        Px = self._P_sent()
        Hx, Hu, hs = cl.cost_blocks(Px, self._weight)
        self._Hx = Hx
        cl.hessian(self._pred, Hx, Hu, hs, self._H)
        S = self._S = cl.cross_block(Px)
        cl.rows(self._pred, self._Ac)
        gamma, phi = self._pred.gamma, self._pred.phi
        nU = gamma.shape[1]
        HG = np.matmul(Hx[1:], gamma.reshape(N, nx, -1)).reshape(N * nx, -1)  # H_X Γ
        self._Hphi = np.matmul(Hx[1:], phi.reshape(N, nx, nx)).reshape(N * nx, nx)
        self._Cxx = 0.5 * (Hx[0] + phi.T @ self._Hphi)  # the objective's constant: x_m' C x_m + ...
        Gphi = cl.G_0 + np.asarray(cl.G_X @ phi)  # G_X b = G_Φ x_m + G_X w
        K = np.zeros((self._data.size, nx))  # (f, lower, upper) = K x_m + (f0, lower0, upper0)
        K[:nU] = HG.T @ phi
        if S is not None:  # X'S U with X = (x_m, Φ x_m + Γ U + w)
            SG = S[nx:].T @ gamma
            self._H[:nU, :nU] += SG + SG.T
            K[:nU] += S[:nx].T + S[nx:].T @ phi
        K[2 * nv : 2 * nv + mg] = -Gphi
        K[3 * nv + mg :] = -Gphi
        self._K = K
        self._check_condition(nU)
        # z = Z (x_m, v) + z0 (a dense map while small; else the structured products in solve())
        if n * (nx + nv) <= 60_000:
            Z = np.zeros((n, nx + nv))
            Z[:nx, :nx] = np.eye(nx)
            Z[nx:nxs, :nx] = phi
            Z[nx:nxs, nx : nx + nU] = gamma
            Z[nxs:, nx:] = np.eye(nv)
            self._Z: FloatArray | None = Z
        else:
            self._Z = None

    def _vectors(self) -> None:
        """The parts of ``f``, of the bounds and of the objective's constant that do not depend on the measured state."""
        cl = self.cond
        lay = self.layout
        N, nx, nu = lay.horizon, lay.nx, lay.nu
        nU = N * nu
        nxs = lay.n_states
        nv, mg = cl.nv, cl.mg
        q = self._q_sent()
        if self._q_damp is not None:
            q = q - self._q_damp
        self._q_used = q
        e = -self._l[nx : nx + N * nx].reshape(N, nx)
        w = self._pred.free_response(np.zeros(nx), e)
        self._w = w
        wf = w.reshape(-1)
        r = np.matmul(self._Hx[1:], w[:, :, None]).reshape(-1) + q[nx:nxs]  # H_X w + q_X (stages 1..N)
        d0 = np.empty(self._data.size)
        d0[:nU] = self._pred.gamma.T @ r + q[nxs : nxs + nU]
        if self._S is not None:
            d0[:nU] += self._S[nx:].T @ wf
        d0[nU:nv] = q[nxs + nU :]
        gw = np.asarray(cl.G_X @ wf)
        d0[nv : 2 * nv] = self._l[cl.simple_rows]
        d0[2 * nv : 2 * nv + mg] = self._l[cl.general_rows] - gw
        d0[2 * nv + mg : 3 * nv + mg] = self._u[cl.simple_rows]
        d0[3 * nv + mg :] = self._u[cl.general_rows] - gw
        self._d0 = d0
        self._cx = self._pred.phi.T @ r + q[:nx]
        self._c0 = float(0.5 * (wf @ (r + q[nx:nxs])))  # 1/2 w'H w + q'w
        z0 = np.zeros(lay.n)
        z0[nx:nxs] = wf
        self._z0 = z0

    def _check_condition(self, nU: int) -> None:
        """Estimate the condition of the inputs' block ``H[:nU, :nU]`` and warn the first time it is above :data:`MAX_CONDITION`.

        The block is ``Γᵀ H_X Γ + H_U`` (positive definite with ``R``); the slacks' block is
        diagonal.  Non-finite data are refused by :meth:`_check` (no warning here).
        """
        H = self._H[:nU, :nU]
        self.condition = _condition(H)
        if self.condition <= MAX_CONDITION:
            return
        if not np.isfinite(H).all():  # invalid data, not ill-conditioning
            self.condition = float("inf")
            return
        if self._warn_condition:
            self._warn_condition = False
            warn_caller(
                ConditioningWarning(
                    f"backend='daqp': the condensed Hessian's condition number is about {self.condition:.1e} (above "
                    f"{MAX_CONDITION:.0e}), so DAQP's plans may be far from the optimum although it reports them "
                    "solved; they are reported SOLVED_INACCURATE while this lasts. The condensed Hessian inherits the "
                    "growth of the dynamics over the horizon (an unstable system over a long horizon); backend='osqp' "
                    "does not condense."
                )
            )

    def _state_terms(self) -> None:
        """``f`` and the bounds at the measured state: ``K x_m + (f0, lower0, upper0)``."""
        np.dot(self._K, self._xm, out=self._tmp)
        np.add(self._d0, self._tmp, out=self._data)

    @property
    def _xm(self) -> FloatArray:
        return self._xv[: self.problem.nx]

    # ---- what a step writes (besides the parent's data arrays) ----------------------------------
    def set_state(self, x: FloatArray) -> None:
        """The measured state ``x_0 = x``."""
        nx = self.problem.nx
        self._l[:nx] = x
        self._u[:nx] = x
        self._xv[:nx] = x
        self._xm_dirty = True

    def set_dynamics(self, A: FloatArray, B: FloatArray, c: FloatArray | None) -> None:
        """``A_k``, ``B_k`` (one for all stages or one per stage) and offsets ``c_k`` (None keeps them)."""
        super().set_dynamics(A, B, c)
        self._dyn = (np.array(A, dtype=np.float64), np.array(B, dtype=np.float64))

    # ---- sending, starting, solving ---------------------------------------------------------------
    def flush(self) -> None:
        """Condense what changed (see the module docstring) and send it to DAQP."""
        if self._q_dirty or self._qN_dirty:  # the parent's write acts only on these flags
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
            self._frozen = _Frozen(self)
        self._state_terms()
        self._xm_dirty = False
        if mat or vec:  # a new measured state keeps finite data finite and the bounds ordered
            self._invalid = self._check(mat)
        if self._invalid is not None:
            return
        if mat:
            self._backend_d.update(H=self._H, A=self._Ac, f=self._f, lower=self._lo, upper=self._hi)
        else:
            self._backend_d.update(f=self._f, lower=self._lo, upper=self._hi)

    def _check(self, mat: bool) -> str | None:
        """What DAQP would not take (non-finite data, crossed bounds); None when valid."""
        nv = self.cond.nv
        checks = [("f", self._d0[:nv]), ("K", self._K.reshape(-1))]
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
        self._q_damp = weight * z_bar
        self._damped = True
        self._send(True, True)

    def undamp(self) -> None:
        """Remove the proximal term of :meth:`damp` (nothing if there is none)."""
        if self._damped:
            self._weight = 0.0
            self._q_damp = None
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
        if self._invalid is not None:
            nan = float("nan")
            return QPResult(np.full(lay.n, nan), np.full(lay.m, nan), f"{INVALID_DATA}: {self._invalid}", 0, 0.0, nan)
        v, fval, flag, info = self._backend_d.solve()
        xm = self._xv[: lay.nx].copy()
        status = daqp_status(flag)
        if status == "solved" and self.condition > MAX_CONDITION:  # DAQP's "solved" is not to be trusted here
            status = "solved inaccurate"
        return CondensedResult(v, self._frozen, xm, fval, flag, info["lam"], status, info["iterations"], info["solve_time"])

    def plan_inputs(self, res: QPResult) -> FloatArray:
        """View ``U`` (N, nu) of a solution's inputs (of ``v`` for a condensed result: no states computed)."""
        if isinstance(res, CondensedResult):
            return res.v[: self._n_inputs].reshape(self._shape_u)
        return super().plan_inputs(res)


class _Frozen:
    """The condensed data a solution needs later for its states, objective and multipliers.

    Made whenever the condensed matrices or vectors are rebuilt (the references, the
    dynamics or the weights changed) and shared by every solution until the next rebuild;
    a solution adds only what changes each solve (the measured state, DAQP's output).
    """

    def __init__(self, qp: CondensedMPCQP) -> None:
        self.qp = qp
        self.Z, self.z0, self.pred, self.Hx, self.S = qp._Z, qp._z0, qp._pred, qp._Hx, qp._S
        self.c0, self.Cxx, self.cx = qp._c0, qp._Cxx, qp._cx
        self.q = qp._q_used if qp._q_used is not qp._q else qp._q.copy()  # the sparse q is rewritten in place later

    def x(self, res: CondensedResult) -> FloatArray:
        """``z = (x_m, Φ x_m + Γ U + w, v)``."""
        qp, xm, v = self.qp, res._xm, res.v
        lay = qp.layout
        nx, nxs = lay.nx, lay.n_states
        if res._flag < 0:  # no optimum: nothing to apply
            return np.full(lay.n, np.nan)
        if self.Z is not None:
            z = self.Z @ np.concatenate([xm, v])
            z += self.z0
            return z
        nU = self.pred.gamma.shape[1]
        z = self.z0.copy()
        z[:nx] = xm
        z[nx:nxs] += self.pred.phi @ xm + self.pred.gamma @ v[:nU]
        z[nxs:] = v
        return z

    def objective(self, res: CondensedResult) -> float:
        """DAQP's objective plus the constant it leaves out (``1/2 b'H_X b + q_X'b``)."""
        xm = res._xm
        return res._fval + self.c0 + float(xm @ (self.Cxx @ xm + self.cx))

    def y(self, res: CondensedResult) -> FloatArray:
        """The sparse dual vector (the adjoint recursion of :mod:`convexmpc.qp.condensed`)."""
        qp = self.qp
        lay, cl = qp.layout, qp.cond
        nx, N, nv = lay.nx, lay.horizon, cl.nv
        z = res.x
        if not np.isfinite(z).all():
            return np.full(lay.m, np.nan)
        y = np.zeros(lay.m)
        lam = res._lam
        y[cl.simple_rows] = lam[:nv]
        mu = lam[nv:]
        y[cl.general_rows] = mu
        X = z[: lay.n_states].reshape(N + 1, nx)
        h = np.matmul(self.Hx, X[:, :, None])[:, :, 0] + self.q[: lay.n_states].reshape(N + 1, nx)
        if self.S is not None:
            h += (self.S @ z[lay.n_states : lay.n_states + self.S.shape[1]]).reshape(N + 1, nx)
        h[0] += cl.G_0.T @ mu
        h[1:] += np.asarray(cl.G_X.T @ mu).reshape(N, nx)
        lam_dyn = self.pred.adjoint(h[1:])
        y[nx : nx + N * nx] = lam_dyn.reshape(-1)
        y[:nx] = -(h[0] + self.pred.A[0].T @ lam_dyn[0])
        return y


def _condition(H: FloatArray) -> float:
    """LAPACK's estimate of the 1-norm condition number of the symmetric finite ``H`` (inf when not positive definite).

    A Cholesky factorisation (``dpotrf``) and the reciprocal condition estimate ``dpocon``:
    ``O(n^3 / 3)``: 9 µs for a 10 x 10 block, 76 µs for 100 x 100 on the benchmark machine.
    """
    if H.size == 0:
        return 1.0
    H = np.asfortranarray(H)  # one copy of a strided block, factorised in place
    L, info = dpotrf(H, lower=0, clean=0, overwrite_a=0)
    if info != 0:
        return float("inf")
    with np.errstate(over="ignore", invalid="ignore"):  # inf (not a warning) for absurd or non-finite entries
        anorm = float(np.abs(H).sum(axis=0).max())
    rcond, info = dpocon(L, anorm)
    return float(1.0 / rcond) if info == 0 and rcond > 0 and np.isfinite(anorm) else float("inf")
