r"""Constraints of the MPC problem beyond the box bounds, and how they are softened.

- :class:`LinearConstraint`: ``lower <= E x_k + F u_k <= upper`` on the stages of the
  horizon (a polytope in ``(x, u)``), optionally softened.
- :class:`SoftConstraints`: the exact penalty ``l1 |s| + quadratic s^2`` on the violation
  ``s`` of a softened constraint (the state bounds by default, or the rows of a
  :class:`LinearConstraint`).

Stages.  A row with ``F != 0`` involves ``u_k`` and applies to ``(x_k, u_k)`` for
``k = 0..N-1`` (at ``k = 0`` the state is measured, so the row constrains ``u_0``); a row with
``F = 0`` applies to ``x_k`` for ``k = 1..N``.  ``stages=`` selects a subset of those.  A
constraint whose rows are of both kinds is split in two groups of rows
(:class:`ConstraintRows`), each with its own stages.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, WeightError

__all__ = ["ConstraintRows", "LinearConstraint", "SoftConstraints", "VariableScaling", "bound_scale"]

FloatArray = NDArray[np.float64]


def bound_scale(lower: FloatArray, upper: FloatArray) -> FloatArray:
    """The scale of each bound pair: its width where both sides are finite, else ``max(|finite side|, 1)``, else 1."""
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    both = np.isfinite(lo) & np.isfinite(hi)
    width = np.where(both, hi - lo, 0.0)
    side = np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(hi), np.abs(hi), 0.0))
    scale = np.where(both & (width > 0), width, np.maximum(side, 1.0))
    return np.asarray(scale, dtype=np.float64)


def _number_or_vector(name: str, value: object) -> float | FloatArray:
    if isinstance(value, bool):
        raise WeightError(f"{name}: expected a non-negative number or vector, got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise WeightError(f"{name}: expected a non-negative number or vector, got {value!r}") from exc
    if arr.ndim > 1 or not np.isfinite(arr).all() or (arr < 0).any():
        raise WeightError(f"{name}: expected finite numbers >= 0 (a scalar or a vector), got {value!r}")
    if arr.ndim == 0:
        return float(arr)
    out = arr.copy()
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class SoftConstraints:
    r"""Exact-penalty softening of a constraint: a slack ``s >= 0`` per row and stage, and a penalty.

    A softened bound ``lo <= r <= hi`` becomes ``lo - s <= r <= hi + s`` and the cost gains

    .. math::  \sum_{k} \ell_1^T s_k + s_k^T \operatorname{diag}(q)\, s_k .

    The l1 part makes the penalty *exact*: whenever the hard-bounded problem is feasible and
    ``l1`` exceeds the largest multiplier of those bounds, both problems have the same
    solution, with zero slack.  When it is infeasible (a tank below its lower bound at start,
    after a disturbance or a fault) the soft problem still has a solution, the one that
    violates the bounds least in the weighted sense.  The quadratic part keeps the QP
    strictly convex in the slacks.

    Attributes
    ----------
    l1 : float or ndarray
        Weight of the summed violation (a scalar, or one per row: per state for the state
        bounds).  With ``relative`` (the default) it is the cost of a violation of one *bound
        scale* (:func:`bound_scale`: the width of the row's interval), so the default is
        unit-free; the absolute weight is ``l1 / scale``.  The default 2e3 is above the
        largest state-bound multiplier measured on the quadruple tank's hard-bounded QPs
        (8e2 per metre, from states at the edge of feasibility; typically below 30), so the
        penalty is exact there.
    quadratic : float or ndarray
        Weight of the squared violation (absolute: ``quadratic / scale**2`` with
        ``relative``).  Small by default (1): when positive it keeps the slack block of the
        QP Hessian positive definite (0 is allowed: an l1-only penalty); large values (and
        l1 far above the multipliers) make the QP badly scaled for OSQP's ADMM.
    relative : bool
        Weights per bound scale (True, the default) or per unit of the constrained quantity.
    """

    l1: float | FloatArray = 2.0e3
    quadratic: float | FloatArray = 1.0
    relative: bool = True

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        object.__setattr__(self, "l1", _number_or_vector("soft.l1", self.l1))
        object.__setattr__(self, "quadratic", _number_or_vector("soft.quadratic", self.quadratic))
        if not isinstance(self.relative, bool):
            raise ConfigurationError(f"soft.relative: expected True or False, got {self.relative!r}")
        if not (np.any(np.asarray(self.l1) > 0) or np.any(np.asarray(self.quadratic) > 0)):
            raise WeightError(
                "soft: expected l1 > 0 or quadratic > 0 (both zero leaves the bounds unenforced); pass soft=None for hard bounds"
            )

    def __eq__(self, other: object) -> bool:
        """Equal when the weights (as arrays) and ``relative`` are."""
        if not isinstance(other, SoftConstraints):
            return NotImplemented
        return (
            bool(np.array_equal(self.l1, other.l1))
            and bool(np.array_equal(self.quadratic, other.quadratic))
            and self.relative == other.relative
        )

    def __hash__(self) -> int:
        """Hash of the weights and ``relative`` (consistent with ``__eq__``)."""
        return hash((np.asarray(self.l1).tobytes(), np.asarray(self.quadratic).tobytes(), self.relative))

    def weights(self, name: str, scale: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Absolute ``(l1, quadratic)`` weights for rows of the given bound scales (shape ``(m,)``)."""
        m = scale.size
        out = []
        for attr in ("l1", "quadratic"):
            w = np.asarray(getattr(self, attr), dtype=np.float64)
            if w.ndim == 1 and w.size != m:
                raise DimensionError(f"{name}.{attr}: expected a scalar or shape ({m},), got shape {w.shape}")
            out.append(np.broadcast_to(w, (m,)).astype(np.float64))
        l1, q = out
        if self.relative:
            l1, q = l1 / scale, q / scale**2
        l1.flags.writeable = False
        q.flags.writeable = False
        return l1, q


@dataclass(frozen=True, eq=False)
class LinearConstraint:
    """``lower <= E x_k + F u_k <= upper`` on the stages of the horizon (see the module docstring).

    Parameters
    ----------
    E, F
        ``(m, nx)`` and ``(m, nu)`` (None: zero); a single row may be given as a vector.
    lower, upper
        Bounds, shape ``(m,)`` or scalars; ``-inf``/``inf`` (the defaults) for a one-sided row.
    soft
        None (hard, the default), the l1 weight(s) of a :class:`SoftConstraints` (a scalar or
        one per row, relative to each row's bound scale), or a :class:`SoftConstraints`.
    stages
        The stages the rows apply to (a subset of ``0..N-1`` for rows with ``F != 0``, of
        ``1..N`` for rows on the state alone); None: all of them.

    Examples
    --------
    Keep the sum of the first two levels below 1.5 m, on every predicted state:

    >>> LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.5)  # doctest: +ELLIPSIS
    LinearConstraint(...)
    """

    E: ArrayLike | None = None
    F: ArrayLike | None = None
    lower: ArrayLike = -np.inf
    upper: ArrayLike = np.inf
    soft: float | ArrayLike | SoftConstraints | None = None
    stages: Sequence[int] | None = None

    def bind(self, name: str, nx: int, nu: int, horizon: int, *, terminal: bool = False) -> tuple[ConstraintRows, ...]:
        """Check the shapes against ``nx``, ``nu`` and the horizon and return the groups of rows.

        With ``terminal`` the rows act on ``x_N`` alone (``F`` must be zero, ``stages`` None).

        Raises
        ------
        DimensionError, BoundsError, ConfigurationError
            Naming ``name`` and the shapes expected.
        """
        E = _matrix(f"{name}.E", self.E, nx)
        F = _matrix(f"{name}.F", self.F, nu)
        m = max(E.shape[0] if self.E is not None else 0, F.shape[0] if self.F is not None else 0)
        if m == 0:
            raise DimensionError(f"{name}: expected E or F with at least one row")
        E = np.zeros((m, nx)) if self.E is None else E
        F = np.zeros((m, nu)) if self.F is None else F
        if E.shape[0] != m or F.shape[0] != m:
            raise DimensionError(f"{name}: E and F need the same number of rows, got {E.shape} and {F.shape}")
        lo = _side(f"{name}.lower", self.lower, m)
        hi = _side(f"{name}.upper", self.upper, m)
        if (lo > hi).any():
            i = int(np.flatnonzero(lo > hi)[0])
            raise BoundsError(f"{name}: row {i} has lower {lo[i]:.6g} > upper {hi[i]:.6g}")
        if (np.isinf(lo) & np.isinf(hi)).all():
            raise BoundsError(f"{name}: expected a finite lower or upper bound on at least one row")
        soft = self.soft
        if soft is not None and not isinstance(soft, SoftConstraints):
            soft = SoftConstraints(l1=soft)  # type: ignore[arg-type]
        if soft is not None:
            l1, q = soft.weights(f"{name}.soft", bound_scale(lo, hi))
        uses_u = np.abs(F).max(axis=1) > 0
        if terminal:
            if uses_u.any():
                raise ConfigurationError(f"{name}: a terminal constraint acts on x_N alone; expected F = 0")
            if self.stages is not None:
                raise ConfigurationError(f"{name}: a terminal constraint has no stages=; it applies to x_N")
        groups = []
        for with_u in (True, False):
            rows = np.flatnonzero(uses_u == with_u)
            if rows.size == 0:
                continue
            allowed = range(0, horizon) if with_u else range(1, horizon + 1)
            if terminal:
                stages: tuple[int, ...] = (horizon,)
            elif self.stages is None:
                stages = tuple(allowed)
            else:
                stages = _stages(f"{name}.stages", self.stages, allowed, with_u)
            groups.append(
                ConstraintRows(
                    E=_ro(E[rows]),
                    F=_ro(F[rows]),
                    lower=_ro(lo[rows]),
                    upper=_ro(hi[rows]),
                    stages=stages,
                    l1=None if soft is None else _ro(l1[rows]),
                    quadratic=None if soft is None else _ro(q[rows]),
                )
            )
        return tuple(groups)


@dataclass(frozen=True, eq=False)
class ConstraintRows:
    """A group of constraint rows bound to the problem: the same stages, all on ``(x, u)`` or all on ``x``.

    Attributes
    ----------
    E, F : ndarray
        ``(m, nx)``, ``(m, nu)`` (``F`` zero for rows on the state alone).
    lower, upper : ndarray
        ``(m,)``.
    stages : tuple of int
        The stages ``k`` of ``E x_k + F u_k``.
    l1, quadratic : ndarray or None
        Absolute penalty weights ``(m,)`` of soft rows; None for hard rows.
    """

    E: FloatArray
    F: FloatArray
    lower: FloatArray
    upper: FloatArray
    stages: tuple[int, ...]
    l1: FloatArray | None = None
    quadratic: FloatArray | None = None

    @property
    def m(self) -> int:
        """Number of rows."""
        return int(self.E.shape[0])

    @property
    def soft(self) -> bool:
        """True if the rows are softened (a slack per row and stage)."""
        return self.l1 is not None

    @property
    def uses_input(self) -> bool:
        """True for rows on ``(x_k, u_k)``, False for rows on ``x_k`` alone."""
        return bool(np.abs(self.F).max(initial=0.0) > 0)

    def with_bounds(self, lower: FloatArray, upper: FloatArray) -> ConstraintRows:
        """The same rows with new bounds (shapes ``(m,)``)."""
        return ConstraintRows(self.E, self.F, _ro(lower), _ro(upper), self.stages, self.l1, self.quadratic)


def _ro(a: FloatArray) -> FloatArray:
    out = np.array(a, dtype=np.float64)
    out.flags.writeable = False
    return out


def _matrix(name: str, value: ArrayLike | None, cols: int) -> FloatArray:
    if value is None:
        return np.zeros((0, cols))
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric (m, {cols}) matrix, got {value!r}") from exc
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise DimensionError(f"{name}: expected shape (m, {cols}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise DimensionError(f"{name}: expected finite entries")
    return arr


def _side(name: str, value: ArrayLike, m: int) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a number or shape ({m},), got {value!r}") from exc
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    if arr.shape != (m,):
        raise DimensionError(f"{name}: expected a number or shape ({m},), got shape {arr.shape}")
    if np.isnan(arr).any():
        raise BoundsError(f"{name}: expected numbers or +-inf, got NaN")
    return arr


def _stages(name: str, value: Sequence[int], allowed: range, with_u: bool) -> tuple[int, ...]:
    try:
        stages = sorted({int(k) for k in value})
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"{name}: expected a sequence of stage indices, got {value!r}") from exc
    if not stages:
        raise ConfigurationError(f"{name}: expected at least one stage")
    bad = [k for k in stages if k not in allowed]
    if bad:
        kind = "rows with F != 0 apply to k = 0..N-1" if with_u else "rows on the state alone apply to k = 1..N"
        raise ConfigurationError(f"{name}: stages {bad} outside {allowed.start}..{allowed.stop - 1} ({kind})")
    return tuple(stages)


@dataclass(frozen=True, eq=False)
class VariableScaling:
    r"""Typical magnitudes of the states and inputs: the units in which the QP is solved.

    The QP's variables are divided by these magnitudes (``x_k = D_x \tilde x_k``,
    ``u_k = D_u \tilde u_k``; slacks keep their units) and each constraint row by its
    largest coefficient after that, so the solver sees data of order one and its
    tolerances weigh every variable alike (:mod:`convexmpc.qp.scaling`).  The solution does not
    depend on the scaling, only the solver's path to it.

    Attributes
    ----------
    x : ndarray
        ``(nx,)`` positive: a typical size of each state (of its excursions around the
        operating point, or of its value).
    u : ndarray
        ``(nu,)`` positive: a typical size of each input (say, its range).
    """

    x: NDArray[np.float64]
    u: NDArray[np.float64]

    def __post_init__(self) -> None:
        """Check the magnitudes (finite, positive) and store them as read-only vectors."""
        for name in ("x", "u"):
            raw = getattr(self, name)
            try:
                v = np.array(raw, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError) as exc:
                raise ConfigurationError(f"scaling.{name}: expected positive numbers, got {raw!r}") from exc
            if v.size == 0 or not (np.isfinite(v).all() and (v > 0).all()):
                raise ConfigurationError(f"scaling.{name}: expected finite positive magnitudes, got {v}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    @classmethod
    def auto(
        cls,
        x_min: ArrayLike,
        x_max: ArrayLike,
        u_min: ArrayLike,
        u_max: ArrayLike,
        x_op: ArrayLike | None = None,
    ) -> VariableScaling:
        r"""Magnitudes from the bounds and the operating point (``scaling="auto"``).

        Per state ``max(|x_op|, w / 10)`` with ``w`` the width of its bounds where finite
        (0 otherwise, and 1 if both are 0); per input ``max(|u_mid|, w / 10)`` with
        ``u_mid`` the middle of its bounds.
        """

        def of(lo: ArrayLike, hi: ArrayLike, op: NDArray[np.float64] | None) -> NDArray[np.float64]:
            lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
            width = np.where(np.isfinite(hi_a - lo_a), hi_a - lo_a, 0.0)
            if op is None:
                op = np.where(np.isfinite(lo_a + hi_a), 0.5 * (lo_a + hi_a), 0.0)
            s = np.maximum(np.abs(op), 0.1 * width)
            return np.where(s > 0, s, 1.0)

        xo = None if x_op is None else np.asarray(x_op, dtype=np.float64)
        return cls(x=of(x_min, x_max, xo), u=of(u_min, u_max, None))
