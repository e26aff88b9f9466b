r"""Small dense QPs, solved exactly by DAQP's dual active-set method.

.. math::

    \min_x\; \tfrac12 x^T H x + f^T x \quad\text{s.t.}\quad
    x_{\min} \le x \le x_{\max},\; l \le A x \le u

For the handful of variables of a steady-state target (the inputs of a plant) an active-set
method gives the optimum to rounding in a few microseconds; ``±inf`` bounds are allowed.
A singular ``H`` (a linear programme, or a least-squares problem with fewer outputs than
inputs) is solved by DAQP's proximal-point iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import DimensionError, NotFiniteError

__all__ = ["DenseQPResult", "solve_dense_qp"]

FloatArray = NDArray[np.float64]

#: DAQP's exit flags that carry an optimal point (1: optimal, 2: optimal with a soft constraint relaxed).
_OPTIMAL = (1, 2)


@dataclass(frozen=True, eq=False)
class DenseQPResult:
    """Outcome of :func:`solve_dense_qp`.

    Attributes
    ----------
    x : ndarray
        The minimiser (NaN where ``solved`` is False).
    solved : bool
        An optimal point was found.
    status : int
        DAQP's exit flag (1 optimal; -1 primal infeasible; see the DAQP documentation).
    iterations : int
        Active-set iterations.
    """

    x: FloatArray
    solved: bool
    status: int
    iterations: int


def solve_dense_qp(
    H: ArrayLike,
    f: ArrayLike,
    A: ArrayLike | None = None,
    lower: ArrayLike | None = None,
    upper: ArrayLike | None = None,
    *,
    x_min: ArrayLike | None = None,
    x_max: ArrayLike | None = None,
    primal_tol: float = 1e-10,
) -> DenseQPResult:
    """Solve the QP of the module docstring with DAQP.

    Parameters
    ----------
    H, f
        Cost, shapes ``(n, n)`` (symmetric positive semi-definite) and ``(n,)``.
    A, lower, upper
        General constraints ``lower <= A x <= upper``, shapes ``(m, n)``, ``(m,)``; None: none.
    x_min, x_max
        Bounds on ``x`` (None: unbounded).
    primal_tol
        Largest constraint violation DAQP accepts.

    Raises
    ------
    DimensionError, NotFiniteError
        For inconsistent shapes or NaN data (the solver is never called with them).
    """
    Hm = np.ascontiguousarray(H, dtype=np.float64)
    fv = np.ascontiguousarray(f, dtype=np.float64)
    n = fv.size
    if Hm.shape != (n, n) or fv.shape != (n,):
        raise DimensionError(f"H, f: expected shapes ({n}, {n}) and ({n},), got {Hm.shape} and {fv.shape}")
    Am = np.zeros((0, n)) if A is None else np.ascontiguousarray(A, dtype=np.float64).reshape(-1, n)
    m = Am.shape[0]
    lo = np.full(m, -np.inf) if lower is None else np.asarray(lower, dtype=np.float64)
    hi = np.full(m, np.inf) if upper is None else np.asarray(upper, dtype=np.float64)
    xlo = np.full(n, -np.inf) if x_min is None else np.asarray(x_min, dtype=np.float64)
    xhi = np.full(n, np.inf) if x_max is None else np.asarray(x_max, dtype=np.float64)
    if lo.shape != (m,) or hi.shape != (m,) or xlo.shape != (n,) or xhi.shape != (n,):
        raise DimensionError(f"lower, upper, x_min, x_max: expected shapes ({m},) and ({n},)")
    for name, arr in (("H", Hm), ("f", fv), ("A", Am)):
        if not np.isfinite(arr).all():
            raise NotFiniteError(f"{name}: expected finite values in the dense QP")
    if np.isnan(lo).any() or np.isnan(hi).any() or np.isnan(xlo).any() or np.isnan(xhi).any():
        raise NotFiniteError("lower, upper, x_min, x_max: expected numbers or +-inf, got NaN")
    bu = np.ascontiguousarray(np.concatenate([xhi, hi]))
    bl = np.ascontiguousarray(np.concatenate([xlo, lo]))
    sense = np.zeros(n + m, dtype=np.int32)
    x, _fval, flag, info = daqp.solve(Hm, fv, Am, bu, bl, sense, primal_tol=primal_tol)
    solved = int(flag) in _OPTIMAL and bool(np.isfinite(x).all())
    xs = np.asarray(x, dtype=np.float64) if solved else np.full(n, np.nan)
    return DenseQPResult(x=xs, solved=solved, status=int(flag), iterations=int(info["iterations"]))
