r"""The optimal control problem, described once and checked in one place.

An :class:`MPCProblem` holds everything that fixes the *structure* of the QP: dimensions,
horizon, outputs, weights, bounds, rate limits, general and terminal constraints and how
they are softened.  The numbers that change from step to step (measured state, references,
linearisations, terminal weight, the last applied input) are not part of it; they are
written into the QP by the controllers.  All shape and definiteness checks happen here, with
messages that give the shapes.

The problem every controller solves at each step (the SQP of NLMPC and NN-MPC with
``f = model.step``, the linear MPCs with an affine ``f``):

.. math::

    \min_{x, u, s}\; \|x_N - x_s\|_P^2
        + \sum_{k=0}^{N-1} \|C x_k - y^r_k\|_Q^2 + \|u_k - u^r_k\|_R^2 + \|u_k - u_{k-1}\|_S^2
        + \sum \ell_1^T s + s^T \operatorname{diag}(q)\, s

    \text{s.t.}\; x_0 = x_m,\; x_{k+1} = f(x_k, u_k) + d_k,\;
        u_{\min} \le u_k \le u_{\max},\; \Delta u_{\min} \le u_k - u_{k-1} \le \Delta u_{\max},

    x_{\min} - s \le x_k \le x_{\max} + s\ (k \ge 1),\;
        l - s \le E x_k + F u_k \le h + s,\; \text{terminal: } x_N = x_s \text{ or } l_N \le E_N x_N \le h_N

with ``C`` the tracked outputs (the identity by default), the rate term and rate limits only
where given (``u_{-1}`` the last applied input; no term at ``k = 0`` before there is one),
and slacks ``s`` only on the softened constraints (the state bounds by default).  ``x_s`` is
the steady state the controller aims at: the reference's last state, or the steady target
it computes from ``y^r`` when no input reference is given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.constraints import ConstraintRows, LinearConstraint, SoftConstraints, bound_scale
from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, WeightError
from convexmpc.validation import check_positive_int, check_psd

__all__ = ["CostEvaluation", "MPCProblem", "References", "SoftConstraints", "as_outputs", "as_weight"]

FloatArray = NDArray[np.float64]


def _bound(name: str, value: ArrayLike, size: int) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric vector of shape ({size},), got {value!r}") from exc
    if arr.shape == ():
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise DimensionError(f"{name}: expected shape ({size},), got {arr.shape}")
    if np.isnan(arr).any():
        raise BoundsError(f"{name}: expected numbers or +-inf, got NaN")
    out = arr.copy()
    out.flags.writeable = False
    return out


def as_weight(name: str, value: ArrayLike, size: int, *, strict: bool) -> FloatArray:
    """``value`` as a read-only symmetric PSD weight ``(size, size)`` (a vector is a diagonal); errors name ``name``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric ({size}, {size}) matrix or ({size},) diagonal, got {value!r}") from exc
    if arr.ndim == 1 and arr.shape == (size,):
        arr = np.diag(arr)
    if arr.shape != (size, size):
        raise DimensionError(f"{name}: expected shape ({size}, {size}) (or a diagonal of shape ({size},)), got {arr.shape}")
    out = check_psd(name, arr, strict=strict)
    out.flags.writeable = False
    return out


def as_outputs(value: ArrayLike | None, nx: int) -> FloatArray:
    """The output matrix ``(ny, nx)`` (the identity for None; a vector is one row), read-only."""
    if value is None:
        C = np.eye(nx)
    else:
        try:
            C = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DimensionError(f"outputs: expected a numeric (ny, {nx}) matrix, got {value!r}") from exc
        if C.ndim == 1:
            C = C[None, :]
        if C.ndim != 2 or C.shape[1] != nx or C.shape[0] < 1:
            raise DimensionError(f"outputs: expected shape (ny, {nx}) with ny >= 1, got {C.shape}")
        if not np.isfinite(C).all():
            raise DimensionError("outputs: expected finite entries")
    C.flags.writeable = False
    return C


