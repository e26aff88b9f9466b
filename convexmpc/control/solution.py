"""What a controller step returns."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Lazy", "Solution", "SolveStatus"]

FloatArray = NDArray[np.float64]


class SolveStatus(str, Enum):
    """Outcome of one controller step.

    ``SOLVED``
        The optimisation converged to the requested tolerances.  In real-time-iteration
        mode (one QP per step by design, ``SQPSettings.rti()``) it means that QP solved.
    ``SOLVED_INACCURATE``
        The solver stopped with a usable but less accurate point (OSQP's
        "solved inaccurate"); its first input is applied.
    ``MAX_ITER``
        An SQP method reached its iteration cap unconverged; the best iterate met (within
        the bounds) is applied.
    ``MAX_TIME``
        An SQP method stopped unconverged at its time budget (``SQPSettings.max_time``);
        the best iterate met is applied.
    ``FALLBACK``
        The QP failed (infeasible, iteration limit, numerical trouble: see
        :attr:`Solution.qp_status`); the input is the fallback documented by the
        controller (the next input of the previous plan, else the clipped reference input).
    """

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    MAX_ITER = "max_iter"
    MAX_TIME = "max_time"
    FALLBACK = "fallback"

    @property
    def unconverged(self) -> bool:
        """True for an SQP that stopped before it converged (``MAX_ITER``, ``MAX_TIME``)."""
        return self in (SolveStatus.MAX_ITER, SolveStatus.MAX_TIME)

    def __str__(self) -> str:
        """The status's value (``"solved"``, ``"fallback"``, ...)."""
        return self.value


@dataclass(frozen=True, eq=False)
class Solution:
    """Result of :meth:`~convexmpc.control.controller.MPCController.step` of every controller.

    Attributes
    ----------
    u : ndarray, shape (nu,)
        First input of the plan, to apply now; always within the input bounds.
    X : ndarray, shape (N+1, nx)
        Predicted states, ``X[0]`` the measured state.
    U : ndarray, shape (N, nu)
        Planned inputs, ``U[0] == u``.
    status : SolveStatus
        Outcome (see :class:`SolveStatus`).
    iterations : int
        Solver iterations (ADMM iterations of OSQP, summed over SQP iterations).
    solve_time : float
        Seconds spent inside the QP solver (setup excluded), summed over SQP iterations.
    qp_status : str
        Raw status string of the last QP solve.
    objective : float
        Value of the MPC cost (paper eq. 2) at the returned plan, plus the slack penalty
        when the state bounds are soft.
    sqp_iterations : int
        Number of QP subproblems solved (1 for the linear MPCs).
    max_slack : float
        Largest violation of a softened constraint by the plan (state bounds of ``X[1:]``,
        soft rows of :class:`~convexmpc.LinearConstraint`), in their units: 0 when the plan
        keeps them; positive when soft constraints had to give way, or in a fallback plan.
    x_target, u_target : ndarray or None
        The steady state and input the step aimed at when it computed them itself (no input
        reference given): ``x_target`` is ``x_s`` of the terminal cost; None otherwise.
    target_exact : bool
        False when the computed target does not meet the output reference (it is then the
        steady state in the bounds closest to it, least squares in ``Q``).
    reference_outside : bool
        A reference (of the states, outputs or inputs) lay outside the bounds: it was
        tracked as closely as the bounds allow.
    rate_conflict : bool
        The input bounds and the rate limits of ``u_0`` could not both hold (the bounds
        changed online); the input bound was kept.
    """

    u: FloatArray
    X: FloatArray
    U: FloatArray
    status: SolveStatus
    iterations: int
    solve_time: float
    qp_status: str
    objective: float
    sqp_iterations: int = 1
    max_slack: float = 0.0
    x_target: FloatArray | None = None
    u_target: FloatArray | None = None
    target_exact: bool = True
    reference_outside: bool = False
    rate_conflict: bool = False

    @staticmethod
    def _of(lazy: bool, fields: dict[str, object]) -> Solution:
        """Build from every field without the frozen dataclass's per-field ``__setattr__`` (the controllers' hot path).

        ``fields`` maps every field's name to its value, in any order; nothing is checked.  With ``lazy``,
        ``X``, ``objective`` and ``max_slack`` may be given as :class:`Lazy`, computed when
        first read (see :class:`_LazySolution`).
        """
        sol = _LazySolution.__new__(_LazySolution) if lazy else Solution.__new__(Solution)
        sol.__dict__.update(fields)
        return sol

    @property
    def success(self) -> bool:
        """True unless the controller had to fall back."""
        return self.status is not SolveStatus.FALLBACK


class Lazy:
    """A value computed when first asked for: ``Lazy(f, *args)`` stands for ``f(*args)``.

    A :class:`Solution` field given as a ``Lazy`` is computed when the field is first read;
    :meth:`get` computes the value once, so several fields or holders may share one.
    """

    __slots__ = ("args", "compute", "value")

    def __init__(self, compute: Callable[..., object], *args: object) -> None:
        self.compute = compute
        self.args: tuple[object, ...] | None = args
        self.value: object = None

    def get(self) -> Any:
        """The value (computed on the first call)."""
        if self.args is not None:
            self.value = self.compute(*self.args)
            self.args = None
        return self.value


def _lazy_field(name: str) -> property:
    def get(self: Solution) -> Any:
        value = self.__dict__[name]
        if type(value) is Lazy:
            value = self.__dict__[name] = value.get()
        return value

    def put(self: Solution, value: Any) -> None:
        self.__dict__[name] = value

    return property(get, put, doc=f"``{name}``, computed when first read.")


class _LazySolution(Solution):
    """A :class:`Solution` whose costly fields (the predicted states, the objective, the largest slack) are computed when read.

    A closed loop that applies ``u`` and never looks at the plan's states or cost does not
    pay for them.  Pickled as a plain :class:`Solution` (every field computed).
    """

    X = _lazy_field("X")  # type: ignore[assignment]
    objective = _lazy_field("objective")  # type: ignore[assignment]
    max_slack = _lazy_field("max_slack")  # type: ignore[assignment]

    def __reduce__(self) -> tuple[Any, ...]:
        return _rebuild, ({f.name: getattr(self, f.name) for f in fields(Solution)},)


def _rebuild(values: dict[str, Any]) -> Solution:
    return Solution(**values)
