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
model of the :class:`plants.protocol.Model` protocol works, the trained network included.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError

__all__ = ["Multipliers", "SQPSettings"]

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


@dataclass(frozen=True, eq=False)
class Multipliers:
    """Lagrange multipliers of the last QP, scaled to the MPC cost (paper eq. 2).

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
