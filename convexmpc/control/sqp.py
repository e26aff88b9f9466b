r"""A model-agnostic SQP core on the shared sparse QP (used by NLMPC and NNMPC).

The nonlinear program solved at every control step is

.. math::

    \min_{x,u}\; \|x_N - x^r_N\|_P^2 + \sum_{k=0}^{N-1} \|x_k - x^r_k\|_Q^2 + \|u_k - u^r_k\|_R^2

    \text{s.t.}\; x_0 = x_m,\; x_{k+1} = f(x_k, u_k),\;
        x_{\min} \le x_k \le x_{\max}\ (k \ge 1),\; u_{\min} \le u_k \le u_{\max}

(with the outputs, rates, general rows and soft constraints of the problem description)
and ``f = model.step``.  Each SQP iteration linearises ``f`` along the current guess
``(x̄, ū)`` (``model.jacobians``; multiple shooting: the guess need not satisfy the
dynamics) and solves, in the same sparse layout as the linear MPCs,

.. math::

    \min\; J(x, u) + \sum_k \tfrac12 (w_k - \bar w_k)^\top H_k (w_k - \bar w_k)
    \quad\text{s.t.}\; x_{k+1} = A_k x_k + B_k u_k + (f(x̄_k, ū_k) - A_k x̄_k - B_k ū_k)

with ``w_k = (x_k, u_k)`` and the curvature ``H_k`` set by ``SQPSettings.hessian``:

- ``"gauss-newton"``: ``H_k = 0``: the QP's Hessian is the cost's.  Cheap per iteration;
  converges fast when the dynamics' curvature times the multipliers is small next to the
  cost's Hessian (the tank near its set-points), linearly and possibly slowly otherwise.
- ``"exact"``: ``H_k = ∇²(λ_kᵀ f)(x̄_k, ū_k)`` with ``λ_k`` the dynamics multipliers of the
  previous QP (the shifted plan's on the first QP of a step, none on the very first), from
  the model's :class:`~convexmpc.model.protocol.SecondDerivatives` or finite differences of
  its Jacobians.  The stage Hessian of the Lagrangian is made positive semidefinite by
  eigenvalue clipping (:meth:`~convexmpc.control.sparse_qp.SparseMPCQP.set_curvature`), so
  the QP stays convex; where no clipping is needed the iteration converges quadratically.

The step to the QP solution is accepted by a backtracking line search, with one of two
tests (``SQPSettings.globalization``).  ``"merit"``: sufficient (Armijo) decrease of the
exact-penalty merit function ``φ = J + μ Σ_k |x_{k+1} - f(x_k, u_k)|_1`` with ``μ`` above
the largest dynamics multiplier.  ``"filter"`` (Wächter and Biegler's, without a
restoration phase): with ``θ`` the l1 defect, a trial point is taken when no pair
``(θ_j, J_j)`` recorded in the step's filter dominates it, and either (when the step
descends the cost enough relative to ``θ``) it satisfies Armijo on ``J``, or it reduces
``θ`` or ``J`` by a margin of ``θ``; the latter adds the current pair to the filter.  The
filter takes full steps that raise the defect a little while the cost falls, where the
merit function's large ``μ`` forces short ones.  Bounds are linear, so every trial point
satisfies them.  When the full step is rejected, a second-order correction (the same QP with the dynamics'
offsets corrected by the defect at the trial point: only vectors change, no refactorisation)
is tried before backtracking; it avoids the Maratos effect, where a good step raises the
defect to second order.  After a step the line search had to shorten, a proximal term
(Levenberg-Marquardt damping) shortens the next QP's step, and is relaxed again after full
steps.  Iterations stop when the KKT conditions of the nonlinear program hold at the end
of the full step of an undamped QP (dynamics defect and Lagrangian stationarity with the
QP's multipliers below tolerance; tested before the line search, which such a point
does not need), or when the accepted step and the defect are below tolerance.

A step that stops unconverged (the iteration cap ``max_iter`` or the time budget
``max_time``) returns the best iterate met (the lowest merit), says so in its status
(``MAX_ITER``, ``MAX_TIME``) and lets the controller warn (:class:`~convexmpc.ConvergenceWarning`).

Only ``model.step`` and ``model.jacobians`` (or ``step_and_jacobians``) are needed, with
``weighted_hessians`` optional for the exact Hessian, so any model of the
:class:`convexmpc.model.protocol.Model` protocol works, the trained network included.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from convexmpc.control.problem import CostEvaluation
from convexmpc.control.solution import SolveStatus
from convexmpc.errors import ConfigurationError
from convexmpc.linalg import max_abs
from convexmpc.qp.result import QPResult
from convexmpc.validation import check_positive_int

__all__ = ["HessianChoice", "Iterate", "SQPOutcome", "SQPSettings", "SQPSubproblem", "solve_sqp"]

FloatArray = NDArray[np.float64]

#: The QP Hessian of the SQP (see the module docstring).
HessianChoice = Literal["gauss-newton", "exact"]

#: How the line search accepts a step (see the module docstring).
Globalization = Literal["merit", "filter"]


@dataclass(frozen=True)
class SQPSettings:
    """Settings of the SQP iterations.

    Attributes
    ----------
    max_iter : int
        Maximum QP subproblems per control step (1 with ``line_search=False`` is the
        real-time iteration, see :meth:`rti`).  Warm-started closed-loop steps take 1-3.
    tol_step : float
        Stop when the accepted step's max-norm is below this (in the model's units) ...
    tol_defect : float
        ... and the largest dynamics defect ``|x_{k+1} - f(x_k, u_k)|`` is below this.
    tol_kkt : float
        Alternatively, stop at the full step of an undamped QP when the defect there is
        below ``tol_defect`` and the stationarity residual of the NLP's Lagrangian (with the
        QP's multipliers, in units of the cost gradient) is below this, without a line
        search; this saves the QP that would only confirm a small step.  On the paper's benchmark the first input is then within
        ~2e-6 m³/h of a solve to 1e-10 (measured over 800 closed-loop states).
    line_search : bool
        Backtracking line search (the acceptance test of ``globalization``); off means full steps.
    armijo : float
        Sufficient-decrease constant of the line search.
    min_alpha : float
        Smallest step fraction tried; below it the step is taken anyway.
    damping : float
        Levenberg-Marquardt weight added (as ``damping/2 |z - z_k|^2``, in OSQP's units) to
        the next QP after a step the line search had to shorten, multiplied by 4 while steps
        are shortened and divided by 4 after each full step (0 once small).  It keeps the
        QP from over-reaching where the quadratic model is poor (far from the solution,
        curved models); it does not change the solution.  0 turns it off.
    hessian : {"gauss-newton", "exact"} or None
        The QP's Hessian (module docstring); None: the controller's default
        (:class:`~convexmpc.NLMPC` and :class:`~convexmpc.NNMPC` document theirs).
    second_order_correction : bool
        Try the corrected QP of the module docstring before backtracking a rejected full step.
    max_time : float or None
        Seconds per control step: no QP is started that the slowest iteration so far would
        take past it; the step then returns the best iterate with status ``MAX_TIME``.
        The first QP is always solved.  None: no budget.
    globalization : {"filter", "merit"}
        The line search's acceptance test: the filter of Wachter and Biegler (``"filter"``,
        the default: a step is taken when it reduces the cost or the dynamics defect enough
        and no earlier pair of the two dominates it), which accepts more full steps where the
        dynamics are strongly curved, or sufficient decrease of the l1 merit function
        (``"merit"``).  Measured in ``docs/how-to/sqp.md``.
    reuse_hessian : bool
        With ``hessian="exact"``: the first QP of a control step takes the previous step's
        last convexified curvature shifted one stage, as the plan is shifted (the last stage
        repeated), instead of evaluating the model's second derivatives at the shifted plan;
        after ``N`` such steps in a row (when every stage would be a copy of the repeated one)
        it is evaluated again.  The QPs after the first evaluate it at their iterate, and the
        stopping tests use the curvature the QP held, so a converged step meets the same
        tolerances either way; a curvature gone stale costs at most more QPs.  Not used with
        ``max_iter=1`` (a real-time iteration, :meth:`rti`, whose single QP is the step); a
        step that ``max_time`` stops after its first QP has used the shifted curvature.
    """

    max_iter: int = 100
    tol_step: float = 1e-6
    tol_defect: float = 1e-8
    tol_kkt: float = 1e-6
    line_search: bool = True
    armijo: float = 1e-4
    min_alpha: float = 1.0 / 64.0
    damping: float = 0.1
    hessian: HessianChoice | None = None
    second_order_correction: bool = True
    max_time: float | None = None
    globalization: Globalization = "filter"
    reuse_hessian: bool = True

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        object.__setattr__(self, "max_iter", check_positive_int("max_iter", self.max_iter))
        for name in ("tol_step", "tol_defect", "tol_kkt"):
            if not _is_real(getattr(self, name)) or not getattr(self, name) > 0:
                raise ConfigurationError(f"{name}: expected a positive tolerance, got {getattr(self, name)!r}")
        if not _is_real(self.armijo) or not 0 < self.armijo < 0.5:
            raise ConfigurationError(f"armijo: expected a value in (0, 0.5), got {self.armijo!r}")
        if not _is_real(self.damping) or not (self.damping >= 0 and np.isfinite(self.damping)):
            raise ConfigurationError(f"damping: expected a finite weight >= 0, got {self.damping!r}")
        if not _is_real(self.min_alpha) or not 0 < self.min_alpha <= 1:
            raise ConfigurationError(f"min_alpha: expected a value in (0, 1], got {self.min_alpha!r}")
        if self.hessian not in (None, "gauss-newton", "exact"):
            raise ConfigurationError(f"hessian: expected 'gauss-newton', 'exact' or None, got {self.hessian!r}")
        if self.max_time is not None and (not _is_real(self.max_time) or not (self.max_time > 0 and np.isfinite(self.max_time))):
            raise ConfigurationError(f"max_time: expected a finite positive number of seconds or None, got {self.max_time!r}")
        if self.globalization not in ("filter", "merit"):
            raise ConfigurationError(f"globalization: expected 'filter' or 'merit', got {self.globalization!r}")
        for name in ("line_search", "second_order_correction", "reuse_hessian"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigurationError(f"{name}: expected True or False, got {getattr(self, name)!r}")

    @classmethod
    def rti(cls) -> SQPSettings:
        """Real-time iteration: one full QP step per control step, from the shifted plan."""
        return cls(max_iter=1, line_search=False, reuse_hessian=False)


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)


class SQPSubproblem(Protocol):
    """The QP an SQP iteration writes and solves (:class:`~convexmpc.control.sparse_qp.SparseMPCQP` is one).

    The measured state, the references and the warm start of the first QP are written by
    the caller before :func:`solve_sqp`.
    """

    def set_dynamics(self, A: FloatArray, B: FloatArray, c: FloatArray | None) -> None:
        """The linearised dynamics ``x_{k+1} = A_k x_k + B_k u_k + c_k``."""
        ...

    def set_offsets(self, c: FloatArray) -> None:
        """New offsets ``c_k`` of the same linearised dynamics (vectors only)."""
        ...

    def set_curvature(self, H: FloatArray, z_bar: FloatArray) -> FloatArray:
        """Add the stage Hessians ``H`` ``(N, nx+nu, nx+nu)`` around ``z_bar``; return them as convexified."""
        ...

    def shift_curvature(self, z_bar: FloatArray, max_shifts: int) -> FloatArray | None:
        """The last convexified curvature shifted one stage, around ``z_bar``; None (nothing changed) if unavailable.

        Optional: a subproblem without it has its curvature evaluated on every QP.
        """
        ...

    def clear_curvature(self) -> None:
        """Remove the curvature (the Gauss-Newton QP)."""
        ...

    def flush(self) -> None:
        """Send the changed numbers to the solver."""
        ...

    def damp(self, weight: float, z_bar: FloatArray) -> None:
        """Add the proximal term ``weight/2 |z - z_bar|^2`` in the solver."""
        ...

    def undamp(self) -> None:
        """Remove the proximal term."""
        ...

    @property
    def damped(self) -> bool:
        """True while the solver holds a proximal term."""
        ...

    def solve(self) -> QPResult:
        """Solve the QP."""
        ...

    def split(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """States ``(N+1, nx)`` and inputs ``(N, nu)`` of a primal vector."""
        ...

    def slacks(self, z: FloatArray) -> FloatArray:
        """Slacks of a primal vector (empty for hard constraints)."""
        ...

    def dynamics_duals(self, y: FloatArray) -> FloatArray:
        """Duals ``(N, nx)`` of the dynamics rows, in the solver's scaling (half the cost's)."""
        ...


@dataclass(frozen=True, eq=False)
class Iterate:
    """A point of the SQP: states ``X`` (N+1, nx), inputs ``U`` (N, nu), slacks ``S``."""

    X: FloatArray
    U: FloatArray
    S: FloatArray


@dataclass(frozen=True, eq=False)
class SQPOutcome:
    """What :func:`solve_sqp` returns.

    Attributes
    ----------
    point : Iterate
        The last accepted iterate when converged, else the best iterate met (lowest merit).
    status : SolveStatus
        ``SOLVED``, ``SOLVED_INACCURATE`` (a later QP failed, or the RTI step's QP was
        inaccurate), ``MAX_ITER`` or ``MAX_TIME``; ``FALLBACK`` when the first QP failed
        (``point`` is then the initial guess and the caller falls back).
    last_qp : QPResult
        The last QP solved.
    accepted_qp : QPResult or None
        The last acceptable QP (the warm start of the next control step); None if none.
    qps : int
        QPs solved (second-order corrections included).
    iterations : int
        Solver iterations, summed.
    solve_time : float
        Seconds in the solver, summed.
    multipliers : ndarray or None
        The dynamics multipliers ``(N, nx)`` (solver scaling) at ``point``: the estimate
        of the exact Hessian of the next step.
    """

    point: Iterate
    status: SolveStatus
    last_qp: QPResult
    accepted_qp: QPResult | None
    qps: int
    iterations: int
    solve_time: float
    multipliers: FloatArray | None = None


#: ``(f(X_k, U_k) + d, A_k, B_k)`` for the stages of a plan: the prediction and its Jacobians.
Linearization = tuple[FloatArray, FloatArray, FloatArray]

#: ``linearize(X[:-1], U)``: the :data:`Linearization` of the prediction model along a plan.
Linearize = Callable[[FloatArray, FloatArray], Linearization]

#: ``hessian(X[:-1], U, Y) -> (N, nx+nu, nx+nu)``: the stage Hessians of ``Y_k^T f(x_k, u_k)``.
StageHessians = Callable[[FloatArray, FloatArray, FloatArray], FloatArray]


def _offsets(lin: Linearization, X: FloatArray, U: FloatArray, d: FloatArray) -> FloatArray:
    fk, A, B = lin
    return fk - d - (A @ X[:-1, :, None])[:, :, 0] - (B @ U[:, :, None])[:, :, 0]  # matmul: einsum costs more here


def _l1(a: FloatArray) -> float:
    """``sum |a|``."""
    return float(_ADD(_ABS(a), axis=None))


_ADD, _ABS = np.add.reduce, np.abs


def _flat(X: FloatArray, U: FloatArray, S: FloatArray) -> FloatArray:
    return np.concatenate([X.ravel(), U.ravel(), S.ravel()])


def _kkt_residual(
    new: Linearization, old: Linearization, X: FloatArray, y: FloatArray, curv: FloatArray | None
) -> tuple[float, float]:
    """Stationarity and dynamics defect of the NLP at the new iterate, with the QP's dynamics multipliers ``y``.

    The QP's own KKT conditions hold at its solution, so the stationarity residual of the
    NLP there is the change of the Jacobians times the multipliers, minus the QP's
    curvature times the step (``curv``, ``(N, nx+nu)`` in the cost's units; None without).
    """
    fn, An, Bn = new
    _, A, B = old
    nx = X.shape[1]
    yr = y[:, None, :]
    rx = (yr @ (An - A))[:, 0, :]
    ru = (yr @ (Bn - B))[:, 0, :]
    if curv is not None:
        rx = rx - curv[:, :nx]
        ru = ru - curv[:, nx:]
    stat = max(max_abs(rx[1:]), max_abs(ru))
    return stat, max_abs(X[1:] - fn)


class _Acceptance(Protocol):
    """When the backtracking line search accepts a trial point ``(J, D)`` (cost, l1 defect)."""

    def accepts(self, J: float, D: float, alpha: float, full: bool) -> tuple[bool, bool]:
        """``(accepted, f_type)`` at step fraction ``alpha`` (``full``: the uncorrected full step)."""
        ...

    def corrects(self, J: float, D: float) -> bool:
        """Whether a rejected full step is worth a second-order correction."""
        ...

    def taken(self, f_type: bool) -> None:
        """Record that a trial point was taken."""
        ...


class _ArmijoRule:
    """Armijo's condition on the merit ``phi = J + mu D``: ``phi <= phi_0 + armijo alpha dphi``.

    The uncorrected full step is also taken when the QP direction does not descend ``phi``
    (``dphi >= 0``), where no fraction of it would.
    """

    def __init__(self, phi0: float, dphi: float, mu: float, armijo: float) -> None:
        self.phi0, self.dphi, self.mu, self.armijo = phi0, dphi, mu, armijo

    def accepts(self, J: float, D: float, alpha: float, full: bool) -> tuple[bool, bool]:
        phi = J + self.mu * D
        if not math.isfinite(phi):
            return False, False
        return (full and self.dphi >= 0) or phi <= self.phi0 + self.armijo * alpha * self.dphi, False

    def corrects(self, J: float, D: float) -> bool:
        return math.isfinite(J + self.mu * D)

    def taken(self, f_type: bool) -> None:
        return None


class _FilterRule:
    """The filter line search's acceptance (Wachter and Biegler 2006, without the restoration phase).

    With ``theta`` the l1 dynamics defect and ``J`` the cost: a trial point must not be
    dominated by the filter; if the step descends the cost enough relative to ``theta``
    (the switching condition) it must satisfy Armijo on ``J``, otherwise reduce ``theta``
    or ``J`` by a margin of ``theta``, and the current pair then enters the filter.
    """

    g_theta, g_phi, delta, s_theta, s_phi = 1e-5, 1e-5, 1.0, 1.1, 2.3

    def __init__(
        self, pairs: list[tuple[float, float]], J0: float, D0: float, dJ: float, theta_max: float, armijo: float
    ) -> None:
        self.pairs, self.J0, self.D0, self.dJ = pairs, J0, D0, dJ
        self.theta_max, self.armijo = theta_max, armijo

    def accepts(self, J: float, D: float, alpha: float, full: bool) -> tuple[bool, bool]:
        if not (math.isfinite(J) and math.isfinite(D)) or D > self.theta_max:
            return False, False
        g_theta, g_phi = self.g_theta, self.g_phi
        for Df, Jf in self.pairs:
            if not (D < (1.0 - g_theta) * Df or J < Jf - g_phi * Df):
                return False, False
        dJ, J0, D0 = self.dJ, self.J0, self.D0
        if dJ < 0 and alpha * (-dJ) ** self.s_phi > self.delta * D0**self.s_theta:  # switching condition
            return J <= J0 + self.armijo * alpha * dJ, True
        return D <= (1.0 - g_theta) * D0 or J <= J0 - g_phi * D0, False

    def corrects(self, J: float, D: float) -> bool:
        return math.isfinite(J) and D >= self.D0

    def taken(self, f_type: bool) -> None:
        if not f_type:
            self.pairs.append((self.D0, self.J0))


class _Merit:
    """The exact-penalty merit ``phi = J + mu sum_k |x_{k+1} - f(x_k, u_k)|_1`` over one control step.

    ``mu`` only grows (above 1.5 times the largest dynamics multiplier).  The cost and its
    gradient at the current iterate are kept for the next slope.
    """

    def __init__(
        self,
        cost: Callable[[FloatArray, FloatArray, FloatArray], CostEvaluation],
        settings: SQPSettings,
    ) -> None:
        self.cost, self.settings = cost, settings
        self.mu = 0.0
        self.here: CostEvaluation | None = None  # cost and gradients at the iterate
        self.here_defect: float | None = None  # and its l1 defect
        self.history: list[tuple[float, float, Iterate, FloatArray | None]] = []  # (J, l1 defect, point, multipliers)

    def at(self, point: Iterate, prediction: FloatArray) -> tuple[float, float]:
        """The cost ``J`` and the l1 defect at ``point`` (``prediction`` = ``f + d`` there)."""
        if self.here is None:
            self.here = self.cost(point.X, point.U, point.S)
        if self.here_defect is None:
            self.here_defect = _l1(point.X[1:] - prediction)
        return self.here.value, self.here_defect

    def move(self, cost: CostEvaluation, defect: float) -> None:
        """The line search took a trial point: its cost evaluation and l1 defect are the iterate's."""
        self.here, self.here_defect = cost, defect

    def slope(self, step: Iterate, defect0: float) -> float:
        """The directional derivative of ``phi`` along the QP step (valid for the QP's direction)."""
        here = self.here
        if here is None:  # pragma: no cover - at() runs first
            raise ConfigurationError("merit: slope before the cost at the iterate")
        return 2.0 * float(np.vdot(here.grad_x, step.X) + np.vdot(here.grad_u, step.U) + np.vdot(here.grad_s, step.S)) - (
            self.mu * defect0
        )

    def evaluate(self, point: Iterate, prediction: FloatArray) -> tuple[CostEvaluation, float]:
        """The cost evaluation and the l1 dynamics defect at a trial point."""
        return self.cost(point.X, point.U, point.S), _l1(point.X[1:] - prediction)

    def remember(self, point: Iterate, prediction: FloatArray, y: FloatArray | None) -> None:
        """Record an iterate (for the best iterate of an unconverged stop)."""
        J, D = self.at(point, prediction)
        if math.isfinite(J) and math.isfinite(D):
            self.history.append((J, D, point, y))

    def best(self) -> tuple[Iterate, FloatArray | None] | None:
        """The recorded iterate with the lowest merit at the final ``mu``."""
        if not self.history:
            return None
        i = int(np.argmin([J + self.mu * D for J, D, _, _ in self.history]))
        return self.history[i][2], self.history[i][3]


def solve_sqp(
    qp: SQPSubproblem,
    linearize: Linearize,
    predict: Callable[[FloatArray, FloatArray], FloatArray],
    cost: Callable[[FloatArray, FloatArray, FloatArray], CostEvaluation],
    guess: Iterate,
    settings: SQPSettings,
    *,
    d: FloatArray,
    first_linearization: Callable[[FloatArray], None] | None = None,
    hessian: StageHessians | None = None,
    multipliers: FloatArray | None = None,
) -> SQPOutcome:
    """Run the SQP iterations of the module docstring from ``guess``.

    Parameters
    ----------
    qp
        The QP, holding the measured state, the references and the first warm start.
    linearize
        ``linearize(X[:-1], U) -> (f + d, A, B)``: the prediction model and its Jacobians at
        every stage.
    predict
        ``predict(X[:-1], U) -> f + d`` alone (the line search's trial points).
    cost
        ``cost(X, U, S)``: the MPC cost and half its gradients.
    guess
        The initial iterate (``X[0]`` the measured state).
    settings
        Iteration settings; ``settings.hessian`` is resolved by the caller (None is read as
        Gauss-Newton here).
    d
        The additive disturbance in the prediction (offset-free MPC; zero otherwise): the QP's
        offsets are ``c = f + d - d - A x - B u`` so that the QP adds it once.
    first_linearization
        Called with ``A_0`` of the first linearisation, before the first QP is sent to the
        solver (the controller writes its terminal weight).
    hessian
        The stage Hessians of the dynamics weighted by multipliers (needed with
        ``hessian="exact"``).
    multipliers
        Estimate of the dynamics multipliers ``(N, nx)`` (solver scaling) for the first QP's
        curvature where it is evaluated (the previous step's, shifted; with
        ``settings.reuse_hessian`` the QP's shifted curvature is taken instead while it is
        available); None: the first QP is Gauss-Newton.

    Notes
    -----
    Model evaluations at trial points that overflow (an exponential far outside the
    operating range) give a non-finite merit: the line search shortens the step, and where
    no point along it is finite the iteration stops at the best iterate (``MAX_ITER``).
    Floating-point warnings of those evaluations are silenced.
    """
    exact = settings.hessian == "exact"
    if exact and hessian is None:
        raise ConfigurationError("hessian: the exact-Hessian SQP needs the stage Hessians of the model")
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _Iterations(qp, linearize, predict, cost, settings, d, hessian if exact else None).run(
            guess, multipliers, first_linearization
        )


class _Iterations:
    """The iterations of :func:`solve_sqp` (one control step)."""

    def __init__(
        self,
        qp: SQPSubproblem,
        linearize: Linearize,
        predict: Callable[[FloatArray, FloatArray], FloatArray],
        cost: Callable[[FloatArray, FloatArray, FloatArray], CostEvaluation],
        settings: SQPSettings,
        d: FloatArray,
        hessian: StageHessians | None,
    ) -> None:
        self.qp, self.linearize, self.predict, self.settings, self.d = qp, linearize, predict, settings, d
        self.hessian = hessian
        self.merit = _Merit(cost, settings)
        self.filter: list[tuple[float, float]] = []  # (defect, cost) pairs of the filter line search
        self.theta_max: float | None = None
        self.use_filter = settings.globalization == "filter"
        self.n_qp = 0
        self.total_iter = 0
        self.total_time = 0.0

    def _solve(self) -> QPResult:
        res = self.qp.solve()
        self.n_qp += 1
        self.total_iter += res.iterations
        self.total_time += res.solve_time
        return res

    def _write(
        self,
        lin: Linearization,
        point: Iterate,
        damping: float,
        y: FloatArray | None,
        first: Callable[[FloatArray], None] | None,
        *,
        reuse: bool = False,
    ) -> tuple[FloatArray, FloatArray | None]:
        """Write the QP linearised at ``point`` (curvature with multipliers ``y``, proximal term).

        With ``reuse`` (the first QP of a step, ``settings.reuse_hessian``) the curvature is the
        last one shifted one stage while that is available (at most ``N`` shifts in a row).
        Returns the QP's dynamics offsets and its convexified curvature (None without).
        """
        qp = self.qp
        X, U, S = point.X, point.U, point.S
        c = _offsets(lin, X, U, self.d)
        qp.set_dynamics(lin[1], lin[2], c)
        C: FloatArray | None = None
        if self.hessian is not None:
            if y is None:
                qp.clear_curvature()
            else:
                z = _flat(X, U, S)
                shift = getattr(qp, "shift_curvature", None) if reuse else None  # optional for a user's subproblem
                if shift is not None:
                    C = shift(z, U.shape[0])
                if C is None:
                    C = qp.set_curvature(self.hessian(X[:-1], U, y), z)
        if first is not None:
            first(lin[1][0])
        qp.flush()
        if damping > 0.0:
            # proximal term damping/2 |z - z_bar|^2 (OSQP units): shorter steps where the
            # quadratic model over-reaches; it vanishes at a fixed point
            qp.damp(damping, _flat(X, U, S))
        else:
            qp.undamp()
        return c, C

    def _step_of(self, res: QPResult, at: Iterate) -> Iterate:
        Xq, Uq = self.qp.split(res.x)
        dX = Xq - at.X
        dX[0] = 0.0
        return Iterate(dX, Uq - at.U, self.qp.slacks(res.x) - at.S)

    def run(self, guess: Iterate, y: FloatArray | None, first: Callable[[FloatArray], None] | None) -> SQPOutcome:
        s = self.settings
        qp, merit = self.qp, self.merit
        t0 = time.perf_counter()
        slowest = 0.0
        point = guess
        status = SolveStatus.MAX_ITER
        res: QPResult | None = None
        accepted: QPResult | None = None
        damping = 0.0
        lin: Linearization | None = self.linearize(point.X[:-1], point.U)
        y_point = y  # multiplier estimate at the current point
        converged = False
        for it in range(s.max_iter):
            t_it = time.perf_counter()
            if it > 0 and s.max_time is not None and t_it - t0 + slowest > s.max_time:
                status = SolveStatus.MAX_TIME
                break
            if lin is None:
                lin = self.linearize(point.X[:-1], point.U)
            reuse = it == 0 and s.reuse_hessian and s.max_iter > 1
            c, C = self._write(lin, point, damping, y_point, first if it == 0 else None, reuse=reuse)
            res = self._solve()
            if not res.acceptable:  # the first QP failed: the caller's documented fallback
                status = SolveStatus.FALLBACK if it == 0 else SolveStatus.SOLVED_INACCURATE
                break
            accepted = res
            step = self._step_of(res, point)
            y_qp = qp.dynamics_duals(res.y).copy()
            if s.max_iter == 1 and not s.line_search:  # real-time iteration: one full step
                point = Iterate(point.X + step.X, point.U + step.U, point.S + step.S)
                y_point = y_qp
                status = SolveStatus.SOLVED if res.solved else SolveStatus.SOLVED_INACCURATE
                converged = True
                break
            full = Iterate(point.X + step.X, point.U + step.U, point.S + step.S)
            lin_full = self.linearize(full.X[:-1], full.U)
            tested = damping == 0.0  # the KKT test needs the undamped QP's multipliers
            if tested:
                curv = None
                if C is not None:
                    w = np.concatenate([full.X[:-1] - point.X[:-1], full.U - point.U], axis=-1)  # the step as taken
                    curv = 2.0 * (C @ w[:, :, None])[:, :, 0]
                stat, defect = _kkt_residual(lin_full, lin, full.X, 2.0 * y_qp, curv)
                if defect < s.tol_defect and stat < s.tol_kkt:  # the full step ends at a KKT point: no line search
                    point, lin, y_point = full, lin_full, y_qp
                    status = SolveStatus.SOLVED if res.solved else SolveStatus.SOLVED_INACCURATE
                    converged = True
                    break
            new_point, alpha, lin_new, pred_new, soc_res = self._line_search(point, step, full, lin_full, lin, c, 2.0 * y_qp)
            if soc_res is not None:
                res = accepted = soc_res
                y_qp = qp.dynamics_duals(soc_res.y).copy()
            if alpha == 0.0:  # the model overflowed along the whole step: stop at the best iterate
                status = SolveStatus.MAX_ITER
                break
            y_point = y_qp if (y_point is None or alpha == 1.0) else y_point + alpha * (y_qp - y_point)
            damping = damping / 4.0 if alpha == 1.0 else max(4.0 * damping, s.damping)
            if damping < 1e-3 * s.damping or s.damping == 0.0:
                damping = 0.0
            done_step = Iterate(new_point.X - point.X, new_point.U - point.U, new_point.S - point.S)
            point = new_point
            merit.remember(point, pred_new, y_point)
            lin = lin_new
            if not (tested and alpha == 1.0 and soc_res is None):  # else: the full step's defect, tested above
                defect = max_abs(point.X[1:] - pred_new)
            step_norm = max(max_abs(done_step.X), max_abs(done_step.U))
            if step_norm < s.tol_step and defect < s.tol_defect:
                status = SolveStatus.SOLVED if accepted.solved else SolveStatus.SOLVED_INACCURATE
                converged = True
                break
            slowest = max(slowest, time.perf_counter() - t_it)
        qp.undamp()  # leave the undamped QP in the solver for the next step
        if res is None:  # pragma: no cover - max_iter >= 1 guarantees a solve
            raise ConfigurationError("sqp.max_iter: no QP was solved")
        if not converged and status is not SolveStatus.FALLBACK:
            best = merit.best()
            if best is not None:
                point, y_point = best
        return SQPOutcome(
            point=point,
            status=status,
            last_qp=res,
            accepted_qp=accepted,
            qps=self.n_qp,
            iterations=self.total_iter,
            solve_time=self.total_time,
            multipliers=y_point,
        )

    def _line_search(
        self,
        at: Iterate,
        step: Iterate,
        full: Iterate,
        lin_full: Linearization,
        lin: Linearization,
        c: FloatArray,
        y: FloatArray,
    ) -> tuple[Iterate, float, Linearization | None, FloatArray, QPResult | None]:
        """Backtracking (with a second-order correction first) along ``step`` from ``at``.

        ``full`` is ``at + step`` and ``lin_full`` the linearisation there.  Returns the
        accepted point, the step fraction (0: nothing finite along the step), the
        linearisation there when computed, the prediction there, and the corrected QP's
        result when the correction was taken.
        """
        s = self.settings
        merit = self.merit
        if not s.line_search:  # the full step, unevaluated: at() evaluates the new iterate when asked
            merit.here = merit.here_defect = None
            return full, 1.0, lin_full, lin_full[0], None
        merit.mu = max(merit.mu, 1.5 * max_abs(y) + 1e-6)
        if not merit.history:
            merit.remember(at, lin[0], None)
        J0, D0 = merit.at(at, lin[0])
        rule: _Acceptance
        if self.use_filter:
            if self.theta_max is None:
                self.theta_max = 1e4 * max(1.0, D0)
            rule = _FilterRule(self.filter, J0, D0, merit.slope(step, 0.0), self.theta_max, s.armijo)
        else:
            rule = _ArmijoRule(J0 + merit.mu * D0, merit.slope(step, D0), merit.mu, s.armijo)
        return self._backtrack(at, step, full, lin, lin_full, c, rule)

    def _backtrack(
        self,
        at: Iterate,
        step: Iterate,
        full: Iterate,
        lin: Linearization,
        lin_full: Linearization,
        c: FloatArray,
        rule: _Acceptance,
    ) -> tuple[Iterate, float, Linearization | None, FloatArray, QPResult | None]:
        """The full step, then the second-order correction, then halving down to ``min_alpha``.

        ``rule`` decides which trial point is accepted; at ``min_alpha`` a finite trial point
        is taken regardless.
        """
        s, merit = self.settings, self.merit
        cost_t, D_t = merit.evaluate(full, lin_full[0])
        ok, f_type = rule.accepts(cost_t.value, D_t, 1.0, True)
        if ok:
            rule.taken(f_type)
            merit.move(cost_t, D_t)
            return full, 1.0, lin_full, lin_full[0], None
        if s.second_order_correction and rule.corrects(cost_t.value, D_t):
            corrected = self._second_order_correction(at, full, lin, lin_full, c)
            if corrected is not None:
                point, soc_res = corrected
                pred = self.predict(point.X[:-1], point.U)
                cost_c, D_c = merit.evaluate(point, pred)
                ok, f_type = rule.accepts(cost_c.value, D_c, 1.0, False)
                if ok:
                    rule.taken(f_type)
                    merit.move(cost_c, D_c)
                    return point, 1.0, None, pred, soc_res
        alpha = 1.0
        while True:
            alpha *= 0.5
            trial = Iterate(at.X + alpha * step.X, at.U + alpha * step.U, at.S + alpha * step.S)
            pred = self.predict(trial.X[:-1], trial.U)
            cost_t, D_t = merit.evaluate(trial, pred)
            finite = math.isfinite(cost_t.value + merit.mu * D_t)
            ok, f_type = rule.accepts(cost_t.value, D_t, alpha, False)
            if ok or (finite and alpha <= s.min_alpha):
                rule.taken(f_type and ok)
                merit.move(cost_t, D_t)
                return trial, alpha, None, pred, None
            if not finite and alpha <= s.min_alpha:  # no finite point along the step: stay
                return at, 0.0, lin, lin[0], None

    def _second_order_correction(
        self, at: Iterate, full: Iterate, lin: Linearization, lin_full: Linearization, c: FloatArray
    ) -> tuple[Iterate, QPResult] | None:
        """The QP with its offsets corrected by the second-order defect at the full step; None if it fails."""
        _, A, B = lin
        lin_pred = lin[0] + np.einsum("kij,kj->ki", A, full.X[:-1] - at.X[:-1]) + np.einsum("kij,kj->ki", B, full.U - at.U)
        r = lin_full[0] - lin_pred  # f(z + dz) - (f(z) + J dz): the curvature of the dynamics along the step
        if not np.isfinite(r).all():
            return None
        qp = self.qp
        qp.set_offsets(c + r)
        qp.flush()
        res = self._solve()
        qp.set_offsets(c)
        if not res.acceptable:
            return None
        step = self._step_of(res, at)
        return Iterate(at.X + step.X, at.U + step.U, at.S + step.S), res
