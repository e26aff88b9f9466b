r"""A model-agnostic SQP core on the shared sparse QP (used by NLMPC and NNMPC).

The nonlinear program solved at every control step is

.. math::

    \min_{x,u}\; \|x_N - x^r_N\|_P^2 + \sum_{k=0}^{N-1} \|x_k - x^r_k\|_Q^2 + \|u_k - u^r_k\|_R^2

    \text{s.t.}\; x_0 = x_m,\; x_{k+1} = f(x_k, u_k),\;
        x_{\min} \le x_k \le x_{\max}\ (k \ge 1),\; u_{\min} \le u_k \le u_{\max}

with ``f = model.step``.  Each SQP iteration linearises ``f`` along the current guess
``(x̄, ū)`` (``model.jacobians``; multiple shooting: the guess need not satisfy the
dynamics) and solves, in the same sparse layout as the linear MPCs,

.. math::

    x_{k+1} = A_k x_k + B_k u_k + (f(x̄_k, ū_k) - A_k x̄_k - B_k ū_k)

with the exact (quadratic) cost: a Gauss-Newton SQP.  The step to the QP solution is
accepted by a backtracking line search on the exact-penalty merit function
``φ = J + μ Σ_k |x_{k+1} - f(x_k, u_k)|_1`` with ``μ`` above the largest dynamics
multiplier; bounds are linear, so every trial point satisfies them.  Iterations stop when
the KKT conditions of the nonlinear program hold at the new iterate (dynamics defect and
Lagrangian stationarity with the QP's multipliers below tolerance: the QP's own KKT
conditions hold there, so only the change of the Jacobians enters), or when the step and
the defect are below tolerance.

Only ``model.step`` and ``model.jacobians`` (or ``step_and_jacobians``) are used, so any
model of the :class:`convexmpc.model.protocol.Model` protocol works, the trained network included.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from convexmpc.control.problem import CostEvaluation
from convexmpc.control.solution import SolveStatus
from convexmpc.errors import ConfigurationError
from convexmpc.qp.result import QPResult

__all__ = ["Iterate", "SQPOutcome", "SQPSettings", "SQPSubproblem", "solve_sqp"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SQPSettings:
    """Settings of the SQP iterations.

    Attributes
    ----------
    max_iter : int
        Maximum QP subproblems per control step (1 with ``line_search=False`` is the
        real-time iteration, see :meth:`rti`).  Warm-started closed-loop steps take 1-3;
        the cap is generous because Gauss-Newton SQP converges only linearly when the
        dynamics' curvature times the multipliers is large next to the cost's Hessian
        (cold starts far from the optimum, with a weak input weight R = 0.01 and a curved
        model such as a network): there it may take tens of QPs.
    tol_step : float
        Stop when the accepted step's max-norm is below this (states in m, inputs in the
        model's units).
    tol_defect : float
        ... and the largest dynamics defect ``|x_{k+1} - f(x_k, u_k)|`` is below this.
    tol_kkt : float
        Alternatively, stop after a full step when the defect is below ``tol_defect`` and
        the stationarity residual of the NLP's Lagrangian (with the QP's multipliers, in
        units of the cost gradient) is below this; this saves the QP that would only
        confirm a small step.  On the paper's benchmark the first input is then within
        ~2e-6 m³/h of a solve to 1e-10 (measured over 800 closed-loop states).
    line_search : bool
        Backtracking on the l1 merit function; off means full steps.
    armijo : float
        Sufficient-decrease constant of the line search.
    min_alpha : float
        Smallest step fraction tried; below it the step is taken anyway and the iteration
        is reported as not converged if the cap is reached.
    damping : float
        Levenberg-Marquardt weight added (as ``damping/2 |z - z_k|^2``, in OSQP's units) to
        the next QP after a step the line search had to shorten, multiplied by 4 while steps
        are shortened and divided by 4 after each full step (0 once small).  It keeps the
        Gauss-Newton QP from over-reaching where the linearisation is poor (far from the
        solution, curved models such as a network); it does not change the solution.
    """

    max_iter: int = 100
    tol_step: float = 1e-6
    tol_defect: float = 1e-8
    tol_kkt: float = 1e-6
    line_search: bool = True
    armijo: float = 1e-4
    min_alpha: float = 1.0 / 64.0
    damping: float = 0.1

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ConfigurationError(f"max_iter: expected an integer >= 1, got {self.max_iter!r}")
        for name in ("tol_step", "tol_defect", "tol_kkt"):
            if not getattr(self, name) > 0:
                raise ConfigurationError(f"{name}: expected a positive tolerance, got {getattr(self, name)!r}")
        if not 0 < self.armijo < 0.5:
            raise ConfigurationError(f"armijo: expected a value in (0, 0.5), got {self.armijo!r}")
        if not self.damping > 0:
            raise ConfigurationError(f"damping: expected a positive weight, got {self.damping!r}")
        if not 0 < self.min_alpha <= 1:
            raise ConfigurationError(f"min_alpha: expected a value in (0, 1], got {self.min_alpha!r}")

    @classmethod
    def rti(cls) -> SQPSettings:
        """Real-time iteration: one full QP step per control step, from the shifted plan."""
        return cls(max_iter=1, line_search=False)


class SQPSubproblem(Protocol):
    """The QP an SQP iteration writes and solves (:class:`~convexmpc.control.sparse_qp.SparseMPCQP` is one).

    The measured state, the references and the warm start of the first QP are written by
    the caller before :func:`solve_sqp`.
    """

    def set_dynamics(self, A: FloatArray, B: FloatArray, c: FloatArray | None) -> None:
        """The linearised dynamics ``x_{k+1} = A_k x_k + B_k u_k + c_k``."""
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
        """Slacks ``(N, nx)`` of a primal vector (``(0, nx)`` for hard bounds)."""
        ...

    def dynamics_duals(self, y: FloatArray) -> FloatArray:
        """Duals ``(N, nx)`` of the dynamics rows, in the solver's scaling (half the cost's)."""
        ...


@dataclass(frozen=True, eq=False)
class Iterate:
    """A point of the SQP: states ``X`` (N+1, nx), inputs ``U`` (N, nu), slacks ``S`` (N, nx) or (0, nx)."""

    X: FloatArray
    U: FloatArray
    S: FloatArray


@dataclass(frozen=True, eq=False)
class SQPOutcome:
    """What :func:`solve_sqp` returns.

    Attributes
    ----------
    point : Iterate
        The last accepted iterate.
    status : SolveStatus
        ``SOLVED``, ``SOLVED_INACCURATE`` (a later QP failed, or the RTI step's QP was
        inaccurate) or ``MAX_ITER``; ``FALLBACK`` when the first QP failed (``point`` is then
        the initial guess and the caller falls back).
    last_qp : QPResult
        The last QP solved.
    accepted_qp : QPResult or None
        The last acceptable QP (the warm start of the next control step); None if none.
    qps : int
        QPs solved.
    iterations : int
        Solver iterations, summed.
    solve_time : float
        Seconds in the solver, summed.
    """

    point: Iterate
    status: SolveStatus
    last_qp: QPResult
    accepted_qp: QPResult | None
    qps: int
    iterations: int
    solve_time: float


#: ``(f(X_k, U_k) + d, A_k, B_k)`` for the stages of a plan: the prediction and its Jacobians.
Linearization = tuple[FloatArray, FloatArray, FloatArray]

#: ``linearize(X[:-1], U)``: the :data:`Linearization` of the prediction model along a plan.
Linearize = Callable[[FloatArray, FloatArray], Linearization]


def _solve_qp_at(
    qp: SQPSubproblem,
    lin: Linearization,
    X: FloatArray,
    U: FloatArray,
    S: FloatArray,
    d: FloatArray,
    damping: float,
    first_linearization: Callable[[FloatArray], None] | None,
) -> QPResult:
    """Write the QP linearised along ``(X, U)`` (with the proximal term ``damping``) and solve it."""
    fk, A, B = lin
    c = fk - d - np.einsum("kij,kj->ki", A, X[:-1]) - np.einsum("kij,kj->ki", B, U)
    qp.set_dynamics(A, B, c)
    if first_linearization is not None:
        first_linearization(A[0])
    qp.flush()
    if damping > 0.0:
        # proximal term damping/2 |z - z_bar|^2 (OSQP units): shorter steps where the
        # Gauss-Newton model over-reaches; it vanishes at a fixed point
        qp.damp(damping, np.concatenate([X.ravel(), U.ravel(), S.ravel()]))
    else:
        qp.undamp()
    return qp.solve()


def _kkt_residual(new: Linearization, old: Linearization, X: FloatArray, y: FloatArray) -> tuple[float, float]:
    """Stationarity and dynamics defect of the NLP at the new iterate, with the QP's dynamics multipliers ``y``.

    The QP's own KKT conditions hold exactly at its solution, so the stationarity residual
    of the NLP there is the change of the Jacobians times the dynamics multipliers.
    """
    fn, An, Bn = new
    _, A, B = old
    stat = max(
        np.abs(np.einsum("kij,ki->kj", An[1:] - A[1:], y[1:])).max(initial=0.0),
        np.abs(np.einsum("kij,ki->kj", Bn - B, y)).max(),
    )
    return float(stat), float(np.abs(X[1:] - fn).max())


@dataclass(frozen=True, eq=False)
class _Step:
    """An accepted step: the new iterate, its fraction ``alpha`` of the QP step, the prediction there."""

    point: Iterate
    alpha: float
    prediction: FloatArray
    previous: Linearization


class _Merit:
    """Backtracking on the exact-penalty merit ``phi = J + mu sum_k |x_{k+1} - f(x_k, u_k)|_1`` over one control step.

    ``mu`` only grows (above 1.5 times the largest dynamics multiplier), and the cost and its
    gradient at the accepted point are kept for the next iteration's slope.
    """

    def __init__(
        self,
        cost: Callable[[FloatArray, FloatArray, FloatArray], CostEvaluation],
        predict: Callable[[FloatArray, FloatArray], FloatArray],
        settings: SQPSettings,
    ) -> None:
        self.cost, self.predict, self.settings = cost, predict, settings
        self.mu = 0.0
        self._here: CostEvaluation | None = None  # cost and gradients at the iterate

    def search(self, at: Iterate, step: Iterate, lin: Linearization, lin_full: Linearization, y: FloatArray) -> _Step:
        """The point ``at + alpha step`` the line search accepts (the full step without line search)."""
        s = self.settings
        Xg, Ug, Sg = at.X, at.U, at.S
        dX, dU, dS = step.X, step.U, step.S
        Xt, Ut, St = Xg + dX, Ug + dU, Sg + dS
        alpha = 1.0
        ft = lin_full[0]
        if s.line_search:
            self.mu = max(self.mu, 1.5 * float(np.abs(y).max(initial=0.0)) + 1e-6)
            mu = self.mu
            defect0 = np.abs(Xg[1:] - lin[0]).sum()
            if self._here is None:
                self._here = self.cost(Xg, Ug, Sg)
            here = self._here
            phi0 = here.value + mu * defect0
            dphi = 2.0 * ((here.grad_x * dX).sum() + (here.grad_u * dU).sum() + (here.grad_s * dS).sum()) - mu * defect0
            while True:
                cost_t = self.cost(Xt, Ut, St)
                phit = cost_t.value + mu * np.abs(Xt[1:] - ft).sum()
                finite = bool(np.isfinite(phit))  # a model evaluation that overflowed is never accepted
                if finite and (dphi >= 0 or phit <= phi0 + s.armijo * alpha * dphi or alpha <= s.min_alpha):
                    break
                if not finite and alpha <= s.min_alpha:  # no finite point along the step: stay
                    return _Step(point=at, alpha=0.0, prediction=lin[0], previous=lin)
                alpha *= 0.5
                Xt, Ut, St = Xg + alpha * dX, Ug + alpha * dU, Sg + alpha * dS
                ft = self.predict(Xt[:-1], Ut)
            self._here = cost_t  # the cost and its gradient at the accepted point
        return _Step(point=Iterate(Xt, Ut, St), alpha=alpha, prediction=ft, previous=lin)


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
        Iteration settings.
    d
        The additive disturbance in the prediction (offset-free MPC; zero otherwise): the QP's
        offsets are ``c = f + d - d - A x - B u`` so that the QP adds it once.
    first_linearization
        Called with ``A_0`` of the first linearisation, before the first QP is sent to the
        solver (the controller writes its terminal weight).

    Notes
    -----
    Model evaluations at trial points that overflow (an exponential far outside the
    operating range) give a non-finite merit: the line search shortens the step, and where
    no point along it is finite the iteration stops at the last good iterate (``MAX_ITER``).
    Floating-point warnings of those evaluations are silenced.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _iterate(qp, linearize, predict, cost, guess, settings, d, first_linearization)


def _iterate(
    qp: SQPSubproblem,
    linearize: Linearize,
    predict: Callable[[FloatArray, FloatArray], FloatArray],
    cost: Callable[[FloatArray, FloatArray, FloatArray], CostEvaluation],
    guess: Iterate,
    settings: SQPSettings,
    d: FloatArray,
    first_linearization: Callable[[FloatArray], None] | None,
) -> SQPOutcome:
    """The iterations of :func:`solve_sqp`."""
    s = settings
    Xg, Ug, Sg = guess.X, guess.U, guess.S
    total_iter = 0
    total_time = 0.0
    status = SolveStatus.MAX_ITER
    res: QPResult | None = None
    accepted: QPResult | None = None
    merit = _Merit(cost, predict, s)
    n_qp = 0
    damping = 0.0  # Levenberg-Marquardt weight of the proximal term (0: plain Gauss-Newton QP)
    lin: Linearization | None = linearize(Xg[:-1], Ug)
    for it in range(s.max_iter):
        if lin is None:
            lin = linearize(Xg[:-1], Ug)
        res = _solve_qp_at(qp, lin, Xg, Ug, Sg, d, damping, first_linearization if it == 0 else None)
        n_qp += 1
        total_iter += res.iterations
        total_time += res.solve_time
        if not res.acceptable:  # the first QP failed: the caller's documented fallback
            status = SolveStatus.FALLBACK if it == 0 else SolveStatus.SOLVED_INACCURATE
            break
        accepted = res
        Xq, Uq = qp.split(res.x)
        dX = Xq - Xg
        dX[0] = 0.0
        dU = Uq - Ug
        dS = qp.slacks(res.x) - Sg
        if s.max_iter == 1 and not s.line_search:  # real-time iteration: one full step
            Xg, Ug, Sg = Xg + dX, Ug + dU, Sg + dS
            status = SolveStatus.SOLVED if res.solved else SolveStatus.SOLVED_INACCURATE
            break
        # the full step, linearised there: needed by the merit function and by the next QP
        lin_t = linearize(Xg[:-1] + dX[:-1], Ug + dU)
        step = merit.search(Iterate(Xg, Ug, Sg), Iterate(dX, dU, dS), lin, lin_t, 2.0 * qp.dynamics_duals(res.y))
        if step.alpha == 0.0:  # the model overflowed along the whole step: stop at the last good iterate
            status = SolveStatus.MAX_ITER
            break
        Xg, Ug, Sg = step.point.X, step.point.U, step.point.S
        alpha = step.alpha
        used = damping
        damping = damping / 4.0 if alpha == 1.0 else max(4.0 * damping, s.damping)
        if damping < 1e-3 * s.damping:
            damping = 0.0
        if alpha == 1.0 and used == 0.0:
            lin = lin_t
            stat, defect = _kkt_residual(lin, step.previous, Xg, 2.0 * qp.dynamics_duals(res.y))
            if defect < s.tol_defect and stat < s.tol_kkt:
                status = SolveStatus.SOLVED
                break
        else:
            lin = None
            defect = np.abs(Xg[1:] - step.prediction).max()
        step_norm = alpha * max(np.abs(dX).max(), np.abs(dU).max())
        if step_norm < s.tol_step and defect < s.tol_defect:
            status = SolveStatus.SOLVED
            break
    qp.undamp()  # leave the undamped QP in the solver for the next step
    if res is None:  # pragma: no cover - max_iter >= 1 guarantees a solve
        raise ConfigurationError("sqp.max_iter: no QP was solved")
    return SQPOutcome(
        point=Iterate(Xg, Ug, Sg),
        status=status,
        last_qp=res,
        accepted_qp=accepted,
        qps=n_qp,
        iterations=total_iter,
        solve_time=total_time,
    )
