r"""Diagonal scaling of a QP at the solver's boundary.

With the variables ``z = D \tilde z`` and the rows multiplied by ``E``, the QP

.. math::  \min_z \tfrac12 z^T P z + q^T z \quad \text{s.t.}\quad l \le A z \le u

becomes

.. math::  \min_{\tilde z} \tfrac12 \tilde z^T (D P D) \tilde z + (D q)^T \tilde z
           \quad \text{s.t.}\quad E l \le (E A D) \tilde z \le E u ,

with the same objective value; its solution maps back as ``z = D z~`` and the
multipliers as ``y = E y~``.  The solver's tolerances then apply to the scaled residuals,
so a variable of order 10^4 next to one of order 1 no longer decides them alone.
:class:`ScaledBackend` wraps a backend with that map; every caller keeps the unscaled data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from convexmpc.qp.result import QPResult

__all__ = ["Backend", "Equilibration", "ScaledBackend", "entries", "entry_factors", "equilibrate", "floored", "row_scale"]

FloatArray = NDArray[np.float64]


class Backend(Protocol):
    """What a QP controller needs of its solver object (:class:`~convexmpc.qp.osqp_backend.OSQPBackend`)."""

    n: int
    m: int

    @property
    def invalid(self) -> str | None:
        """Why the data in the solver are not the last ones given (None: they are)."""
        ...

    def update(
        self,
        *,
        q: FloatArray | None = None,
        l: FloatArray | None = None,
        u: FloatArray | None = None,
        Px: FloatArray | None = None,
        Ax: FloatArray | None = None,
    ) -> None:
        """Replace vectors and/or matrix values (same patterns)."""
        ...

    def warm_start(self, x: FloatArray | None = None, y: FloatArray | None = None) -> None:
        """Start the next solve from ``x``, ``y``."""
        ...

    def cold_start(self) -> None:
        """Start the next solve from zero."""
        ...

    def solve(self) -> QPResult:
        """Solve the QP held."""
        ...


def entries(M: sp.csc_matrix) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Row and column index of each stored entry of a CSC matrix, in data order."""
    cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
    return np.asarray(M.indices, dtype=np.intp), cols


def _scale_bounds(e: FloatArray, v: FloatArray) -> FloatArray:
    """``e * v`` with bounds beyond 1e30 (a solver's infinity) kept infinite."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(np.abs(v) >= 1e30, np.copysign(np.inf, v), e * v)


def entry_factors(
    P: sp.csc_matrix, A: sp.csc_matrix, d: FloatArray, e: FloatArray, c: float = 1.0
) -> tuple[FloatArray, FloatArray]:
    """Factors of the stored entries of ``P`` and ``A`` in the scaled QP: ``c d_i d_j`` and ``e_i d_j``, in data order."""
    pr, pc = entries(P)
    ar, ac = entries(A)
    return c * d[pr] * d[pc], e[ar] * d[ac]


def row_scale(A: sp.csc_matrix, d: FloatArray) -> FloatArray:
    """``E``: one over each row's largest entry of ``A D`` (1 for an empty row)."""
    rows, cols = entries(A)
    big = np.zeros(A.shape[0])
    np.maximum.at(big, rows, np.abs(A.data) * d[cols])
    return np.where(big > 0, 1.0 / np.where(big > 0, big, 1.0), 1.0)


#: In the equilibration a norm below the first counts as 1 and one above the second as the second
#: (OSQP's ``OSQP_MIN_SCALING`` and ``OSQP_MAX_SCALING``).
_MIN_NORM, _MAX_NORM = 1e-4, 1e4


def _limited(v: FloatArray) -> FloatArray:
    """Norms as the equilibration uses them: below :data:`_MIN_NORM` 1 (an empty or tiny column is left alone), capped above."""
    return np.minimum(np.where(v < _MIN_NORM, 1.0, v), _MAX_NORM)


def floored(v: float) -> float:
    """A norm or size as the equilibration reads it before capping: below 1e-4 (OSQP's ``OSQP_MIN_SCALING``) it counts as 1."""
    return 1.0 if v < _MIN_NORM else v


def _limited_scalar(v: float) -> float:
    return min(floored(v), _MAX_NORM)


@dataclass(frozen=True)
class Equilibration:
    r"""Diagonal equilibration ``(D, E, c)`` of a QP: the QP solved is ``c D P D``, ``c D q``, ``E A D``, ``E l``, ``E u``.

    Its solution maps back as ``x = D x~`` and the multipliers as ``y = E y~ / c``.
    """

    D: FloatArray
    E: FloatArray
    c: float


def _col_norms(n: int, Pd: FloatArray, pc: NDArray[np.intp]) -> FloatArray:
    """Largest magnitude in each column of the stored upper triangle of ``P`` (its entries ``Pd`` in columns ``pc``).

    Only the stored triangle, as OSQP 1.x's ``csc_col_norm_inf`` reads it in its equilibration.
    """
    out = np.zeros(n)
    np.maximum.at(out, pc, np.abs(Pd))
    return out


