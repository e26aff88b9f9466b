"""The controller base: the QP lifecycle of one step, shared by every controller.

:class:`MPCController` reads the step's arguments (the measured state, the references, a
measured disturbance), lets the subclass write the numbers that changed
(:meth:`MPCController._prepare`), computes the steady target when no input reference is
given, warm-starts the QP from the shifted previous solution, solves it, and turns the
solution into a :class:`~convexmpc.control.solution.Solution` whose input is always within
the bounds; a failed QP gives the documented fallback plan.  The QP itself is a
:class:`~convexmpc.control.sparse_qp.SparseMPCQP`.

References.  Finite references of the right shape are accepted wherever they lie: a
reference outside the bounds is tracked as closely as the bounds allow and flagged in the
Solution (``reference_outside``), as an operator's set-point must not raise inside a control
loop.  Non-finite references and wrong shapes are refused, naming the argument.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.condensed_qp import MAX_CONDITION, CondensedMPCQP
from convexmpc.control.constraints import VariableScaling
from convexmpc.control.options import ControllerConfig
from convexmpc.control.problem import MPCProblem, References, as_weight
from convexmpc.control.solution import Lazy, Solution, SolveStatus
from convexmpc.control.sparse_qp import SparseMPCQP
from convexmpc.control.terminal import dlyap_terminal, is_definite, terminal_weight_for
from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, NotFiniteError
from convexmpc.model.linearization import AffineModel, steady_input
from convexmpc.model.protocol import Model
from convexmpc.qp.result import QPResult
from convexmpc.validation import as_trajectory, as_vector, inside

__all__ = ["MPCController", "Target"]

FloatArray = NDArray[np.float64]

#: ``(A, B, c, P)``: the dynamics and terminal weight a controller sets its QP up with.
Setup = tuple[FloatArray, FloatArray, FloatArray, FloatArray]

#: ``(x_s, u_s, exact)``: a steady target and whether it meets the output reference.
Target = tuple[FloatArray, FloatArray, bool]


def _tie_needed(A: FloatArray, B: FloatArray, C: FloatArray) -> bool:
    """True if ``C (I - A)^{-1} B`` does not have full column rank (or ``I - A`` is singular)."""
    nx, nu = B.shape
    if C.shape[0] < nu:
        return True
    try:
        G = C @ np.linalg.solve(np.eye(nx) - A, B)
    except np.linalg.LinAlgError:
        return True
    return bool(np.linalg.matrix_rank(G) < nu)


#: the clip ufunc itself: np.clip's Python wrapper costs more than the clipping of a small plan
_clip: Callable[..., FloatArray] = getattr(getattr(np, "_core", None), "umath", np).clip


def _plan_states(qp: SparseMPCQP, res: QPResult, x: FloatArray) -> FloatArray:
    """The states of a QP solution, ``X[0]`` the measured state exactly (a copy)."""
    X = qp.split(res.x)[0].copy()
    X[0] = x
    return X


def _input_rows(pr: MPCProblem) -> tuple[FloatArray, FloatArray]:
    """The input bounds as ``(N, nu)`` arrays: the plan is clipped without broadcasting."""
    shape = (pr.horizon, pr.nu)
    return np.broadcast_to(pr.u_min, shape).copy(), np.broadcast_to(pr.u_max, shape).copy()


def _largest(s: FloatArray) -> float:
    """The largest slack (0 without slacks; a slightly negative one from the solver counts as 0)."""
    return max(float(s.max()), 0.0) if s.size else 0.0


def _largest_slack(qp: SparseMPCQP, res: QPResult) -> float:
    """The largest slack of a QP solution."""
    return _largest(qp.slacks(res.x))


def _objective(res: QPResult, const: float) -> float:
    """The MPC cost of a QP solution: OSQP minimises half of it, without its constant."""
    return 2.0 * res.objective + const


def _max_violation(pr: MPCProblem, states: Lazy, U: FloatArray) -> float:
    """The largest violation of a soft constraint by a plan (its states computed once, shared with the Solution)."""
    return pr.max_violation(states.get(), U)


class MPCController:
    """Base class: one QP, set up once, updated in place every step.

    Parameters
    ----------
    model
        The prediction model (checked by ``config``).
    config
        The validated configuration (:meth:`ControllerConfig.build`).
    setup
        ``(A, B, c, P)`` to set the QP up with (shapes ``(nx, nx)`` or ``(N, nx, nx)``, ...).
    spec
        The constructor's own arguments (beyond ``model`` and the options), kept so that
        the controller can be saved, loaded and pickled.
    curvature
        Set the QP up with the ``(x_k, u_k)`` cost blocks (exact-Hessian SQP).

    Notes
    -----
    Subclasses override :meth:`_prepare` to write the numbers of a step (dynamics,
    terminal weight) before the solve and :meth:`_steady_target` to compute the target of
    their model, and may override :meth:`prediction_model` and :meth:`step_linearization`,
    through which an estimator and a target calculation (:class:`~convexmpc.OffsetFreeMPC`)
    use the controller's own predictor.
    """

    def __init__(
        self,
        model: Model,
        config: ControllerConfig,
        setup: Setup,
        spec: dict[str, Any] | None = None,
        *,
        curvature: bool = False,
    ) -> None:
        self.model = model
        self.config = config
        self.problem = pr = config.problem
        self.settings = config.settings
        self.warm_start_mode = config.warm_start
        self.horizon = pr.horizon
        self._spec = dict(spec or {})
        self._q_definite = is_definite(pr.state_weight)
        A, B, c, P = setup
        self.qp = self._new_qp(A, B, c, P, curvature=curvature, at=self.setup_state(model, config))
        #: the outputs do not fix the steady input (fewer outputs than inputs, or a rank-deficient
        #: steady-state gain at the setup point): the target then depends on the last input
        self._tie_needed = _tie_needed(A if np.ndim(A) == 2 else A[0], B if np.ndim(B) == 2 else B[0], pr.C)
        self._last: QPResult | None = None
        self._last_U: FloatArray | None = None
        self._last_X = None
        self._u_prev: FloatArray | None = None
        self._ref_key: tuple[object, ...] | None = None
        # one comparison per bound for a (x_ref, u_ref) pair of vectors; NaN fails it, and so
        # does inf as long as the bounds are finite (else the full check runs)
        self._ref_box = (pr.x_min - 1e-9, pr.x_max + 1e-9, pr.u_min - 1e-9, pr.u_max + 1e-9)
        self._ref_box_finite = all(np.isfinite(b).all() for b in self._ref_box)
        self._u_rows = _input_rows(pr)
        self._uses_prev = pr.du_weight is not None or pr.rate_limited
        self._refs_in: tuple[FloatArray, FloatArray | None, bool, bool] = (np.zeros((pr.horizon + 1, pr.ny)), None, True, False)
        self._refs: References | None = None  # the references in the QP, until an input of them changes
        self._target: Target | None = None
        self._target_at: bytes = b""

    # ---- setup helpers -------------------------------------------------------------------
    def _new_qp(
        self,
        A: FloatArray,
        B: FloatArray,
        c: FloatArray,
        P: FloatArray,
        *,
        curvature: bool = False,
        at: tuple[FloatArray, str] | None = None,
    ) -> SparseMPCQP:
        """The QP of the configured form (sparse and OSQP, or condensed and DAQP) set up with these numbers.

        ``at`` is the setup state (for ``scaling="auto"``).
        """
        if self.config.backend == "daqp":
            auto = self.config.auto_backend
            qp = CondensedMPCQP(self.problem, A, B, c, P, self.settings, curvature=curvature, warn_condition=not auto)
            if not (auto and qp.condition > MAX_CONDITION):
                return qp
            self.config = dataclasses.replace(self.config, backend="osqp")  # "auto": not condensed when DAQP cannot be trusted
        scale = self.variable_scale(self.config, at)
        return SparseMPCQP(self.problem, A, B, c, P, self.settings, curvature=curvature, scale=scale)

    @staticmethod
    def variable_scale(config: ControllerConfig, at: tuple[FloatArray, str] | None) -> tuple[FloatArray, FloatArray] | None:
        """The QP's variable magnitudes ``(x, u)`` from ``config.scaling`` (``"auto"``: at the setup state ``at``)."""
        sc = config.scaling
        if sc is None:
            return None
        if isinstance(sc, str):
            pr = config.problem
            sc = VariableScaling.auto(pr.x_min, pr.x_max, pr.u_min, pr.u_max, None if at is None else at[0])
        return sc.x, sc.u

    @staticmethod
    def setup_state(model: Model, config: ControllerConfig) -> tuple[FloatArray, str] | None:
        """Where the QP is set up, and how that point was chosen: ``x_setup``, else ``model.nominal_state``.

        None when neither is given.
        """
        if config.x_setup is not None:
            return config.x_setup, "x_setup"
        nominal = getattr(model, "nominal_state", None)
        if nominal is not None:
            return np.asarray(nominal, dtype=np.float64), "the model's nominal_state"
        return None

    @staticmethod
    def setup_at(
        model: Model,
        config: ControllerConfig,
        linearize: Callable[[FloatArray, FloatArray], AffineModel],
        at: tuple[FloatArray, str] | None = None,
    ) -> Setup:
        """``(A, B, c, P)`` of ``linearize`` at the setup point and its steady input.

        The setup point is ``at`` (a state and how it was chosen), else
        :meth:`setup_state`, else the middle of the (finite) state bounds; ``P`` is the fixed
        terminal weight of ``config``, else :func:`~convexmpc.control.terminal.terminal_weight_for`
        the linearisation.

        Raises
        ------
        ConfigurationError
            If the model, its steady input or its linearisation is not finite there (an
            exponential that overflows far from the operating range), naming the point.
        """
        pr = config.problem
        if at is None:
            at = MPCController.setup_state(model, config)
        if at is None:
            mid = 0.5 * (np.where(np.isfinite(pr.x_min), pr.x_min, 0.0) + np.where(np.isfinite(pr.x_max), pr.x_max, 0.0))
            at = (mid, "the middle of the state bounds")
        x0, where = at
        u0 = np.full(pr.nu, np.nan)
        problem = ""
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            try:
                u0 = steady_input(model, x0)
                lin = linearize(x0, u0)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError) as exc:
                problem = f"its evaluation failed ({exc})"
        if not problem:
            bad = [n for n, v in (("steady input", u0), ("A", lin.A), ("B", lin.B), ("c", lin.c)) if not np.isfinite(v).all()]
            problem = f"non-finite {', '.join(bad)}" if bad else ""
        if problem:
            raise ConfigurationError(
                f"x_setup: the setup linearisation at {where} (x = {np.array2string(x0, precision=4)}) gives {problem}; "
                "pass x_setup= a state where the model is finite (near the operating point)"
            )
        P = terminal_weight_for(lin.A, lin.B, pr.state_weight, pr.R) if config.P is None else config.P
        return lin.A, lin.B, lin.c, P

    # ---- hooks ---------------------------------------------------------------------------
    #: True for a controller whose :meth:`_prepare` writes something (a step of LMPC skips the call).
    _prepares: bool = False

    def _prepare(self, x: FloatArray, u_seed: FloatArray) -> None:
        """Write step-dependent numbers (dynamics, terminal weight) before the solve.

        ``u_seed`` is the last applied input, or before the first step the first input
        reference (else the input that best holds ``x`` at rest).  A subclass that
        overrides it sets :attr:`_prepares`.
        """

    def _steady_target(self, y_ref: FloatArray, d: FloatArray, x: FloatArray, u_seed: FloatArray) -> Target:
        """The steady target ``(x_s, u_s, exact)`` of the model with disturbance ``d`` for the output reference ``y_ref``."""
        raise NotImplementedError

    def prediction_model(self) -> Model:
        """The one-step model this controller predicts with (its own model unless a subclass says otherwise)."""
        return self.model

    def step_linearization(self, x: ArrayLike, u_ref: ArrayLike | None) -> AffineModel | None:
        """The affine model the next :meth:`step` from ``x`` will predict with, if one model serves every stage.

        None for controllers whose prediction is not one affine model chosen at the
        measured state (LMPC's is fixed, see :meth:`prediction_model`; the SQP's changes
        within the step).
        """
        return None

    def evaluated_at(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """``(f(x, u), d f/dx (x, u))`` of :meth:`prediction_model` where the last :meth:`step` evaluated it there, else None.

        For a state estimator's time update after the step (``x`` the state the step was
        given, ``u`` the input it returned): a controller that linearised its model at that
        point hands the evaluation over instead of the estimator repeating it.  ``x`` and
        ``u`` must equal the evaluated point bit for bit; the values equal the model's own
        evaluation there to rounding.  The base class keeps none.
        """
        return None

    # ---- public API ------------------------------------------------------------------------
    def reset(self, u_prev: ArrayLike | None = None) -> None:
        """Forget the previous solution (the next step starts cold) and set the last applied input.

        Parameters
        ----------
        u_prev
            ``u_{-1}``, the input applied before the next step (the rate terms of its first
            stage use it); None: none (no rate term or limit at stage 0 until a step returns).
        """
        self._last = None
        self._last_U = None
        self._last_X = None
        self._target = None
        self._refs = None
        self._u_prev = None if u_prev is None else as_vector("u_prev", u_prev, self.problem.nu).copy()
        self.qp.cold_start()

    @property
    def last_input(self) -> FloatArray | None:
        """``u_{-1}``: the input this controller returned last (or set by :meth:`reset`); None before."""
        return None if self._u_prev is None else self._u_prev.copy()

    @property
    def disturbance(self) -> FloatArray:
        """The additive disturbance ``d`` in the prediction ``x_{k+1} = f(x_k, u_k) + d`` (a copy)."""
        return self.qp.disturbance

    def set_disturbance(self, d: ArrayLike) -> None:
        """Predict with ``x_{k+1} = f(x_k, u_k) + d`` from now on (offset-free MPC); ``d`` shape ``(nx,)``."""
        self.qp.set_disturbance(as_vector("d", d, self.problem.nx).copy(), self.qp._d_preview)

    @property
    def terminal_weight(self) -> FloatArray:
        """The terminal weight ``P`` currently in the QP (a copy)."""
        return self.qp.terminal_weight.copy()

    def step(
        self,
        x: ArrayLike,
        y_ref: ArrayLike | None = None,
        u_ref: ArrayLike | None = None,
        *,
        d: ArrayLike | None = None,
        x_ref: ArrayLike | None = None,
    ) -> Solution:
        """Solve the MPC problem from the measured state ``x``.

        Parameters
        ----------
        x
            Measured state, shape ``(nx,)``; may lie outside the state bounds.
        y_ref
            Reference of the tracked outputs (the states by default), shape ``(ny,)``
            (constant) or ``(N+1, ny)`` (a preview over the horizon).  It may be passed as
            ``x_ref`` when every state is tracked (the paper's full-state references).
        u_ref
            Input reference, shape ``(nu,)`` or ``(N, nu)``.  None: the controller computes
            the steady state and input that reach ``y_ref`` (its last row) within the bounds
            (least squares in ``Q`` where it cannot be reached exactly, reported in the
            Solution) and tracks them.
        d
            Measured disturbance in the prediction ``x_{k+1} = f(x_k, u_k) + d_k``, shape
            ``(nx,)`` (constant) or ``(N, nx)``; None: none.
        x_ref
            The state reference, another name of ``y_ref`` (give one of them).

        Returns
        -------
        Solution
            The plan; ``u`` is within the input bounds whatever the solver did.
        """
        xv = self._read_step(x, y_ref, u_ref, d, x_ref)
        qp = self.qp
        if self._prepares:
            self._prepare(xv, self._u_seed(xv))
        refs = self._references(xv)
        qp.set_state(xv)
        qp.flush()
        self._start_qp()
        sol = self._finish(qp.solve(), xv, refs)
        self._u_prev = sol.u
        return sol

    def _start_qp(self) -> None:
        """Warm start of a step's first QP, by ``warm_start``."""
        if self.warm_start_mode == "shift":
            self.qp.warm_start(self._last, shift=True)
        elif self.warm_start_mode == "none":
            self.qp.cold_start(at_solve=True)

    # ---- arguments -------------------------------------------------------------------------
    def _read_step(
        self, x: ArrayLike, y_ref: ArrayLike | None, u_ref: ArrayLike | None, d: ArrayLike | None, x_ref: ArrayLike | None = None
    ) -> FloatArray:
        """Check the step's arguments; references are checked again only when they change."""
        pr = self.problem
        N = self.horizon
        name = "x_ref" if x_ref is not None or pr.identity_outputs else "y_ref"
        if (y_ref is None) == (x_ref is None):
            raise ConfigurationError(f"{name}: expected one reference (y_ref, or x_ref for a state reference)")
        if x_ref is not None:
            if not pr.identity_outputs:
                raise ConfigurationError("x_ref: this controller tracks outputs (outputs=); pass y_ref of shape (ny,)")
            y_ref = x_ref
        xv = as_vector("x", x, pr.nx)
        yr_in = np.asarray(y_ref, dtype=np.float64)
        ur_in = None if u_ref is None else np.asarray(u_ref, dtype=np.float64)
        key = (yr_in.shape, yr_in.tobytes(), None if ur_in is None else (ur_in.shape, ur_in.tobytes()))
        if key != self._ref_key:
            if ur_in is not None and pr.identity_outputs and self._ref_box_finite and yr_in.shape == (pr.nx,):
                xlo, xhi, ulo, uhi = self._ref_box
                fast = ur_in.shape == (pr.nu,) and inside(yr_in, xlo, xhi) and inside(ur_in, ulo, uhi)
            else:
                fast = False
            if fast:  # the usual case (offset-free MPC's new target every step): two vectors inside the box
                yr = np.empty((N + 1, pr.nx))
                yr[:] = yr_in
                assert ur_in is not None
                ur: FloatArray | None = np.empty((N, pr.nu))
                ur[:] = ur_in  # type: ignore[index]
                outside = False
            else:
                yr = as_trajectory(name, yr_in, N + 1, pr.ny)
                ur = None if ur_in is None else as_trajectory("u_ref", ur_in, N, pr.nu)
                outside = self._outside_bounds(yr, ur)
            constant = yr_in.ndim == 1 and (ur_in is None or ur_in.ndim == 1)
            self._refs_in = (yr, ur, constant, outside)
            self._ref_key = key
            self._target = None
            self._refs = None
        if d is not None:
            self.qp.set_measured_disturbance(as_trajectory("d", d, N, pr.nx))
        elif self.qp._d_preview is not None:
            self.qp.set_measured_disturbance(None)
        return xv

    def _outside_bounds(self, yr: FloatArray, ur: FloatArray | None) -> bool:
        """True if a state reference (every state tracked) or an input reference leaves its bounds."""
        pr = self.problem
        tol = 1e-9
        out = False
        if pr.identity_outputs:
            out = bool((yr < pr.x_min - tol).any() or (yr > pr.x_max + tol).any())
        if ur is not None:
            out = out or bool((ur < pr.u_min - tol).any() or (ur > pr.u_max + tol).any())
        return out

    def _u_seed(self, x: FloatArray) -> FloatArray:
        """The last applied input, else the first input reference (clipped), else the input that best holds ``x``."""
        if self._u_prev is not None:
            return self._u_prev
        pr = self.problem
        ur = self._refs_in[1]
        if ur is not None:
            return np.clip(ur[0], pr.u_min, pr.u_max)
        return steady_input(self.model, np.clip(x, pr.x_min, pr.x_max))

    def _references(self, x: FloatArray) -> References:
        """The references of this step, with the steady target when no input reference was given."""
        pr = self.problem
        yr, ur, constant, _ = self._refs_in
        u_prev = self._u_prev if self._uses_prev else None
        if ur is None or not pr.identity_outputs:
            key = self._target_key(x)
            if self._target is None or key != self._target_at:
                d = self.qp.disturbance
                if self.qp._d_preview is not None:
                    d = d + self.qp._d_preview[-1]
                self._target = self._steady_target(yr[-1], d, x, self._u_seed(x))
                self._target_at = key
                self._refs = None
        refs = self._refs
        if refs is None or (u_prev is not None and (refs.u_prev is None or not np.array_equal(refs.u_prev, u_prev))):
            if ur is None:
                assert self._target is not None
                xs, us, _ = self._target
                u_rows = np.empty((pr.horizon, pr.nu))
                u_rows[:] = us
                refs = References(yr, u_rows, xs, u_prev, constant)
            elif pr.identity_outputs:
                refs = References(yr, ur, yr[pr.horizon], u_prev, constant)
            else:
                assert self._target is not None
                refs = References(yr, ur, self._target[0], u_prev, constant)
            self._refs = refs
            self.qp.set_references(refs)
        return refs

    def _target_key(self, x: FloatArray) -> bytes:
        """What the steady target depends on besides the references: the disturbance and the last input."""
        key = self.qp._d.tobytes()
        if self.qp._d_preview is not None:
            key += self.qp._d_preview[-1].tobytes()
        if self._u_prev is not None and self._tie_needed:
            key += self._u_prev.tobytes()
        return key

    def _lyapunov_or_keep(self, A: FloatArray) -> FloatArray:
        """``P - A^T P A = C^T Q C`` for this step's ``A``; the weight in use if ``A`` is not Schur stable.

        A model linearised far from its data (a network outside its training range) can
        have an unstable Jacobian, or one that is not finite; the controller then keeps its
        previous terminal weight rather than fail mid-run (a non-finite Jacobian also reaches
        the QP's dynamics, whose check refuses the QP: the step falls back).
        """
        try:
            return dlyap_terminal(A, self.problem.state_weight, q_definite=self._q_definite)
        except (BoundsError, NotFiniteError):
            return self.qp.terminal_weight

    # ---- results ---------------------------------------------------------------------------
    def _finish(self, res: QPResult, x: FloatArray, refs: References) -> Solution:
        pr = self.problem
        qp = self.qp
        if res.acceptable:
            U = _clip(qp.plan_inputs(res), *self._u_rows)
            status = SolveStatus.SOLVED if res.solved else SolveStatus.SOLVED_INACCURATE
            self._last = res
            self._last_U = U
            # the plan's states, its cost and its largest slack are computed when read (a closed loop needs only u)
            states = Lazy(_plan_states, qp, res, x.copy())
            obj = Lazy(_objective, res, qp.objective_constant)
            if pr.n_row_slack == 0:
                slack = Lazy(_largest_slack, qp, res)
            else:
                slack = Lazy(_max_violation, pr, states, U)
            self.__dict__["_last_states"] = states  # the _last_X property's storage (its setter, inline: the hot path)
            return self._solution(states, U, status, res.iterations, res.solve_time, res.description, obj, 1, slack, lazy=True)
        X, U = self._fallback_plan(x, refs.u)
        self._last = None
        qp.cold_start()
        obj_value = pr.cost(X, U, refs, qp.terminal_weight).value
        return self._solution(
            X, U, SolveStatus.FALLBACK, res.iterations, res.solve_time, res.description, obj_value, 1, pr.max_violation(X, U)
        )

    @property
    def _last_X(self) -> FloatArray | None:
        """The states of the last plan (None before one); a :class:`Lazy` may stand for them until read."""
        value: FloatArray | Lazy | None = self.__dict__.get("_last_states")
        if type(value) is Lazy:
            value = self.__dict__["_last_states"] = value.get()
        return value  # type: ignore[return-value]

    @_last_X.setter
    def _last_X(self, value: FloatArray | Lazy | None) -> None:
        self.__dict__["_last_states"] = value

    def _solution(
        self,
        X: FloatArray | Lazy,
        U: FloatArray,
        status: SolveStatus,
        iterations: int,
        solve_time: float,
        qp_status: str,
        objective: float | Lazy,
        sqp_iterations: int,
        max_slack: float | Lazy,
        *,
        lazy: bool = False,
    ) -> Solution:
        target = self._target if self._refs_in[1] is None else None
        exact = True if target is None else target[2]
        fields = {
            "u": U[0].copy(),
            "X": X,
            "U": U,
            "status": status,
            "iterations": iterations,
            "solve_time": solve_time,
            "qp_status": qp_status,
            "objective": objective,
            "sqp_iterations": sqp_iterations,
            "max_slack": max_slack,
            "x_target": None if target is None else target[0],
            "u_target": None if target is None else target[1],
            "target_exact": exact,
            "reference_outside": self._refs_in[3] or not exact,
            "rate_conflict": self.qp.rate_conflict,
        }
        return Solution._of(lazy, fields)

    def _fallback_plan(self, x: FloatArray, ur: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Plan used when the QP fails: the previous plan shifted by one step, else the reference input.

        Inputs are clipped to the bounds; the predicted states are the model's response
        to them from the measured state (so the reported objective is that plan's cost).
        """
        pr = self.problem
        N = self.horizon
        if self._last_U is not None:
            U = np.concatenate([self._last_U[1:], self._last_U[-1:]], axis=0)
        else:
            U = np.array(ur, dtype=np.float64)
        U = np.clip(U, pr.u_min, pr.u_max)
        d = self.qp.disturbance
        preview = self.qp._d_preview
        X = np.empty((N + 1, pr.nx))
        X[0] = x
        for k in range(N):
            X[k + 1] = self.model.step(X[k], U[k]) + d + (0.0 if preview is None else preview[k])
        self._last_U, self._last_X = U, X
        return X, U

    # ---- saving, loading, pickling ----------------------------------------------------------
    @property
    def spec(self) -> dict[str, Any]:
        """The constructor arguments of this controller beyond the model (a copy)."""
        return dict(self._spec)

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickle the constructor arguments and the model; the solver is rebuilt on unpickling."""
        from convexmpc.control.persistence import rebuild

        return rebuild, (type(self), self.model, self.spec)

    def save(self, path: str) -> None:
        """Write a JSON description of this controller (problem, settings, model identity) to ``path``.

        Load it with :func:`convexmpc.load_controller` and the same model.  The solver's
        memory (warm start, last input) is not saved.
        """
        from convexmpc.control.persistence import save_controller

        save_controller(self, path)

    def _check_dims(self, name: str, value: FloatArray, shape: tuple[int, ...]) -> None:
        if value.shape != shape:
            raise DimensionError(f"{name}: expected shape {shape}, got {value.shape}")

    # ---- online changes -----------------------------------------------------------------
    def set_weights(self, *, Q: ArrayLike | None = None, R: ArrayLike | None = None, du_weight: ArrayLike | None = None) -> None:
        """Change the weights online: the numbers are written into the built QP, the warm start is kept.

        The result equals a controller built with the new weights (up to the solver's
        tolerance).  A default terminal weight follows the new ``Q``.

        Raises
        ------
        ConfigurationError
            For ``du_weight`` on a controller built without one (the rate weight adds entries
            to the QP's pattern: pass ``du_weight=`` at construction, zero if need be).
        WeightError, DimensionError
            For weights of the wrong shape or not positive (semi-)definite.
        """
        pr = self.problem
        if du_weight is not None and pr.du_weight is None:
            raise ConfigurationError(
                "du_weight: this controller was built without an input-rate weight; pass du_weight= at construction "
                "(a zero matrix is allowed) to change it online"
            )
        changes: dict[str, Any] = {}
        if Q is not None:
            changes["Q"] = as_weight("Q", Q, pr.ny, strict=False)
        if R is not None:
            changes["R"] = as_weight("R", R, pr.nu, strict=True)
        if du_weight is not None:
            changes["du_weight"] = as_weight("du_weight", du_weight, pr.nu, strict=False)
        if changes:
            self._apply(dataclasses.replace(pr, **changes), changes)

    def set_bounds(
        self,
        *,
        x_min: ArrayLike | None = None,
        x_max: ArrayLike | None = None,
        u_min: ArrayLike | None = None,
        u_max: ArrayLike | None = None,
        du_min: ArrayLike | None = None,
        du_max: ArrayLike | None = None,
    ) -> None:
        """Change bounds online: the numbers are written into the built QP, the warm start is kept.

        ``x_min``, ``x_max`` (``±inf`` allowed), ``u_min``, ``u_max`` (finite) and the rate
        limits (only on a controller built with rate limits).  The model's own bounds are not
        changed; the new ones apply to the plan.

        Raises
        ------
        ConfigurationError
            For rate limits on a controller built without them.
        BoundsError, DimensionError
            For bounds of the wrong shape, NaN, or lower above upper.
        """
        pr = self.problem
        if (du_min is not None or du_max is not None) and not pr.rate_limited:
            raise ConfigurationError(
                "du_min/du_max: this controller was built without rate limits; pass du_min=/du_max= at construction "
                "(infinite limits are allowed) to change them online"
            )
        given = {"x_min": x_min, "x_max": x_max, "u_min": u_min, "u_max": u_max, "du_min": du_min, "du_max": du_max}
        changes: dict[str, Any] = {k: np.asarray(v, dtype=np.float64) for k, v in given.items() if v is not None}
        if changes:
            self._apply(dataclasses.replace(pr, **changes), changes)

    def _apply(self, problem: Any, changes: dict[str, Any]) -> None:
        """Write a problem of the same structure into the QP (weights, bounds)."""
        self.problem = problem
        self.config = dataclasses.replace(self.config, problem=problem)
        self._spec.update(changes)
        self._q_definite = is_definite(problem.state_weight)
        self._ref_box = (problem.x_min - 1e-9, problem.x_max + 1e-9, problem.u_min - 1e-9, problem.u_max + 1e-9)
        self._ref_box_finite = all(np.isfinite(b).all() for b in self._ref_box)
        self._u_rows = _input_rows(problem)
        self.qp.set_problem(problem)
        if self.config.P is None:
            self._default_terminal_changed()
        self._target = None
        self._refs = None
        self._ref_key = None  # the references' flags depend on the bounds

    def _default_terminal_changed(self) -> None:
        """The weights changed and the terminal weight is the default: recompute it where it is fixed (LMPC)."""
