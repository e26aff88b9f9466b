"""Terminal weights: the discrete Lyapunov equation ``P - A^T P A = Q`` (paper section 5.2)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf

from convexmpc.errors import BoundsError, NotFiniteError
from convexmpc.linalg import solve
from convexmpc.validation import is_finite

__all__ = ["dlyap_terminal", "is_definite", "spectral_radius", "terminal_weight_for"]

FloatArray = NDArray[np.float64]


def spectral_radius(A: FloatArray) -> float:
    """Largest eigenvalue modulus of ``A``."""
    return float(np.abs(np.linalg.eigvals(A)).max())


def is_definite(M: FloatArray) -> bool:
    """True if the symmetric matrix ``M`` is positive definite (its Cholesky factorisation exists).

    LAPACK's ``dpotrf`` is called directly: it reports failure in its ``info`` flag, without
    the exception handling and array checks of :func:`numpy.linalg.cholesky` (a few
    microseconds against ten or more for the small weights of an MPC).
    """
    if not is_finite(M):
        return False
    return bool(dpotrf(M)[1] == 0)


#: Up to this state dimension the Kronecker system (``nx² x nx²``, O(nx⁶)) is solved; above it, the doubling iteration.
KRONECKER_MAX_NX = 8
#: Doubling steps before giving up (each squares the horizon of the series: 2^60 terms).
_DOUBLING_STEPS = 60


def _kronecker(A: FloatArray, Q: FloatArray) -> FloatArray | None:
    """``(I - A^T (x) A^T) vec(P) = vec(Q)`` (row-major vec); None if singular."""
    nx = A.shape[0]
    at = A.T
    lhs = (at[:, None, :, None] * at[None, :, None, :]).reshape(nx * nx, nx * nx)
    np.negative(lhs, out=lhs)
    lhs.ravel()[:: nx * nx + 1] += 1.0  # a view: lhs is contiguous
    try:
        return solve(lhs, Q.reshape(-1)).reshape(nx, nx)
    except np.linalg.LinAlgError:  # exactly singular: an eigenvalue product of A equal to 1
        return None


def _doubling(A: FloatArray, Q: FloatArray) -> FloatArray | None:
    """``P = sum_k (A^T)^k Q A^k`` by doubling: ``P <- P + A_j^T P A_j``, ``A_j <- A_j^2``; None if it does not converge.

    Matrix products only (no LAPACK call, so no thread-pool stall), O(nx³) per step; the
    number of steps grows with ``log2(1 / (1 - rho(A)))`` (about 10-12 for the tank's 0.98).
    """
    P = np.array(Q, dtype=np.float64)
    Ak = np.array(A, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(_DOUBLING_STEPS):
            step = Ak.T @ P @ Ak
            P += step
            size = float(np.abs(step).max())
            if not math.isfinite(size):  # A not Schur stable: the series diverges
                return None
            if size <= 1e-15 * float(np.abs(P).max()):
                return P
            Ak = Ak @ Ak
    return None


def dlyap_terminal(A: FloatArray, Q: FloatArray, *, q_definite: bool | None = None) -> FloatArray:
    """Solve ``P - A^T P A = Q`` for ``P`` (the paper's terminal weight).

    For ``nx <= 8`` through its Kronecker form ``(I - A^T (x) A^T) vec(P) = vec(Q)``, which
    for the small state dimensions of an MPC costs a few microseconds; above, by the
    doubling iteration (matrix products, ``O(nx³)`` each; the Kronecker system would be
    ``O(nx⁶)``: 37 ms at nx = 20 on this machine against 0.2 ms).  Both are checked against
    ``control.dlyap`` in the tests.  The solution is PSD only if ``A`` is Schur stable.

    ``q_definite`` may pass the known answer to "is Q positive definite?" (controllers
    check it once), which saves a factorisation per call.

    Raises
    ------
    BoundsError
        If ``A`` has an eigenvalue on or outside the unit circle: then the equation has no
        PSD solution; pass an explicit terminal weight ``P`` instead.
    NotFiniteError
        If ``A`` or ``Q`` has a NaN or infinite entry (a model linearised where it overflows).
    """
    if not (is_finite(A) and is_finite(Q)):
        raise NotFiniteError("A, Q: the terminal weight from P - A'PA = Q needs finite matrices, got NaN or inf")
    nx = A.shape[0]
    p = _kronecker(A, Q) if nx <= KRONECKER_MAX_NX else _doubling(A, Q)
    if p is not None:
        p = 0.5 * (p + p.T)
        # Lyapunov: with Q positive definite, a positive definite solution exists iff A is
        # Schur stable, so a successful Cholesky factorisation is the stability check.
        if q_definite is None:
            q_definite = is_definite(Q)
        if q_definite and is_definite(p):
            return p
    rho = spectral_radius(A)
    if rho >= 1.0 - 1e-12 or p is None:
        raise BoundsError(
            f"A: the terminal weight from P - A'PA = Q needs a Schur-stable A, got spectral radius {rho:.6g}; pass P= explicitly"
        )
    return p  # Q only semi-definite and A stable: P is PSD


def terminal_weight_for(A: FloatArray, B: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    """The paper's ``P - A^T P A = Q`` when ``A`` is Schur stable, else the Riccati solution.

    For an unstable ``A`` the Lyapunov equation has no PSD solution; the stabilising
    solution of the discrete algebraic Riccati equation (LQR cost-to-go) is then a
    standard terminal weight (it exists when ``(A, B)`` is stabilisable).

    Raises
    ------
    BoundsError
        If neither exists.
    """
    try:
        return dlyap_terminal(A, Q)
    except BoundsError:
        pass
    import scipy.linalg

    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise BoundsError(
            f"A: no terminal weight: A is not Schur stable (spectral radius {spectral_radius(A):.6g}) and the "
            f"Riccati equation has no stabilising solution ({exc}); pass P= explicitly"
        ) from exc
    return 0.5 * (P + P.T)