def equilibrate(P: sp.csc_matrix, q: FloatArray, A: sp.csc_matrix, iterations: int) -> Equilibration:
    r"""The modified Ruiz equilibration OSQP computes in its setup (``scaling`` iterations), computed here.

    Each iteration scales the variables and the rows by one over the square root of the
    largest magnitude in each column of the KKT matrix ``[[P, A'], [A, 0]]`` (norms below
    1e-4 taken as 1, above 1e4 as 1e4), then the cost by one over
    ``max(mean column norm of P, |q|)`` (limited the same way), as OSQP's ``scale_data``; the
    column norms of ``P`` are those of its stored upper triangle, as OSQP 1.x reads them.
    ``P`` is the upper triangle (CSC), ``A`` CSC.  With the equilibrated data and OSQP's own
    ``scaling`` off, OSQP solves the QP it would have solved at setup; unlike OSQP's, this
    equilibration does not change when the matrices are updated later (OSQP recomputes its
    own in every ``update_data_mat``, about 17 of the 21 µs of an update of the tank's QP).
    """
    n, m = int(P.shape[0]), int(A.shape[0])
    pr, pc = entries(P)
    ar, ac = entries(A)
    Pd = np.array(P.data, dtype=np.float64)
    Ad = np.array(A.data, dtype=np.float64)
    qd = np.array(q, dtype=np.float64)
    D, E, c = np.ones(n), np.ones(m), 1.0
    for _ in range(iterations):
        dn = _col_norms(n, Pd, pc)
        np.maximum.at(dn, ac, np.abs(Ad))
        en = np.zeros(m)
        np.maximum.at(en, ar, np.abs(Ad))
        dt = 1.0 / np.sqrt(_limited(dn))
        et = 1.0 / np.sqrt(_limited(en))
        Pd *= dt[pr] * dt[pc]
        Ad *= et[ar] * dt[ac]
        qd *= dt
        D *= dt
        E *= et
        cost = float(np.mean(_col_norms(n, Pd, pc))) if n else 0.0
        ct = 1.0 / _limited_scalar(max(cost, _limited_scalar(float(np.abs(qd).max(initial=0.0)))))
        Pd *= ct
        qd *= ct
        c *= ct
    return Equilibration(D, E, c)


class ScaledBackend:
    """A backend solving the scaled QP of the module docstring; data in and results out unscaled.

    Parameters
    ----------
    make
        Builds the inner backend from scaled ``(P, q, A, l, u)``.
    P, q, A, l, u
        The unscaled QP (``P`` upper-triangular CSC, ``A`` CSC; patterns fixed).
    d
        Variable scale ``D`` ``(n,)``: the typical magnitude of each variable.
    e
        Row scale ``E`` ``(m,)``; None: :func:`row_scale` of ``A`` given here.
    """

    def __init__(
        self,
        make: Callable[[sp.csc_matrix, FloatArray, sp.csc_matrix, FloatArray, FloatArray], Backend],
        P: sp.csc_matrix,
        q: FloatArray,
        A: sp.csc_matrix,
        l: FloatArray,
        u: FloatArray,
        d: FloatArray,
        e: FloatArray | None = None,
    ) -> None:
        self.d = np.asarray(d, dtype=np.float64)
        self.e = row_scale(A, self.d) if e is None else np.asarray(e, dtype=np.float64)
        self._pf, self._af = entry_factors(P, A, self.d, self.e)
        Ps = P.copy()
        Ps.data = P.data * self._pf
        As = A.copy()
        As.data = A.data * self._af
        ls, us = _scale_bounds(self.e, l), _scale_bounds(self.e, u)
        self._inner: Backend = make(Ps, self.d * q, As, ls, us)
        self.n, self.m = self._inner.n, self._inner.m

    @property
    def invalid(self) -> str | None:
        """The inner backend's :attr:`~convexmpc.qp.osqp_backend.OSQPBackend.invalid`."""
        return self._inner.invalid

    def update(
        self,
        *,
        q: FloatArray | None = None,
        l: FloatArray | None = None,
        u: FloatArray | None = None,
        Px: FloatArray | None = None,
        Ax: FloatArray | None = None,
    ) -> None:
        """Scale and pass on (as the inner backend's ``update``)."""
        self._inner.update(
            q=None if q is None else self.d * q,
            l=None if l is None else _scale_bounds(self.e, l),
            u=None if u is None else _scale_bounds(self.e, u),
            Px=None if Px is None else Px * self._pf,
            Ax=None if Ax is None else Ax * self._af,
        )

    def warm_start(self, x: FloatArray | None = None, y: FloatArray | None = None) -> None:
        """Start from the unscaled ``x``, ``y``."""
        self._inner.warm_start(None if x is None else x / self.d, None if y is None else y / self.e)

    def cold_start(self) -> None:
        """Start the next solve from zero."""
        self._inner.cold_start()

    def solve(self) -> QPResult:
        """Solve the scaled QP and return the unscaled solution and multipliers."""
        r = self._inner.solve()
        return replace(r, x=r.x * self.d, y=r.y * self.e)
