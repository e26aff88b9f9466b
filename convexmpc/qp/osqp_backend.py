"""OSQP backend: set up once, update only the numbers that changed, warm start, solve.

This wraps the compiled OSQP solver object directly.  The ``osqp.OSQP`` Python class
adds per-call bookkeeping for its derivative feature (copies of the data, a namespace of
all info fields per solve) that costs more than the solve of a small MPC QP; the methods
used here are the same ones it calls (``update_data_vec``, ``update_data_mat``,
``warm_start``, ``solve``).

Data are checked before they reach OSQP, so its C code does not print for them ("ERROR in
osqp_update_data_vec: Problem data validation"): :class:`OSQPBackend` refuses non-finite
setup data with :class:`~convexmpc.errors.NotFiniteError` naming the array, and
:meth:`OSQPBackend.update` keeps data OSQP would refuse (NaN or infinity in ``q`` or the
matrix values, NaN in a bound, a lower bound above the upper one) out of the solver: the
next :meth:`OSQPBackend.solve` returns the status :data:`INVALID_DATA` (not acceptable, so a
controller takes its documented fallback) until valid data arrive.  A cost matrix that is
not PSD is found only by OSQP's factorisation, which prints its own error line ("KKT matrix
is not quasidefinite"); those values are held the same way.

A QP whose matrix values are updated keeps OSQP's equilibration of its first update
(:attr:`OSQPSettings.keep_equilibration`), where OSQP would compute it again at every update.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from convexmpc.errors import BoundsError, ConfigurationError, NotFiniteError, SolverError
from convexmpc.linalg import max_abs
from convexmpc.qp.checks import INVALID_DATA, bounds_problem, values_problem
from convexmpc.qp.result import QPResult
from convexmpc.qp.scaling import Equilibration, entries, entry_factors, equilibrate, floored
from convexmpc.validation import check_positive_int, is_finite

__all__ = [
    "DENSE_EXACT_VARIABLES",
    "EQUILIBRATION_DRIFT",
    "INVALID_DATA",
    "LARGE_QP_REFINE_ITER",
    "LARGE_QP_VARIABLES",
    "MAX_ITER",
    "POLISHED_EPS",
    "POLISH_TOL",
    "SMALL_QP_MAX_ITER",
    "SMALL_QP_REFINE_ITER",
    "UNPOLISHED_EPS",
    "OSQPBackend",
    "OSQPSettings",
]

FloatArray = NDArray[np.float64]


#: OSQP's statuses whose iterate is a start worth keeping: solved, solved inaccurate, iteration or time limit
#: (the values of OSQP's ``OSQP_SOLVED``, ``OSQP_SOLVED_INACCURATE``, ``OSQP_MAX_ITER_REACHED``, ``OSQP_TIME_LIMIT_REACHED``)
_HAS_ITERATE = frozenset((1, 2, 7, 8))


def _vector(v: object) -> FloatArray:
    """A flat float array of ``v`` (already one: itself)."""
    if type(v) is np.ndarray and v.ndim == 1 and v.dtype == np.float64:
        return v
    return np.ravel(np.asarray(v, dtype=np.float64))


#: The default ``eps_abs`` and ``eps_rel`` with polishing (which recovers the exact solution) and the exact path behind it.
POLISHED_EPS = 1e-4
#: The default ``eps_abs`` and ``eps_rel`` without polishing (ADMM's answer is then the plan) or without the exact path.
UNPOLISHED_EPS = 1e-6
#: Above this many variables a QP gets :data:`LARGE_QP_REFINE_ITER` refinement steps by default.
LARGE_QP_VARIABLES = 1000
#: The default refinement steps of a polished solution, up to :data:`LARGE_QP_VARIABLES` variables.
SMALL_QP_REFINE_ITER = 10
#: The default refinement steps of a polished solution above :data:`LARGE_QP_VARIABLES` variables (OSQP's own default).
LARGE_QP_REFINE_ITER = 3
#: Largest QP (number of variables) whose exact path (:func:`convexmpc.qp.refine.solve_exact`)
#: tries DAQP on the dense matrices first.  The tank's MPC QP (54 variables, 98 rows) takes
#: 0.6-0.8 ms this way, its checks included (DAQP itself 0.2-0.4 ms), where Clarabel and the
#: polish take about 5 ms; dense factorisations grow as n^3.
DENSE_EXACT_VARIABLES = 200
#: The default ADMM iteration limit.
MAX_ITER = 4000
#: A solution OSQP reports polished counts as exact (:attr:`QPResult.polished`) only if its primal and
#: dual residuals are at most this, relative to the QP's magnitudes (:meth:`OSQPBackend._polish_exact`);
#: exact polished solutions leave 1e-16..1e-12.
POLISH_TOL = 1e-9
#: An :class:`OSQPBackend` gives up its kept equilibration (for OSQP's own, recomputed at every update) when the
#: largest entry of the equilibrated cost or constraint matrix leaves the band from this factor below to this
#: factor above its size when the equilibration was computed, widened to include unit size
#: (:meth:`OSQPBackend._fits`).
EQUILIBRATION_DRIFT = 10.0
#: The default ADMM iteration limit of a QP that the exact path solves densely (``refine`` on, at most
#: :data:`DENSE_EXACT_VARIABLES` variables).
SMALL_QP_MAX_ITER = 1000


@dataclass(frozen=True)
class OSQPSettings:
    """OSQP settings used by the controllers (OSQP's names; see the OSQP documentation).

    The defaults are tighter than OSQP's own (1e-3), and ``polishing`` recovers the exact
    active-set solution.  Its iterative refinement (``polish_refine_iter`` left at None:
    by the size of the QP, :meth:`for_size`) runs :data:`SMALL_QP_REFINE_ITER` (10) times
    up to :data:`LARGE_QP_VARIABLES` variables, because the polished KKT system is
    regularised and on the tank, with the slack weights of soft state bounds (l1 = 2e3 next
    to R = 0.01), 3 refinements left up to 1e-5 in the inputs of a "polished" solution (10
    leave 1e-13; measured against CVXPY/Clarabel).  Above, :data:`LARGE_QP_REFINE_ITER` (3,
    OSQP's own default): each step is a solve with the polished factorisation, and on the
    random systems of the scaling study (1,510 to 7,550 variables) 3 steps gave the plans of
    10 (the first input's error against the oracle the same to 1e-15, the closed loop to
    6e-15) in 13-26 % less time per step (``benchmarks/README.md``).  A given value holds at
    every size.

    ``eps_abs`` and ``eps_rel`` left at None are :data:`POLISHED_EPS` (1e-4) when
    ``polishing`` and ``refine`` are on, and :data:`UNPOLISHED_EPS` (1e-6) otherwise
    (:meth:`for_size`).  Polishing solves the KKT system of the active set ADMM found, so
    ADMM only has to identify the active set.  A polished solution counts as exact only if
    its residuals are at most :data:`POLISH_TOL` (1e-9) relative to the QP's magnitudes;
    otherwise (OSQP also accepts a polish on a wrongly identified active set when it
    improves on ADMM's residuals) and when polishing fails, ``refine`` solves the QP by the
    exact path.  The looser tolerance saves ADMM iterations at every size
    (``benchmarks/README.md``: the median step over the paper's schedule on the fine plant,
    paired against 1e-6).  Without polishing ADMM's answer is the plan, and without
    ``refine`` nothing would correct a polish on a wrong active set, so both keep 1e-6.
    Given values are used at every size.

    ``refine`` (not an OSQP setting) solves the QP again by the exact path
    (:func:`convexmpc.qp.refine.solve_exact`: DAQP on the dense matrices of a small QP,
    else Clarabel and an active-set polish) when OSQP does not end with a polished
    solution (iteration limit, numerical trouble, failed polishing), so the plan is exact
    to ~1e-9 whatever ADMM did; OSQP is then warm-started from that solution.  Set it False
    to measure OSQP alone.

    ``keep_equilibration`` (not an OSQP setting): OSQP recomputes its Ruiz equilibration
    (``scaling`` iterations) in every update of the matrix values, which for a controller
    that relinearises every step was 17 of the 21 µs of an update of the tank's QP.  With it
    on, :class:`OSQPBackend` computes OSQP's equilibration of the data of the first matrix
    update itself, gives OSQP the equilibrated data with its own scaling off, and keeps that
    equilibration for later updates while the largest entry of the equilibrated cost and of the
    constraint matrix stays between a tenth of the smaller and ten times the larger of 1 and
    its size then (:data:`EQUILIBRATION_DRIFT`); data that leave that band go back to OSQP's
    own equilibration of every update.  A QP whose matrices never change
    (LMPC) is OSQP's alone either way.  OSQP's tolerances then apply to the equilibrated QP's
    residuals (as they do with its ``scaled_termination``); the polish check bounds the
    residuals of the QP given.  False: OSQP's own equilibration at every update.

    ``max_iter`` left at None is :data:`MAX_ITER` (4,000), or :data:`SMALL_QP_MAX_ITER`
    (1,000) with ``refine`` on for a QP the exact path solves densely (at most
    :data:`DENSE_EXACT_VARIABLES` variables): there DAQP's answer
    costs about as much as 200 ADMM iterations, and an ADMM that has not converged in 1,000
    from a warm start is one that stalls.  On NN-MPC's offset-free loop on the rig (2,400
    steps, paired with 4,000) the largest step fell from 85 to 38 ms and the mean by 9 %,
    the inputs within 3e-10 m³/h (``benchmarks/README.md``).  A given value holds at every
    size.
    """

    eps_abs: float | None = None
    eps_rel: float | None = None
    max_iter: int | None = None
    polishing: bool = True
    polish_refine_iter: int | None = None
    adaptive_rho: bool = True
    check_termination: int = 10
    scaling: int = 10
    rho: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    time_limit: float | None = None
    refine: bool = True
    keep_equilibration: bool = True

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        for name in ("eps_abs", "eps_rel"):
            val = getattr(self, name)
            if val is not None and not (isinstance(val, (int, float)) and not isinstance(val, bool) and 0 <= val < 1):
                raise ConfigurationError(f"{name}: expected None (by the QP's size) or a tolerance in [0, 1), got {val!r}")
        if self.eps_abs == 0 and self.eps_rel == 0:
            raise ConfigurationError("eps_abs, eps_rel: at least one tolerance must be positive")
        if self.polish_refine_iter is not None:  # numpy integers are taken as Python ints (OSQP wants those)
            refine = self.polish_refine_iter
            refine = check_positive_int("polish_refine_iter", refine, minimum=0, expected="None (by the QP's size) or ")
            object.__setattr__(self, "polish_refine_iter", refine)
        if self.max_iter is not None:
            cap = check_positive_int("max_iter", self.max_iter, expected="None (by the QP's size) or ")
            object.__setattr__(self, "max_iter", cap)
        for name in ("check_termination", "scaling"):
            object.__setattr__(self, name, check_positive_int(name, getattr(self, name), minimum=0))
        if self.time_limit is not None and not self.time_limit > 0:
            raise ConfigurationError(f"time_limit: expected None or a positive number of seconds, got {self.time_limit!r}")
        for name in ("polishing", "adaptive_rho", "refine", "keep_equilibration"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ConfigurationError(f"{name}: expected True or False, got {getattr(self, name)!r}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        if not (self.rho > 0 and self.sigma > 0 and 0 < self.alpha < 2):
            raise ConfigurationError(
                f"rho, sigma, alpha: expected rho > 0, sigma > 0, 0 < alpha < 2, got {self.rho}, {self.sigma}, {self.alpha}"
            )

    def for_size(self, n: int) -> OSQPSettings:
        """These settings for a QP of ``n`` variables: the fields left at None resolved (see the class)."""
        large = n > LARGE_QP_VARIABLES
        eps = POLISHED_EPS if self.polishing and self.refine else UNPOLISHED_EPS
        refine = LARGE_QP_REFINE_ITER if large else SMALL_QP_REFINE_ITER
        cap = SMALL_QP_MAX_ITER if self.refine and n <= DENSE_EXACT_VARIABLES else MAX_ITER
        return replace(
            self,
            eps_abs=eps if self.eps_abs is None else self.eps_abs,
            eps_rel=eps if self.eps_rel is None else self.eps_rel,
            polish_refine_iter=refine if self.polish_refine_iter is None else self.polish_refine_iter,
            max_iter=cap if self.max_iter is None else self.max_iter,
        )

    def alone(self, n: int) -> OSQPSettings:
        """These settings for OSQP without the exact path, on a QP of ``n`` variables, at the accuracy they give with it.

        What a comparison with OSQP alone runs: the tolerances these settings resolve to with
        their ``refine``, then ``refine`` off, and the iteration limit of a QP without an exact
        path (:data:`MAX_ITER` unless ``max_iter`` is given).  ``refine=False`` alone would
        also tighten the tolerances to :data:`UNPOLISHED_EPS` (see the class).
        """
        resolved = self.for_size(n)
        return replace(self, refine=False, eps_abs=resolved.eps_abs, eps_rel=resolved.eps_rel).for_size(n)

    def to_osqp(self, n: int | None = None) -> dict[str, object]:
        """Keyword arguments for ``osqp.OSQP.setup`` of a QP of ``n`` variables (None: a small one)."""
        out: dict[str, object] = asdict(self.for_size(0 if n is None else n))
        del out["refine"]
        del out["keep_equilibration"]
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

    Raises
    ------
    NotFiniteError
        If ``P``, ``q`` or ``A`` holds NaN or infinity, or ``l`` or ``u`` holds NaN (infinite
        bounds are fine); the message names the array and the entry.
    BoundsError
        If a lower bound exceeds its upper bound.
    SolverError
        If OSQP refuses the data for another reason (say, ``P`` not positive semi-definite).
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
        self.settings = (settings or OSQPSettings()).for_size(int(P.shape[0]))
        self._wrapper = osqp.OSQP()
        infty = float(self._wrapper.constant("OSQP_INFTY"))
        l = np.maximum(_vector(l), -infty)
        u = np.minimum(_vector(u), infty)
        q = _vector(q)
        for name, values in (("P", sp.csc_matrix(P).data), ("q", q), ("A", sp.csc_matrix(A).data)):
            problem = values_problem(name, values)
            if problem is not None:
                raise NotFiniteError(f"{name}: OSQP needs finite data; {problem}")
        problem = bounds_problem(l, u)
        if problem is not None:
            if np.isnan(l).any() or np.isnan(u).any():
                raise NotFiniteError(f"l, u: OSQP needs bounds that are not NaN; {problem}")
            raise BoundsError(f"l, u: OSQP needs l <= u; {problem}")
        P = sp.csc_matrix(P)
        rows, cols = entries(P)
        if (rows > cols).any():  # the upper triangle, as OSQP reads it (the values of update(Px=...) are its entries)
            P = sp.triu(P, format="csc")
        A = sp.csc_matrix(A)
        try:
            self._wrapper.setup(P, q, A, l, u, **self.settings.to_osqp())
        except Exception as exc:  # osqp raises ValueError/OSQPException on bad data
            raise SolverError(f"OSQP setup failed: {exc}. Check that P is PSD and the data are finite.") from exc
        self._solver = self._wrapper._solver
        #: the equilibration kept from the first matrix update on (see _equilibrate); None: OSQP's own
        self._eq: Equilibration | None = None
        keep = self.settings.scaling > 0 and self.settings.keep_equilibration
        self._patterns = (P.copy(), A.copy()) if keep else None
        self._Px_sent: FloatArray = P.data
        self._start: tuple[FloatArray, FloatArray] | None = None  # what the next solve starts from, if known (unscaled)
        self._infty = infty
        self.n = int(self._wrapper.n)
        self.m = int(self._wrapper.m)
        self._l_sent, self._u_sent = l, u
        # the vector and the matrix values last sent (the arrays given, not copies): the magnitudes
        # of the polish check (_polish_exact)
        self._q_sent: FloatArray = q
        self._Ax_sent: FloatArray = A.data
        # data refused by update() and not yet in OSQP (name -> array), and why
        self._held: dict[str, FloatArray] = {}
        self._invalid: str | None = None

    def _equilibrate(self, q: FloatArray, l: FloatArray, u: FloatArray, Px: FloatArray, Ax: FloatArray) -> bool:
        """Equilibrate the QP with these data, set OSQP up again on the equilibrated data, and keep the equilibration.

        OSQP recomputes its Ruiz equilibration whenever the matrix values change
        (``update_data_mat`` unscales, rescales and refactors); for a controller that sends
        new dynamics every step that was 17 of the 21 µs of an update of the tank's QP.  So at
        the first matrix update OSQP's equilibration of the data at hand
        (:func:`convexmpc.qp.scaling.equilibrate`, ``settings.scaling`` iterations) is computed
        here, OSQP is set up again with the equilibrated data and its own scaling off, started
        from where it would have started, and later updates are equilibrated with the same
        factors while the largest entry of each equilibrated matrix stays between
        ``min(s, 1) / drift`` and ``max(s, 1) * drift``, ``s`` its size now
        (:data:`EQUILIBRATION_DRIFT`, :meth:`_fits`); data that leave that band are
        handed back to OSQP's own equilibration of every update, for good
        (:meth:`_own_scaling`).  A QP whose matrices never change (LMPC) keeps OSQP's own
        scaling throughout.  OSQP's tolerances
        apply to the equilibrated QP's residuals, as they do to its own scaled ones with
        ``scaled_termination``.  Returns False if OSQP refused the data (then nothing changed).
        """
        P, A = self._matrices(Px, Ax)
        eq = equilibrate(P, q, A, self.settings.scaling)
        pf, af = entry_factors(P, A, eq.D, eq.E, eq.c)
        P.data *= pf
        A.data *= af
        qs = eq.c * eq.D * q
        wrapper = self._set_up(P, qs, A, eq.E * l, eq.E * u, scaling=0)
        if wrapper is None:
            return False
        self._wrapper, self._solver, self._eq = wrapper, wrapper._solver, eq
        self._pf, self._af, self._qf = pf, af, eq.c * eq.D
        self._d_inv = 1.0 / eq.D
        self._yf, self._yf_inv = eq.E / eq.c, eq.c / eq.E  # y = E y~ / c
        # bounds on the residuals of the QP given from those of the equilibrated one (the polish check)
        self._prim_f = float(np.max(1.0 / eq.E, initial=1.0))
        self._dual_f = float(np.max(self._d_inv, initial=1.0)) / eq.c
        # the sizes the equilibrated matrices may take before the equilibration is given up (_fits)
        size_P, size_A = floored(max_abs(P.data)), floored(max_abs(A.data))
        drift = EQUILIBRATION_DRIFT
        self._band_P = (min(size_P, 1.0) / drift, max(size_P, 1.0) * drift)
        self._band_A = (min(size_A, 1.0) / drift, max(size_A, 1.0) * drift)
        if self._start is not None:
            self._solver.warm_start(self._start[0] * self._d_inv, self._start[1] * self._yf_inv)
        return True

    def _own_scaling(self, q: FloatArray, l: FloatArray, u: FloatArray, Px: FloatArray, Ax: FloatArray) -> bool:
        """Set OSQP up again on these data with its own scaling, for good (data that outgrew the kept equilibration).

        A QP whose matrices change by orders of magnitude from step to step (an SQP far from
        its solution, a terminal weight near instability) is left to OSQP's equilibration of
        every update, as without a kept one.  Returns False if OSQP refused the data.
        """
        P, A = self._matrices(Px, Ax)
        wrapper = self._set_up(P, q, A, l, u)
        if wrapper is None:
            return False
        self._wrapper, self._solver, self._eq, self._patterns = wrapper, wrapper._solver, None, None
        if self._start is not None:
            self._solver.warm_start(self._start[0], self._start[1])
        return True

    def _matrices(self, Px: FloatArray, Ax: FloatArray) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """New CSC matrices of the setup patterns with these values (copies)."""
        assert self._patterns is not None  # set whenever a matrix update can set OSQP up again
        P = self._patterns[0].copy()
        P.data = np.array(Px, dtype=np.float64)
        A = self._patterns[1].copy()
        A.data = np.array(Ax, dtype=np.float64)
        return P, A

    def _set_up(
        self, P: sp.csc_matrix, q: FloatArray, A: sp.csc_matrix, l: FloatArray, u: FloatArray, **changes: object
    ) -> osqp.OSQP | None:
        """A new OSQP object set up with these data and settings (``changes`` replacing some); None if OSQP refuses them."""
        wrapper = osqp.OSQP()
        try:
            wrapper.setup(P, q, A, l, u, **{**self.settings.to_osqp(), **changes})
        except Exception:  # OSQP raises on a KKT matrix that is not quasi-definite (P not PSD)
            return None
        return wrapper

    def _fits(self, Pxs: FloatArray | None, Axs: FloatArray | None) -> bool:
        """Whether the kept equilibration still suits these equilibrated matrix values (within :data:`EQUILIBRATION_DRIFT`).

        The largest entry of the equilibrated cost matrix and that of the constraint matrix
        (sizes below 1e-4 counting as 1, as in the equilibration) must stay between
        ``min(s, 1) / drift`` and ``max(s, 1) * drift``, ``s`` their size when the
        equilibration was computed: an equilibration aims at entries of order 1, so a matrix
        that moves toward unit size is no worse scaled (NN-MPC's offset-free QP on the rig:
        an equilibrated cost of 0.027 that grows to 0.87 as the exact Hessian's curvature
        comes in), while one that moves away from it by more than the factor is (the CSTR's
        constraint matrix, from 1 to 707 after its jump to 390 K).  A matrix whose entries all
        fall below 1e-4 counts as size 1, as the equilibration treats such norms, and so always
        fits.  The linear cost ``q`` is not compared: its size moves the absolute part of the
        dual tolerance, not the conditioning of the KKT system.
        """
        if Pxs is not None and not self._band_P[0] <= floored(max_abs(Pxs)) <= self._band_P[1]:
            return False
        return Axs is None or self._band_A[0] <= floored(max_abs(Axs)) <= self._band_A[1]

    @property
    def invalid(self) -> str | None:
        """Why the data in the solver are not the last ones given (None: they are); see :meth:`update`."""
        return self._invalid

    def update(
        self,
        *,
        q: FloatArray | None = None,
        l: FloatArray | None = None,
        u: FloatArray | None = None,
        Px: FloatArray | None = None,
        Ax: FloatArray | None = None,
    ) -> None:
        """Replace vectors and/or matrix values (full data arrays, same pattern).

        Bounds beyond ±1e30 are clipped to OSQP's infinity.  Data OSQP would refuse (NaN or
        infinity in ``q``, ``Px`` or ``Ax``, a NaN bound, or ``l > u``) are not sent: OSQP
        would print an error and keep its old data.  They are held instead, :attr:`invalid`
        says what is wrong, and :meth:`solve` returns the status :data:`INVALID_DATA`
        without calling OSQP, until an update makes the data valid; then everything held
        is sent.  Matrix values OSQP refuses (a KKT matrix that is not quasi-definite: ``P``
        not PSD) are held the same way and offered again with the next update.
        """
        # flat float arrays of any shape or sequence, as OSQP reads them
        q = None if q is None else _vector(q)
        Px = None if Px is None else _vector(Px)
        Ax = None if Ax is None else _vector(Ax)
        if l is not None:
            l = np.maximum(_vector(l), -self._infty)
        if u is not None:
            u = np.minimum(_vector(u), self._infty)
        if self._held:  # earlier refused data: still to be sent, unless replaced now
            held = self._held
            q = held.get("q") if q is None else q
            l = held.get("l") if l is None else l
            u = held.get("u") if u is None else u
            Px = held.get("Px") if Px is None else Px
            Ax = held.get("Ax") if Ax is None else Ax
        problem = self._check(q, l, u, Px, Ax)
        if problem is not None:
            given = {"q": q, "l": l, "u": u, "Px": Px, "Ax": Ax}
            self._held = {k: v for k, v in given.items() if v is not None}
            self._invalid = problem
            return
        self._held, self._invalid = {}, None
        if self._patterns is not None and (self._eq is not None or Px is not None or Ax is not None):
            self._update_equilibrated(q, l, u, Px, Ax)
            return
        if q is not None or l is not None or u is not None:
            if self._solver.update_data_vec(q=q, l=l, u=u) != 0:  # pragma: no cover - checked above
                self._invalid = "OSQP refused the vectors q, l, u"
            self._sent(q, l, u, None, None)
        if Px is not None or Ax is not None:
            if self._solver.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None) != 0:
                self._refused(None, None, None, Px, Ax)
            else:
                self._sent(None, None, None, Px, Ax)

    def _update_equilibrated(
        self, q: FloatArray | None, l: FloatArray | None, u: FloatArray | None, Px: FloatArray | None, Ax: FloatArray | None
    ) -> None:
        """:meth:`update` with the kept equilibration (switched to, or left for OSQP's own when it does not fit)."""
        if self._eq is not None:
            Pxs = None if Px is None else Px * self._pf
            Axs = None if Ax is None else Ax * self._af
            if self._fits(Pxs, Axs):
                solver, e = self._solver, self._eq.E
                if q is not None or l is not None or u is not None:
                    solver.update_data_vec(
                        q=None if q is None else q * self._qf, l=None if l is None else l * e, u=None if u is None else u * e
                    )
                if (Pxs is not None or Axs is not None) and solver.update_data_mat(P_x=Pxs, P_i=None, A_x=Axs, A_i=None) != 0:
                    self._sent(q, l, u, None, None)
                    self._refused(None, None, None, Px, Ax)
                    return
                self._sent(q, l, u, Px, Ax)
                return
        data = (
            self._q_sent if q is None else q,
            self._l_sent if l is None else l,
            self._u_sent if u is None else u,
            self._Px_sent if Px is None else Px,
            self._Ax_sent if Ax is None else Ax,
        )
        # the first matrix update: keep an equilibration; data that outgrew it: OSQP's own from now on
        taken = self._equilibrate(*data) if self._eq is None else self._own_scaling(*data)
        if taken:
            self._sent(q, l, u, Px, Ax)
        else:
            self._refused(q, l, u, Px, Ax)

    def _refused(
        self, q: FloatArray | None, l: FloatArray | None, u: FloatArray | None, Px: FloatArray | None, Ax: FloatArray | None
    ) -> None:
        """OSQP refused the matrix values: hold the data not sent (resent, merged, with the next update) and say why."""
        given = {"q": q, "l": l, "u": u, "Px": Px, "Ax": Ax}
        self._held = {k: v for k, v in given.items() if v is not None}
        self._invalid = "OSQP refused the matrix values (KKT matrix not quasi-definite: P not PSD?)"

    def _sent(
        self, q: FloatArray | None, l: FloatArray | None, u: FloatArray | None, Px: FloatArray | None, Ax: FloatArray | None
    ) -> None:
        """Record the data now in the solver (unscaled; the arrays given, not copies)."""
        if q is not None:
            self._q_sent = q
        if l is not None:
            self._l_sent = l
        if u is not None:
            self._u_sent = u
        if Px is not None:
            self._Px_sent = Px
        if Ax is not None:
            self._Ax_sent = Ax

    def _check(
        self,
        q: FloatArray | None,
        l: FloatArray | None,
        u: FloatArray | None,
        Px: FloatArray | None,
        Ax: FloatArray | None,
    ) -> str | None:
        """What OSQP would refuse in the data given (None: nothing)."""
        given = [v for v in (q, Px, Ax) if v is not None]
        # one check of all the values (the usual case: all finite), entry by entry only to name a bad one
        if given and not is_finite(given[0] if len(given) == 1 else np.concatenate([np.ravel(v) for v in given])):
            for name, values in (("q", q), ("Px", Px), ("Ax", Ax)):
                if values is not None:
                    problem = values_problem(name, values)
                    if problem is not None:
                        return problem
        if l is not None or u is not None:
            return bounds_problem(self._l_sent if l is None else l, self._u_sent if u is None else u)
        return None

    def warm_start(self, x: FloatArray | None = None, y: FloatArray | None = None) -> None:
        """Start the next solve from primal ``x`` and dual ``y``."""
        x = None if x is None else _vector(x)
        y = None if y is None else _vector(y)
        start = self._start
        if x is not None and y is not None:
            self._start = (x.copy(), y.copy())
        elif start is not None:  # one of the two replaced
            self._start = (start[0] if x is None else x.copy(), start[1] if y is None else y.copy())
        if self._eq is not None:
            x = None if x is None else x * self._d_inv
            y = None if y is None else y * self._yf_inv
        self._solver.warm_start(x, y)

    def cold_start(self) -> None:
        """Start the next solve from zero (forget the previous solution)."""
        self._start = (np.zeros(self.n), np.zeros(self.m))
        self._solver.warm_start(self._start[0], self._start[1])

    def solve(self) -> QPResult:
        """Solve and return a :class:`QPResult` (copies of the solution vectors).

        While :attr:`invalid` is set, OSQP is not called: the status is :data:`INVALID_DATA`
        followed by the reason, and the solution vectors are NaN.
        """
        if self._invalid is not None:
            return QPResult(
                x=np.full(self.n, np.nan),
                y=np.full(self.m, np.nan),
                status=f"{INVALID_DATA}: {self._invalid}",
                iterations=0,
                solve_time=0.0,
                objective=float("nan"),
            )
        self._solver.solve()
        info = self._solver.info
        sol = self._solver.solution
        prim_res, dual_res, obj = info.prim_res, info.dual_res, info.obj_val
        if self._eq is None:
            x = np.array(sol.x)
            y = np.array(sol.y)
        else:  # back from the equilibrated QP; its residuals bound those of the QP given
            x = sol.x * self._eq.D
            y = sol.y * self._yf
            prim_res, dual_res, obj = prim_res * self._prim_f, dual_res * self._dual_f, obj / self._eq.c
        if self._patterns is not None:
            # where OSQP starts next, for a new equilibration (_equilibrate); nothing from a solve without a solution
            self._start = (x, y) if int(info.status_val) in _HAS_ITERATE else None
        polished = int(info.status_polish) == 1
        if polished and not (prim_res <= POLISH_TOL and dual_res <= POLISH_TOL):
            polished = self._polish_exact(float(prim_res), float(dual_res), x)
        return QPResult(
            x=x,
            y=y,
            status=str(info.status),
            iterations=int(info.iter),
            solve_time=float(info.solve_time + info.polish_time),
            objective=float(obj),
            polished=polished,
        )

    def _polish_exact(self, prim_res: float, dual_res: float, x: FloatArray) -> bool:
        """Whether a solution OSQP reports polished meets the KKT conditions to :data:`POLISH_TOL`, relative.

        OSQP accepts a polished solution whose residuals are below ADMM's; where ADMM stopped
        at a loose tolerance on a wrongly identified active set, or where the refinement of
        the regularised polished system did not converge (an ill-conditioned QP), that
        solution can be far from the optimum.  OSQP's residuals after the polish are those
        of its projected solution: the primal ``|Ax - z|`` with ``z`` the projection of ``Ax``
        (a multiplier of the wrong sign is moved to the bound it belongs to, so it shows here
        too) and the dual ``|Px + q + A'y|``.  The primal residual is measured against
        ``max(1, |A| |x|)`` (``|A|`` the largest entry of the matrix last sent), the dual
        against ``max(1, |q|)``.  The dual scale leaves out ``|Px|`` and ``|A'y|`` on purpose:
        on the CSTR of ``examples/09_outputs_and_targets.py`` OSQP's polished solutions keep a
        dual residual of 2e-3 against terms of about 1e5, and with them the closed loop
        departs from the exact plans' by 0.1 K in the jacket temperature.  A polish that is
        exact but whose ``Px`` is large next to ``q`` goes to the exact path too, which costs
        its solve, not accuracy.
        """
        prim_scale = max(1.0, max_abs(self._Ax_sent) * max_abs(x))
        dual_scale = max(1.0, max_abs(self._q_sent))
        return prim_res <= POLISH_TOL * prim_scale and dual_res <= POLISH_TOL * dual_scale
