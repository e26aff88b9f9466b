"""The matrix exponential of small matrices with matrix products only (no LAPACK call).

``scipy.linalg.expm`` solves its Padé system through LAPACK in SciPy's own OpenBLAS;
with that library's thread pool (no ``OPENBLAS_NUM_THREADS`` set) and the other core
busy, one 7x7 exponential was measured at 41 ms instead of 40 µs (LTV-MPC 30x slower).
Small products go through a single-threaded kernel, so :func:`expm` (up to
:data:`SMALL_EXPM_N`) uses only those: scaling and squaring with a Taylor polynomial,
``e^M = (T_q(M / 2^s))^(2^s)`` with ``θ = |M / 2^s|_1 <= 1/2`` and the smallest degree
``q <= 14`` with ``θ^(q+1) / (q+1)! <= 2^-56`` (the truncation below the rounding of a
double; 8 for the tank's ZOH matrix), the polynomial by Horner's rule.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

__all__ = ["SMALL_EXPM_N", "expm"]

FloatArray = NDArray[np.float64]

#: Up to this size the product-only method; above, ``scipy.linalg.expm`` (its threads then pay).
SMALL_EXPM_N = 24
_DEGREE = 14
_TOL = 2.0**-56


def expm(M: FloatArray) -> FloatArray:
    """``e^M`` for a square matrix or a stack of them ``(..., n, n)``."""
    M = np.asarray(M, dtype=np.float64)
    n = M.shape[-1]
    if n > SMALL_EXPM_N:
        return np.asarray(scipy.linalg.expm(M))
    norm = float(np.abs(M).sum(axis=-2).max()) if M.size else 0.0  # largest 1-norm of the stack
    if not math.isfinite(norm):
        return np.asarray(scipy.linalg.expm(M))  # as before: non-finite data handled downstream
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    A = M / (2.0**s) if s else M
    theta = norm / 2.0**s
    q, term = 1, theta * theta / 2.0  # term = theta^(q+1) / (q+1)!
    while q < _DEGREE and term > _TOL:
        q += 1
        term *= theta / (q + 1)
    eye = np.eye(n)
    E = eye + A / q
    for k in range(q - 1, 0, -1):
        E = A @ E
        E /= k
        E += eye
    for _ in range(s):
        E = E @ E
    return E