@dataclass(frozen=True, eq=False)
class References:
    """The references of one step, as the QP uses them.

    Attributes
    ----------
    y : ndarray, shape (N+1, ny)
        Output references (rows ``0..N-1`` enter the stage cost).
    u : ndarray, shape (N, nu)
        Input references.
    x_terminal : ndarray, shape (nx,)
        ``x_s`` of the terminal cost and of ``terminal="equality"``.
    u_prev : ndarray or None
        ``u_{-1}`` of the rate term and the rate limits of stage 0 (None: none yet).
    constant : bool
        Each of ``y`` and ``u`` is one vector held over the horizon.
    """

    y: FloatArray
    u: FloatArray
    x_terminal: FloatArray
    u_prev: FloatArray | None = None
    constant: bool = False

    @cached_property
    def states(self) -> FloatArray:
        """Rows ``0..N-1`` of ``y``, then ``x_terminal``: the state references of a cost whose outputs are the states."""
        return np.concatenate([self.y[: len(self.u)], self.x_terminal[None, :]])


@dataclass(frozen=True, eq=False)
class CostEvaluation:
    """The cost of a plan and half its gradients (the scaling of OSQP's ``J / 2``).

    Attributes
    ----------
    value : float
        ``J`` of the module docstring, with the slack penalty of the softened constraints.
    grad_x, grad_u, grad_s : ndarray
        Half the gradient of ``J`` in the states ``(N+1, nx)``, the inputs ``(N, nu)`` and the
        slacks ``(n_slack,)`` (in the order of :meth:`MPCProblem.slack_values`).
    """

    value: float
    grad_x: FloatArray
    grad_u: FloatArray
    grad_s: FloatArray


