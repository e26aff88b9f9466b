"""The optimal control problem, described once and checked in one place.

An :class:`MPCProblem` holds everything that fixes the *structure* of the QP: dimensions,
horizon, weights and bounds.  The numbers that change from step to step (measured state,
references, linearisations, terminal weight) are not part of it; they are written into
the QP by the controllers.  All shape and definiteness checks of the weights and bounds
happen here, with messages that give the shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, DimensionError, WeightError
from convexmpc.validation import check_positive_int, check_psd

__all__ = ["CostEvaluation", "MPCProblem", "SoftConstraints", "as_weight"]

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


@dataclass(frozen=True)
class SoftConstraints:
    r"""Exact-penalty softening of the state bounds (input bounds always stay hard).

    Each predicted state ``x_k`` (``k = 1..N``) gets a slack ``s_k >= 0`` and the bounds
    become ``x_min - s_k <= x_k <= x_max + s_k``; the cost gains

    .. math::  \sum_{k=1}^{N} \ell_1\, \mathbf 1^T s_k + \ell_2\, s_k^T s_k .

    The l1 part makes the penalty *exact*: whenever the hard-bounded problem is feasible
    and ``l1`` exceeds the largest multiplier of its state bounds, both problems have the
    same solution, with zero slack.  When it is infeasible (a tank below its lower bound
    at start, after a disturbance or a fault) the soft problem still has a solution, the
    one that violates the bounds least in the weighted sense.  The quadratic part keeps
    the QP strictly convex in the slacks.

    Attributes
    ----------
    l1 : float
        Weight of the summed violation, in cost units per metre (the paper's cost has
        Q = I on levels in metres).  The default 2e3 is above the largest state-bound
        multiplier we measured on the benchmark's hard-bounded QPs (8e2, from states at
        the edge of feasibility; typically below 30), so the penalty is exact there.
    quadratic : float
        Weight of the squared violation, cost units per m².  Small by default (1): when
        positive it keeps the slack block of the QP Hessian positive definite (0 is
        allowed: an l1-only penalty, a linear cost in the slacks); large values (and
        l1 far above the multipliers) make the QP badly scaled for OSQP's ADMM (1e4 for
        both took OSQP to its iteration cap on a quarter of the states far outside the
        bounds).
    """

    l1: float = 2.0e3
    quadratic: float = 1.0

    def __post_init__(self) -> None:
        for name in ("l1", "quadratic"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise WeightError(f"soft.{name}: expected a non-negative number, got {value!r}")
            if not np.isfinite(value) or value < 0:
                raise WeightError(f"soft.{name}: expected a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.l1 == 0.0 and self.quadratic == 0.0:
            raise WeightError(
                "soft: expected l1 > 0 or quadratic > 0 (both zero leaves the bounds unenforced); pass soft=None for hard bounds"
            )


@dataclass(frozen=True, eq=False)
class CostEvaluation:
    """The cost of a plan and half its gradients (the scaling of OSQP's ``J / 2``).

    Attributes
    ----------
    value : float
        ``J`` of :class:`MPCProblem` with the slack penalty of soft bounds.
    grad_x, grad_u, grad_s : ndarray
        Half the gradient of ``J`` in the states ``(N+1, nx)``, the inputs ``(N, nu)`` and the
        slacks ``(N, nx)`` (shape ``(0, nx)`` for hard bounds).
    """

    value: float
    grad_x: FloatArray
    grad_u: FloatArray
    grad_s: FloatArray


@dataclass(frozen=True, eq=False)
class MPCProblem:
    r"""Structure of the tracking MPC problem (paper eqs. 2-8).

    .. math::

        \min_{x, u}\; (x_N - x^r_N)^T P (x_N - x^r_N)
            + \sum_{k=0}^{N-1} (x_k - x^r_k)^T Q (x_k - x^r_k) + (u_k - u^r_k)^T R (u_k - u^r_k)

        \text{s.t.}\; x_{k+1} = A_k x_k + B_k u_k + c_k,\; x_0 = x_m,\;
            x_{\min} \le x_k \le x_{\max}\ (k \ge 1),\; u_{\min} \le u_k \le u_{\max}

    The initial state is not constrained by the state bounds (it is measured, not chosen).

    Parameters
    ----------
    nx, nu
        Numbers of states and inputs.
    horizon
        Prediction horizon ``N >= 1``.
    Q, R
        Stage weights, symmetric positive semi-definite (R positive definite);
        a vector is taken as a diagonal.
    x_min, x_max, u_min, u_max
        Box bounds (``±inf`` allowed for the states).
    soft
        None: hard state bounds (as above; the QP is infeasible from a state the
        dynamics cannot bring back inside in one step).  A :class:`SoftConstraints`:
        slack variables soften the state bounds with an exact penalty.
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

    def __post_init__(self) -> None:
        nx = check_positive_int("nx", self.nx)
        nu = check_positive_int("nu", self.nu)
        check_positive_int("horizon", self.horizon)
        object.__setattr__(self, "Q", as_weight("Q", self.Q, nx, strict=False))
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

    @property
    def n_slack(self) -> int:
        """Number of slack variables: ``N nx`` with soft state bounds, else 0."""
        return 0 if self.soft is None else self.horizon * self.nx

    def violation(self, X: FloatArray) -> FloatArray:
        """State-bound violation ``max(0, x_min - x_k, x_k - x_max)`` of ``X[1:]`` (shape ``(N, nx)``)."""
        X = np.asarray(X, dtype=np.float64)
        return np.maximum(0.0, np.maximum(self.x_min - X[1:], X[1:] - self.x_max))

    def cost(
        self, X: FloatArray, U: FloatArray, x_ref: FloatArray, u_ref: FloatArray, P: FloatArray, S: FloatArray | None = None
    ) -> CostEvaluation:
        """Cost ``J`` of the plan ``(X, U)`` for references ``(N+1, nx)``, ``(N, nu)`` and terminal weight ``P``.

        ``S`` are the slacks ``(N, nx)`` of soft bounds; None takes the plan's own bound
        violation.  The gradients are halved, as OSQP's cost is ``J / 2``.
        """
        N = self.horizon
        dx = X - x_ref
        du = U - u_ref
        gx = dx @ self.Q
        gx[N] = P @ dx[N]
        gu = du @ self.R
        J = float((gx * dx).sum() + (gu * du).sum())
        soft = self.soft
        if soft is None:
            return CostEvaluation(J, gx, gu, np.zeros((0, self.nx)))
        if S is None:
            S = self.violation(X)
        J += soft.l1 * float(S.sum()) + soft.quadratic * float((S * S).sum())
        return CostEvaluation(J, gx, gu, 0.5 * soft.l1 + soft.quadratic * S)

    def check_terminal(self, P: ArrayLike) -> FloatArray:
        """Validate a terminal weight: shape ``(nx, nx)``, symmetric PSD; returns it symmetrised."""
        return as_weight("P", P, self.nx, strict=False)
