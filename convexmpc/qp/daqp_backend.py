r"""DAQP backend: a dense QP set up once, its numbers updated in place, the working set kept.

DAQP (Arnström, Bemporad, Axehill) is a dual active-set solver for dense, strictly convex
QPs

.. math::

    \min_v\; \tfrac12 v^T H v + f^T v \quad\text{s.t.}\quad
    b^{lo}_i \le v_i \le b^{up}_i\ (i < n),\qquad b^{lo}_{n+j} \le (A v)_j \le b^{up}_{n+j}

(every variable has a simple bound here, ``±inf`` where there is none).  It returns the
optimum exactly (to rounding) after a few active-set changes when it starts from the
previous working set, which :class:`DAQPBackend` keeps from one solve to the next unless
:meth:`DAQPBackend.cold_start` is called.  The multipliers follow OSQP's convention
(``H v + f + [I; A]^T λ = 0``, ``λ > 0`` where an upper bound is active).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import daqp
import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.validation import check_positive_int

__all__ = ["DAQPBackend", "DAQPSettings", "daqp_status"]

FloatArray = NDArray[np.float64]

_STATUS = {
    1: "solved",
    2: "solved",  # optimal with a soft constraint relaxed (not used by the MPC QPs)
    -1: "primal infeasible",
    -2: "cycling detected",
    -3: "dual infeasible",
    -4: "maximum iterations reached",
    -5: "non-convex problem",
    -6: "initial working set overdetermined",
}

#: DAQP's constraint sense flag of an equality row (active and immutable).
SENSE_EQUALITY = 5


def daqp_status(flag: int) -> str:
    """OSQP-style status string of a DAQP exit flag (``"solved"`` for an optimum)."""
    status = _STATUS.get(flag)
    return status if status is not None else f"daqp exit flag {int(flag)}"


@dataclass(frozen=True)
class DAQPSettings:
    """DAQP settings used by the condensed MPC QP (DAQP's names).

    Attributes
    ----------
    primal_tol : float
        Largest constraint violation accepted (DAQP's default 1e-6; tighter here, so the
        plan equals the sparse form's polished one to ~1e-9).
    dual_tol : float
        Dual feasibility tolerance.
    iter_limit : int
        Active-set iterations per solve.
    """

    primal_tol: float = 1e-9
    dual_tol: float = 1e-12
    iter_limit: int = 2000

    def __post_init__(self) -> None:
        """Check the tolerances and the iteration limit."""
        if not (0 < self.primal_tol < 1 and 0 < self.dual_tol < 1):
            raise ConfigurationError(
                f"primal_tol, dual_tol: expected tolerances in (0, 1), got {self.primal_tol}, {self.dual_tol}"
            )
        object.__setattr__(self, "iter_limit", check_positive_int("iter_limit", self.iter_limit))


class DAQPBackend:
    """One ``daqp.Model`` for a dense QP of fixed dimensions.

    Parameters
    ----------
    H, f
        Cost ``(n, n)`` (symmetric positive definite; a semi-definite one is regularised by
        DAQP's proximal iterations) and ``(n,)``.
    A
        General rows ``(m, n)`` (C-contiguous), may have no rows.
    lower, upper
        ``(n + m,)``: the simple bounds of the ``n`` variables, then those of the rows;
        ``±inf`` allowed.
    equality
        Indices (into the ``n + m`` constraints) of equality rows (``lower == upper``).
    settings
        Tolerances and the iteration limit.
    """

    def __init__(
        self,
        H: FloatArray,
        f: FloatArray,
        A: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        equality: NDArray[np.intp],
        settings: DAQPSettings | None = None,
    ) -> None:
        self.settings = settings or DAQPSettings()
        self.n = int(f.size)
        self.m = int(A.shape[0])
        self._sense0 = np.zeros(self.n + self.m, dtype=np.int32)
        self._sense0[equality] = SENSE_EQUALITY
        self._data = {"H": H, "f": f, "A": A, "lower": lower, "upper": upper}
        #: DAQP's exit flag of the last setup when it failed (-5: the Hessian is not positive
        #: definite to its factorisation), else None; solves then report it without calling DAQP
        self.setup_flag: int | None = None
        self._setup()

    def _setup(self) -> None:
        d = self._data
        self._model = daqp.Model()
        self._model.settings = {
            "primal_tol": self.settings.primal_tol,
            "dual_tol": self.settings.dual_tol,
            "iter_limit": self.settings.iter_limit,
        }
        flag = int(
            self._model.setup(
                np.ascontiguousarray(d["H"]),
                np.ascontiguousarray(d["f"]),
                np.ascontiguousarray(d["A"]),
                np.ascontiguousarray(d["upper"]),
                np.ascontiguousarray(d["lower"]),
                self._sense0.copy(),
            )[0]
        )
        self.setup_flag = flag if flag < 0 else None

    def update(
        self,
        *,
        H: FloatArray | None = None,
        f: FloatArray | None = None,
        A: FloatArray | None = None,
        lower: FloatArray | None = None,
        upper: FloatArray | None = None,
    ) -> None:
        """Replace data (same shapes, C-contiguous); the working set is kept.  ``±inf`` bounds are absent.

        After a failed setup, new matrices set the model up again (cold).
        """
        for name, value in (("H", H), ("f", f), ("A", A), ("lower", lower), ("upper", upper)):
            if value is not None:
                self._data[name] = value
        if self.setup_flag is not None:
            if H is not None or A is not None:  # new matrices: another try (vectors alone cannot mend it)
                self._setup()
            return
        self._model.update(H=H, f=f, A=A, bupper=upper, blower=lower)

    def cold_start(self) -> None:
        """Forget the working set: the next solve starts from the equality rows alone."""
        if self.setup_flag is None:
            self._model.update(sense=self._sense0.copy())

    def solve(self) -> tuple[FloatArray, float, int, dict[str, Any]]:
        """Solve: ``(v, objective, exit flag, info)``; ``info`` has ``lam`` (the multipliers), ``iterations``, ``solve_time``.

        After a failed setup DAQP is not called: the exit flag is the setup's, ``v`` zeros.
        """
        if self.setup_flag is not None:
            info = {"lam": np.zeros(self.n + self.m), "iterations": 0, "solve_time": 0.0}
            return np.zeros(self.n), float("nan"), self.setup_flag, info
        x, fval, flag, info = self._model.solve()
        return x, float(fval), int(flag), info