@dataclass(frozen=True, eq=False)
class MPCProblem:
    r"""Structure of the MPC problem of the module docstring.

    Parameters
    ----------
    nx, nu
        Numbers of states and inputs.
    horizon
        Prediction horizon ``N >= 1``.
    Q, R
        Stage weights, symmetric positive semi-definite (``R`` definite); ``Q`` is over the
        outputs, ``(ny, ny)``; a vector is taken as a diagonal.
    x_min, x_max, u_min, u_max
        Box bounds (``±inf`` allowed for the states; the input bounds must be finite).
    soft
        None: hard state bounds (the QP is infeasible from a state the dynamics cannot bring
        back inside in one step).  A :class:`~convexmpc.control.constraints.SoftConstraints`:
        slack variables soften the state bounds with an exact penalty (per-state weights
        allowed).
    outputs
        ``C``, ``(ny, nx)``: the tracked outputs ``y = C x`` (default: every state).
    du_weight
        ``S``, ``(nu, nu)`` (or a diagonal): weight of the input rate ``u_k - u_{k-1}``.
    du_min, du_max
        Limits of the input rate (``(nu,)`` or scalars; hard: actuator limits).
    constraints
        :class:`~convexmpc.control.constraints.LinearConstraint` objects.
    terminal
        None, ``"equality"`` (``x_N = x_s``) or a :class:`LinearConstraint` on ``x_N``.
    """

    nx: int
    nu: int
    horizon: int
    Q: FloatArray
    R: FloatArray
    x_min: FloatArray
    x_max: FloatArray
    u_min: FloatArray
    u_max: FloatArray
    soft: SoftConstraints | None = None
    outputs: FloatArray | None = None
    du_weight: FloatArray | None = None
    du_min: FloatArray | None = None
    du_max: FloatArray | None = None
    constraints: Sequence[LinearConstraint | ConstraintRows] = ()
    terminal: str | LinearConstraint | ConstraintRows | None = None
    #: the state-bound penalty weights per state (absolute; set from ``soft``)
    state_l1: FloatArray = field(init=False, repr=False)
    state_quadratic: FloatArray = field(init=False, repr=False)
    #: the general constraints as groups of rows bound to the dimensions
    constraint_rows: tuple[ConstraintRows, ...] = field(init=False, repr=False)
    #: the terminal set's rows (None: no terminal set; see ``terminal_equality``)
    terminal_rows: ConstraintRows | None = field(init=False, repr=False)

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        nx = check_positive_int("nx", self.nx)
        nu = check_positive_int("nu", self.nu)
        N = check_positive_int("horizon", self.horizon)
        C = as_outputs(self.outputs, nx)
        object.__setattr__(self, "outputs", C)
        object.__setattr__(self, "Q", as_weight("Q", self.Q, C.shape[0], strict=False))
        object.__setattr__(self, "R", as_weight("R", self.R, nu, strict=True))
        for name, size in (("x_min", nx), ("x_max", nx), ("u_min", nu), ("u_max", nu)):
            object.__setattr__(self, name, _bound(name, getattr(self, name), size))
        if (self.x_min > self.x_max).any():
            raise BoundsError(f"x_min/x_max: expected x_min <= x_max, got {self.x_min} and {self.x_max}")
        if (self.u_min > self.u_max).any():
            raise BoundsError(f"u_min/u_max: expected u_min <= u_max, got {self.u_min} and {self.u_max}")
        if not (np.isfinite(self.u_min).all() and np.isfinite(self.u_max).all()):
            raise BoundsError("u_min/u_max: expected finite input bounds (a controller must return a bounded input)")
        if self.soft is not None and not isinstance(self.soft, SoftConstraints):
            raise WeightError(f"soft: expected a SoftConstraints instance or None, got {type(self.soft).__name__}")
        if self.soft is not None:
            l1, q = self.soft.weights("soft", bound_scale(self.x_min, self.x_max))
        else:
            l1 = q = np.zeros(0)
        object.__setattr__(self, "state_l1", l1)
        object.__setattr__(self, "state_quadratic", q)
        if self.du_weight is not None:
            object.__setattr__(self, "du_weight", as_weight("du_weight", self.du_weight, nu, strict=False))
        for name in ("du_min", "du_max"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _bound(name, getattr(self, name), nu))
        if self.du_min is not None or self.du_max is not None:
            if self.du_min is None:
                object.__setattr__(self, "du_min", _bound("du_min", -np.inf, nu))
            if self.du_max is None:
                object.__setattr__(self, "du_max", _bound("du_max", np.inf, nu))
            assert self.du_min is not None and self.du_max is not None  # for the type checker
            if (self.du_min > self.du_max).any() or (self.du_min > 0).any() or (self.du_max < 0).any():
                raise BoundsError(f"du_min/du_max: expected du_min <= 0 <= du_max, got {self.du_min} and {self.du_max}")
        given = self.constraints
        object.__setattr__(self, "constraints", (given,) if isinstance(given, LinearConstraint) else tuple(given))
        object.__setattr__(self, "constraint_rows", self._bind_constraints(nx, nu, N))
        object.__setattr__(self, "terminal_rows", self._bind_terminal(nx, nu, N))

    def _bind_constraints(self, nx: int, nu: int, N: int) -> tuple[ConstraintRows, ...]:
        out: list[ConstraintRows] = []
        for i, c in enumerate(self.constraints):
            if isinstance(c, ConstraintRows):
                out.append(c)
            elif isinstance(c, LinearConstraint):
                out.extend(c.bind(f"constraints[{i}]", nx, nu, N))
            else:
                raise ConfigurationError(f"constraints[{i}]: expected a LinearConstraint, got {type(c).__name__}")
        return tuple(out)

    def _bind_terminal(self, nx: int, nu: int, N: int) -> ConstraintRows | None:
        t = self.terminal
        if t is None:
            return None
        if isinstance(t, ConstraintRows):
            return t
        if isinstance(t, str):
            if t != "equality":
                raise ConfigurationError(f"terminal: expected None, 'equality' or a LinearConstraint on x_N, got {t!r}")
            return None
        if isinstance(t, LinearConstraint):
            (rows,) = t.bind("terminal", nx, nu, N, terminal=True)
            return rows
        raise ConfigurationError(f"terminal: expected None, 'equality' or a LinearConstraint on x_N, got {type(t).__name__}")

    # ---- derived sizes and weights -------------------------------------------------------
    @property
    def C(self) -> FloatArray:
        """The output matrix ``(ny, nx)``."""
        assert self.outputs is not None
        return self.outputs

    @cached_property  # computed once: read on every step
    def ny(self) -> int:
        """Number of tracked outputs."""
        return int(self.C.shape[0])

    @cached_property  # computed once: read on every step
    def identity_outputs(self) -> bool:
        """True when every state is tracked (``C`` is the identity)."""
        return self.ny == self.nx and bool(np.array_equal(self.C, np.eye(self.nx)))

    @cached_property
    def state_weight(self) -> FloatArray:
        """``C^T Q C``: the weight of the stage cost on the state."""
        return self.Q if self.identity_outputs else self.C.T @ self.Q @ self.C

    @cached_property  # computed once: read on every step
    def rate_limited(self) -> bool:
        """True when the input rate has limits."""
        return self.du_min is not None

    @cached_property  # computed once: read on every step
    def terminal_equality(self) -> bool:
        """True for ``terminal="equality"``: ``x_N = x_s``."""
        return self.terminal == "equality"

    @property
    def row_groups(self) -> tuple[ConstraintRows, ...]:
        """Every group of general constraint rows, the terminal set's last."""
        if self.terminal_rows is not None:
            return (*self.constraint_rows, self.terminal_rows)
        return self.constraint_rows

    @cached_property  # computed once: read on every step
    def n_state_slack(self) -> int:
        """Slacks of soft state bounds: ``N nx``, or 0 for hard bounds."""
        return 0 if self.soft is None else self.horizon * self.nx

    @cached_property  # computed once: read on every step
    def n_row_slack(self) -> int:
        """Slacks of the soft general rows: one per row and stage."""
        return sum(g.m * len(g.stages) for g in self.row_groups if g.soft)

    @cached_property  # computed once: read on every step
    def n_slack(self) -> int:
        """Number of slack variables (state bounds first, then the soft rows, by group, stage and row)."""
        return self.n_state_slack + self.n_row_slack

    # ---- evaluation of a plan --------------------------------------------------------------
    def violation(self, X: FloatArray) -> FloatArray:
        """State-bound violation ``max(0, x_min - x_k, x_k - x_max)`` of ``X[1:]`` (shape ``(N, nx)``)."""
        X = np.asarray(X, dtype=np.float64)
        return np.maximum(0.0, np.maximum(self.x_min - X[1:], X[1:] - self.x_max))

    def row_values(self, X: FloatArray, U: FloatArray) -> list[FloatArray]:
        """``E x_k + F u_k`` of every row group at its stages, each ``(len(stages), m)``."""
        out = []
        for g in self.row_groups:
            ks = np.asarray(g.stages)
            val = X[ks] @ g.E.T
            if g.uses_input:
                val = val + U[ks] @ g.F.T
            out.append(val)
        return out

    def slack_values(self, X: FloatArray, U: FloatArray) -> FloatArray:
        """The least slacks that make the plan feasible for the softened constraints, shape ``(n_slack,)``."""
        parts = [self.violation(X).ravel()] if self.soft is not None else []
        groups = self.row_groups
        if groups:
            for g, val in zip(groups, self.row_values(X, U), strict=True):
                if g.soft:
                    parts.append(np.maximum(0.0, np.maximum(g.lower - val, val - g.upper)).ravel())
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts) if parts else np.zeros(0)

    def slack_weights(self) -> tuple[FloatArray, FloatArray]:
        """``(l1, quadratic)`` of every slack, shapes ``(n_slack,)``, in the order of :meth:`slack_values`."""
        return self._slack_weights

    @cached_property
    def _uniform_slack_weights(self) -> tuple[float, float] | None:
        """The one ``(l1, quadratic)`` pair of every slack (the default), else None."""
        l1, q = self._slack_weights
        if l1.size and (l1 == l1[0]).all() and (q == q[0]).all():
            return float(l1[0]), float(q[0])
        return None

    @cached_property
    def _half_l1(self) -> FloatArray:
        """Half the l1 weights of the slacks (the gradient's constant part)."""
        return 0.5 * self._slack_weights[0]

    @cached_property
    def _slack_weights(self) -> tuple[FloatArray, FloatArray]:
        l1 = [np.tile(self.state_l1, self.horizon)] if self.soft is not None else []
        q = [np.tile(self.state_quadratic, self.horizon)] if self.soft is not None else []
        for g in self.row_groups:
            if g.soft:
                assert g.l1 is not None and g.quadratic is not None
                l1.append(np.tile(g.l1, len(g.stages)))
                q.append(np.tile(g.quadratic, len(g.stages)))
        if not l1:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(l1), np.concatenate(q)

    def max_violation(self, X: FloatArray, U: FloatArray) -> float:
        """Largest violation of a softened constraint by the plan (0 when it keeps them all)."""
        return float(self.slack_values(X, U).max(initial=0.0))

    def cost(self, X: FloatArray, U: FloatArray, refs: References, P: FloatArray, S: FloatArray | None = None) -> CostEvaluation:
        """Cost ``J`` of the plan ``(X, U)`` and half its gradients, for the references and terminal weight ``P``.

        ``S`` are the slacks ``(n_slack,)``; None takes the plan's own least slacks.
        """
        N = self.horizon
        Q, R = self.Q, self.R
        if self.identity_outputs:
            dx = X - refs.states
            gx = dx @ Q
            gx[N] = P @ dx[N]
            J_x = np.vdot(gx, dx)
        else:
            C = self.C
            ey = X[:N] @ C.T - refs.y[:N]
            gy = ey @ Q
            gx = np.empty_like(X)
            gx[:N] = gy @ C
            eN = X[N] - refs.x_terminal
            gx[N] = P @ eN
            J_x = (gy * ey).sum() + eN @ gx[N]
        du = U - refs.u
        gu = du @ R
        J = float(J_x + np.vdot(gu, du))
        if self.du_weight is not None:
            prev = np.concatenate([refs.u_prev[None, :], U[:-1]]) if refs.u_prev is not None else U[:-1]
            rate = U - prev if refs.u_prev is not None else U[1:] - prev
            gr = rate @ self.du_weight
            J += float((gr * rate).sum())
            if refs.u_prev is not None:
                gu = gu + gr
                gu[:-1] -= gr[1:]
            else:
                gu = gu.copy()
                gu[1:] += gr
                gu[:-1] -= gr
        if self.n_slack == 0:
            return CostEvaluation(J, gx, gu, np.zeros(0))
        if S is None:
            S = self.slack_values(X, U)
        uniform = self._uniform_slack_weights
        if uniform is not None:  # one weight for all (the default)
            w1, w2 = uniform
            J += w1 * float(S.sum()) + w2 * float(S @ S)
            return CostEvaluation(J, gx, gu, 0.5 * w1 + w2 * S)
        l1, q = self._slack_weights
        qS = q * S
        J += float(l1 @ S) + float(qS @ S)
        return CostEvaluation(J, gx, gu, self._half_l1 + qS)

    def check_terminal(self, P: ArrayLike) -> FloatArray:
        """Validate a terminal weight: shape ``(nx, nx)``, symmetric PSD; returns it symmetrised."""
        return as_weight("P", P, self.nx, strict=False)
