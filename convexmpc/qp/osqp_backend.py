"""OSQP backend: set up once, update only the numbers that changed, warm start, solve.

This wraps the compiled OSQP solver object directly.  The ``osqp.OSQP`` Python class
adds per-call bookkeeping for its derivative feature (copies of the data, a namespace of
all info fields per solve) that costs more than the solve of a small MPC QP; the methods
used here are the same ones it calls (``update_data_vec``, ``update_data_mat``,
``warm_start``, ``solve``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError, SolverError
from convexmpc.qp.result import QPResult

__all__ = ["OSQPBackend", "OSQPSettings"]

FloatArray = NDArray[np.float64]

@dataclass(frozen=True)
class OSQPSettings:
    """OSQP settings used by the controllers (OSQP's names; see the OSQP documentation).

    The defaults are tighter than OSQP's own (1e-3), and ``polishing`` recovers the exact
    active-set solution; its iterative refinement runs 10 times (OSQP: 3), because the
    polished KKT system is regularised and, with the slack weights of soft state bounds
    (l1 = 2e3 next to R = 0.01), 3 refinements left up to 1e-5 in the inputs of a
    "polished" solution (10 leave 1e-13; measured against CVXPY/Clarabel).

    ``refine`` (not an OSQP setting) re-solves the QP with Clarabel when OSQP does not
    end with a polished solution (iteration limit, numerical trouble, failed polishing),
    so the plan is exact to ~1e-9 whatever ADMM did; OSQP is then warm-started from that
    solution.  Set it False to measure OSQP alone.
    """

    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 4000
    polishing: bool = True
    polish_refine_iter: int = 10
    adaptive_rho: bool = True
    check_termination: int = 10
    scaling: int = 10
    rho: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    time_limit: float | None = None
    refine: bool = True

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and 0 <= val < 1):
                raise ConfigurationError(f"{name}: expected a tolerance in [0, 1), got {val!r}")
        if self.eps_abs == 0 and self.eps_rel == 0:
            raise ConfigurationError("eps_abs, eps_rel: at least one tolerance must be positive")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ConfigurationError(f"max_iter: expected an integer >= 1, got {self.max_iter!r}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ConfigurationError(f"time_limit: expected None or a positive number of seconds, got {self.time_limit!r}")
        if not (self.rho > 0 and self.sigma > 0 and 0 < self.alpha < 2):
            raise ConfigurationError(
                f"rho, sigma, alpha: expected rho > 0, sigma > 0, 0 < alpha < 2, got {self.rho}, {self.sigma}, {self.alpha}"
            )

    def to_osqp(self) -> dict[str, object]:
        """Keyword arguments for ``osqp.OSQP.setup``."""
        out: dict[str, object] = asdict(self)
        del out["refine"]
        if self.time_limit is None:
            del out["time_limit"]
        out["verbose"] = False
        out["warm_starting"] = True
        return out


class OSQPBackend:
    """An OSQP solver object for a QP whose sparsity pattern never changes.

    Parameters
    ----------
    P
        Upper-triangular cost matrix (CSC).  Its pattern is fixed for the life of the object.
    q, A, l, u
        The rest of the QP data; ``A`` is CSC with a fixed pattern.
    settings
        Solver settings.
    """

    def __init__(
        self,
        P: sp.csc_matrix,
        q: FloatArray,
        A: sp.csc_matrix,
        l: FloatArray,
        u: FloatArray,
        settings: OSQPSettings | None = None,
    ) -> None:
        self.settings = settings or OSQPSettings()
        self._wrapper = osqp.OSQP()
        try:
            self._wrapper.setup(P, q, A, l, u, **self.settings.to_osqp())
        except Exception as exc:  # osqp raises ValueError/OSQPException on bad data
            raise SolverError(f"OSQP setup failed: {exc}. Check that P is PSD and the data are finite.") from exc
        self._solver = self._wrapper._solver
        self._infty = float(self._wrapper.constant("OSQP_INFTY"))
        self.n = int(self._wrapper.n)
        self.m = int(self._wrapper.m)

    def update(
        self,
        *,
        q: FloatArray | None = None,
        l: FloatArray | None = None,
        u: FloatArray | None = None,
        Px: FloatArray | None = None,
        Ax: FloatArray | None = None,
    ) -> None:
        """Replace vectors and/or matrix values (full data arrays, same pattern)."""
        if l is not None:
            l = np.maximum(l, -self._infty)
        if u is not None:
            u = np.minimum(u, self._infty)
        if q is not None or l is not None or u is not None:
            self._solver.update_data_vec(q=q, l=l, u=u)
        if Px is not None or Ax is not None:
            self._solver.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)

    def warm_start(self, x: FloatArray | None = None, y: FloatArray | None = None) -> None:
        """Start the next solve from primal ``x`` and dual ``y``."""
        self._solver.warm_start(x, y)

    def cold_start(self) -> None:
        """Start the next solve from zero (forget the previous solution)."""
        self._solver.warm_start(np.zeros(self.n), np.zeros(self.m))

    def solve(self) -> QPResult:
        """Solve and return a :class:`QPResult` (copies of the solution vectors)."""
        self._solver.solve()
        info = self._solver.info
        sol = self._solver.solution
        return QPResult(
            x=np.array(sol.x),
            y=np.array(sol.y),
            status=str(info.status),
            iterations=int(info.iter),
            solve_time=float(info.solve_time + info.polish_time),
            objective=float(info.obj_val),
            polished=int(info.status_polish) == 1,
        )
