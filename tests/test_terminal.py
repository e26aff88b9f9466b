"""Against SciPy: the terminal weight ``P - A^T P A = Q`` (Kronecker, doubling), the product-only expm, the small solve."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from convexmpc.control.terminal import KRONECKER_MAX_NX, _doubling, _kronecker, dlyap_terminal, is_definite
from convexmpc.errors import BoundsError


def _random_stable(nx: int, rho: float, seed: int) -> np.ndarray:
    M = np.random.default_rng(seed).standard_normal((nx, nx))
    return rho * M / np.abs(np.linalg.eigvals(M)).max()


@pytest.mark.parametrize("nx", [1, 4, KRONECKER_MAX_NX, KRONECKER_MAX_NX + 1, 20, 50])
@pytest.mark.parametrize("rho", [0.3, 0.98, 0.9999])
def test_dlyap_equals_scipy(nx: int, rho: float) -> None:
    A = _random_stable(nx, rho, seed=nx)
    Q = np.diag(np.linspace(1.0, 2.0, nx))
    P = dlyap_terminal(A, Q)
    oracle = scipy.linalg.solve_discrete_lyapunov(A.T, Q)  # A'PA - P + Q = 0
    scale = np.abs(oracle).max()
    np.testing.assert_allclose(P, oracle, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(P - A.T @ P @ A, Q, rtol=0, atol=1e-12 * scale)
    np.testing.assert_array_equal(P, P.T)


@pytest.mark.parametrize("nx", [3, 8])
def test_kronecker_and_doubling_agree(nx: int) -> None:
    A = _random_stable(nx, 0.95, seed=7)
    Q = np.eye(nx)
    Pk, Pd = _kronecker(A, Q), _doubling(A, Q)
    assert Pk is not None and Pd is not None
    np.testing.assert_allclose(Pd, Pk, rtol=0, atol=1e-11 * np.abs(Pk).max())


def test_semidefinite_q_gives_the_psd_solution() -> None:
    A = _random_stable(12, 0.9, seed=3)
    Q = np.zeros((12, 12))
    Q[0, 0] = 1.0
    P = dlyap_terminal(A, Q)
    np.testing.assert_allclose(P, scipy.linalg.solve_discrete_lyapunov(A.T, Q), rtol=0, atol=1e-12)


@pytest.mark.parametrize("nx", [4, 12])
def test_unstable_a_is_refused(nx: int) -> None:
    A = np.diag(np.r_[1.05, np.full(nx - 1, 0.5)])
    assert _doubling(A, np.eye(nx)) is None
    with pytest.raises(BoundsError, match="Schur-stable"):
        dlyap_terminal(A, np.eye(nx))


def test_an_eigenvalue_on_the_unit_circle_makes_the_kronecker_system_singular() -> None:
    A = np.diag([1.0, 0.5, 0.2, -0.3])  # 1 * 1 = 1: I - A' (x) A' has a zero on its diagonal
    assert _kronecker(A, np.eye(4)) is None
    with pytest.raises(BoundsError, match="spectral radius 1"):
        dlyap_terminal(A, np.eye(4))


def test_a_non_finite_matrix_is_refused_by_name() -> None:
    from convexmpc.errors import NotFiniteError

    A = np.diag([0.5, np.nan, 0.2, 0.1])
    with pytest.raises(NotFiniteError, match="A, Q"):
        dlyap_terminal(A, np.eye(4))
    with pytest.raises(NotFiniteError, match="A, Q"):
        dlyap_terminal(np.eye(4) * 0.5, np.diag([1.0, np.inf, 1.0, 1.0]))


def test_is_definite_against_the_eigenvalues() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        M = rng.standard_normal((4, 4))
        M = M + M.T + rng.uniform(-3.0, 3.0) * np.eye(4)
        assert is_definite(M) == bool(np.linalg.eigvalsh(M).min() > 0.0)
    assert not is_definite(np.array([[np.nan, 0.0], [0.0, 1.0]]))
    assert not is_definite(np.array([[np.inf, 0.0], [0.0, 1.0]]))
    assert not is_definite(np.zeros((3, 3)))


@pytest.mark.parametrize("scale", [0.0, 1e-3, 0.1, 1.0, 8.0])
def test_product_only_expm_equals_scipy(scale: float) -> None:
    from convexmpc.model.expm import expm

    rng = np.random.default_rng(int(scale * 10))
    M = scale * rng.standard_normal((7, 7))
    stack = scale * rng.standard_normal((5, 4, 4))
    for X in (M, stack):  # relative to the largest entry: both methods lose digits with |M|
        ref = scipy.linalg.expm(X)
        assert np.abs(expm(X) - ref).max() <= 1e-11 * np.abs(ref).max()


def test_small_solve_equals_numpy_and_refuses_a_singular_matrix() -> None:
    from convexmpc.linalg import solve

    rng = np.random.default_rng(11)
    for n in (1, 2, 4, 9):
        a = rng.standard_normal((n, n)) + n * np.eye(n)
        b, B = rng.standard_normal(n), rng.standard_normal((n, 3))
        np.testing.assert_allclose(solve(a, b), np.linalg.solve(a, b), rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(solve(a, B), np.linalg.solve(a, B), rtol=1e-13, atol=1e-14)
        assert solve(a, B).shape == (n, 3)
    with pytest.raises(np.linalg.LinAlgError, match="Singular"):
        solve(np.array([[1.0, 2.0], [2.0, 4.0]]), np.ones(2))
    assert not np.isfinite(solve(np.array([[np.nan, 0.0], [0.0, 1.0]]), np.ones(2))).all()
    # shapes LAPACK's wrapper would refuse with its own error: refused with the shapes; no unknowns: an empty solution
    from convexmpc.errors import DimensionError

    bad = ((np.ones((2, 3)), np.ones(2)), (np.eye(2), np.ones(3)), (np.eye(2), np.ones((2, 2, 1))), (np.ones(2), np.ones(2)))
    for a, b in bad:
        with pytest.raises(DimensionError, match=r"a, b: expected a square"):
            solve(a, b)
    assert solve(np.zeros((0, 0)), np.zeros(0)).shape == (0,)
    assert solve(np.zeros((0, 0)), np.zeros((0, 2))).shape == (0, 2)
