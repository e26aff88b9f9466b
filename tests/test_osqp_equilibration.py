"""The equilibration OSQPBackend keeps from the first matrix update on.

OSQP recomputes its Ruiz equilibration in every ``update_data_mat``; the backend computes
OSQP's equilibration of the setup data once (``convexmpc.qp.scaling.equilibrate``) and gives
OSQP the equilibrated data with its own scaling off.  Checked here: the equilibration is
OSQP's own (the ADMM iterates agree), the update path equals a rebuild and an independent
solver, the switch keeps the warm start, a QP whose matrices never change keeps OSQP's
scaling, a refused matrix update is held back, and the exactness flag stays honest on a badly
scaled QP.
"""

from __future__ import annotations

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from convexmpc.errors import ConfigurationError
from convexmpc.qp.checks import INVALID_DATA
from convexmpc.qp.osqp_backend import EQUILIBRATION_DRIFT, POLISH_TOL, OSQPBackend, OSQPSettings
from convexmpc.qp.refine import solve_clarabel
from convexmpc.qp.scaling import entries, equilibrate

RNG = np.random.default_rng(2512)
#: ADMM allowed to converge on the badly scaled random QPs (the backend alone has no exact path)
_PATIENT = OSQPSettings(max_iter=100_000)


def _qp(n: int = 10, m_extra: int = 6, spread: float = 3.0, rng: np.random.Generator = RNG):
    """A random strictly convex QP with box and general rows; variables differ in size by up to 10^spread."""
    d = 10.0 ** rng.uniform(-1, spread - 1, n)
    M = rng.normal(size=(n, n))
    Pfull = np.diag(1 / d) @ (M @ M.T + np.eye(n)) @ np.diag(1 / d)
    P = sp.csc_matrix(np.triu(Pfull))
    q = rng.normal(size=n) / d * 10.0
    G = rng.normal(size=(m_extra, n)) / d
    A = sp.csc_matrix(np.vstack([np.eye(n), G]))
    z0 = rng.normal(size=n) * d * 0.1
    width = np.abs(A.toarray()) @ d * 0.2
    lo = A @ z0 - width
    hi = A @ z0 + width
    lo[0], hi[1] = -np.inf, np.inf
    return P, q, A, lo, hi


def _admm_only(**extra: object) -> dict[str, object]:
    kw = OSQPSettings(polishing=False, adaptive_rho=False, check_termination=0, max_iter=60).to_osqp(10)
    kw.update(extra)
    return kw


def _kkt(P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, x: np.ndarray, y: np.ndarray) -> float:
    """Largest stationarity residual |Px + q + A'y| of the QP, relative to max(1, |q|)."""
    Pf = P + sp.triu(P, 1).T
    return float(np.abs(Pf @ x + q + A.T @ y).max() / max(1.0, np.abs(q).max()))


def test_the_equilibration_is_osqps_own() -> None:
    """60 ADMM iterations on OSQP's scaling and on ours with OSQP's off: the same iterates to rounding."""
    P, q, A, lo, hi = _qp()
    own = osqp.OSQP()
    own.setup(P, q, A, lo, hi, **_admm_only())
    r1 = own.solve()
    eq = equilibrate(P, q, A, 10)
    pr, pc = entries(P)
    ar, ac = entries(A)
    Ps, As = P.copy(), A.copy()
    Ps.data = P.data * eq.c * eq.D[pr] * eq.D[pc]
    As.data = A.data * eq.E[ar] * eq.D[ac]
    ours = osqp.OSQP()
    ours.setup(Ps, eq.c * eq.D * q, As, eq.E * np.maximum(lo, -1e30), eq.E * np.minimum(hi, 1e30), **_admm_only(scaling=0))
    r2 = ours.solve()
    assert r1.info.iter == r2.info.iter == 60
    np.testing.assert_allclose(eq.D * r2.x, r1.x, rtol=1e-9, atol=1e-12 * np.abs(r1.x).max())
    np.testing.assert_allclose(eq.E / eq.c * r2.y, r1.y, rtol=1e-7, atol=1e-10 * np.abs(r1.y).max())
    assert not np.allclose(eq.D, 1.0)  # the QP is badly scaled: the equilibration does something


def test_no_equilibration_without_scaling() -> None:
    eq = equilibrate(*_qp()[:3], 0)
    assert eq.c == 1.0 and np.all(eq.D == 1.0) and np.all(eq.E == 1.0)
    P, q, A, lo, hi = _qp()
    b = OSQPBackend(P, q, A, lo, hi, OSQPSettings(scaling=0))
    b.update(Ax=A.data * 1.1)
    assert b._eq is None and b._patterns is None


def test_vector_updates_keep_osqps_scaling_and_a_matrix_update_switches_once() -> None:
    P, q, A, lo, hi = _qp()
    b = OSQPBackend(P, q, A, lo, hi)
    b.solve()
    b.update(q=2.0 * q, l=lo - 0.1, u=hi + 0.1)
    assert b._eq is None  # an LMPC-like QP: OSQP's own scaling, no Python on the way
    A2 = A.copy()
    A2.data = A.data * 1.05
    b.update(Ax=A2.data)
    first = b._eq
    assert first is not None
    ref = equilibrate(P, 2.0 * q, A2, b.settings.scaling)  # of the data at the switch
    np.testing.assert_array_equal(first.D, ref.D)
    np.testing.assert_array_equal(first.E, ref.E)
    assert first.c == ref.c
    b.update(Px=P.data * 3.0, Ax=A.data * 0.5)
    assert b._eq is first  # kept: an update within the drift does not re-equilibrate
    b.solve()


@pytest.mark.parametrize(("p_factor", "a_factor"), [(None, 1.0), (1.0, 1.0 / (3 * EQUILIBRATION_DRIFT)), (1e-3, 1.0)])
def test_data_that_drift_far_go_back_to_osqps_own_equilibration(p_factor: float | None, a_factor: float) -> None:
    """Beyond the drift OSQP's equilibration of every update takes over, for good; the answer is a fresh backend's.

    The cost is scaled as a whole and the rows with their bounds, so the solution stays the same.
    ``p_factor`` None: the cost grows to three times the band's upper end, ``3 drift max(s, 1)``.
    """
    P, q, A, lo, hi = _qp()
    b = OSQPBackend(P, q, A, lo, hi)
    b.update(Ax=A.data.copy())
    assert b._eq is not None
    first_x = b.solve().x
    if p_factor is None:
        size = float(np.abs(P.data * b._pf).max())
        p_factor = 3 * EQUILIBRATION_DRIFT * max(size, 1.0) / size
    P2, A2 = P.copy(), A.copy()
    P2.data, A2.data = P.data * p_factor, A.data * a_factor
    assert not b._fits(P2.data * b._pf, A2.data * b._af)  # the premise: outside the band
    lo2, hi2, q2 = lo * a_factor, hi * a_factor, q * p_factor  # the same feasible set and minimiser
    b.update(q=q2, l=lo2, u=hi2, Px=P2.data, Ax=A2.data)
    assert b._eq is None and b._patterns is None
    res = b.solve()
    fresh = OSQPBackend(P2, q2, A2, lo2, hi2).solve()
    assert res.polished and fresh.polished
    np.testing.assert_allclose(res.x, fresh.x, atol=1e-8 * np.abs(fresh.x).max())
    np.testing.assert_allclose(res.x, first_x, atol=1e-7 * np.abs(first_x).max())
    b.update(Px=P.data.copy(), Ax=A.data.copy(), q=q, l=lo, u=hi)  # back within the drift: OSQP's own still
    assert b._eq is None
    np.testing.assert_allclose(b.solve().x, first_x, atol=1e-7 * np.abs(first_x).max())


def test_a_small_equilibrated_cost_may_grow_to_unit_size_and_no_further() -> None:
    """An equilibrated cost matrix far below unit size (a large linear cost sets OSQP's cost scaling)
    keeps the equilibration while it grows toward 1, by far more than the drift factor, and gives it
    up beyond ``EQUILIBRATION_DRIFT`` times unit size; the answers are a fresh backend's and Clarabel's.
    """
    P, q, A, lo, hi = _qp(rng=np.random.default_rng(7))
    q = q * 1e4  # the cost scaling follows |q|: the equilibrated P is small
    b = OSQPBackend(P, q, A, lo, hi, _PATIENT)
    b.update(Px=P.data.copy(), Ax=A.data.copy())
    first = b._eq
    assert first is not None
    small = float(np.abs(P.data * b._pf).max())
    assert small < 1.0 / (3 * EQUILIBRATION_DRIFT)
    # the equilibrated cost at half and at twice the band's upper end (drift x unit size): kept, then given up
    for factor, kept in ((0.5 * EQUILIBRATION_DRIFT / small, True), (2 * EQUILIBRATION_DRIFT / small, False)):
        P2 = P.copy()
        P2.data = P.data * factor
        b.update(Px=P2.data)
        assert (b._eq is first) is kept
        res = b.solve()
        fresh = OSQPBackend(P2, q, A, lo, hi, _PATIENT).solve()
        oracle = solve_clarabel(P2, q, A, lo, hi)
        scale = np.abs(oracle.x).max()
        assert res.polished and fresh.polished
        np.testing.assert_allclose(res.x, fresh.x, atol=1e-8 * scale)
        np.testing.assert_allclose(res.x, oracle.x, atol=1e-7 * scale)


def test_keep_equilibration_off_is_osqps_own_and_checked() -> None:
    P, q, A, lo, hi = _qp()
    b = OSQPBackend(P, q, A, lo, hi, OSQPSettings(keep_equilibration=False))
    b.update(Ax=A.data * 1.01)
    assert b._eq is None and b._patterns is None and b.solve().polished
    assert "keep_equilibration" not in OSQPSettings().to_osqp()
    with pytest.raises(ConfigurationError, match="keep_equilibration: expected True or False"):
        OSQPSettings(keep_equilibration="yes")  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_update_path_equals_a_rebuild_and_clarabel(seed: int) -> None:
    """Solve, update every array (vectors and matrix values) twice; each answer equals a fresh backend's and Clarabel's."""
    rng = np.random.default_rng(seed)
    P, q, A, lo, hi = _qp(rng=rng)
    b = OSQPBackend(P, q, A, lo, hi, _PATIENT)
    b.solve()
    for k in range(2):
        P2 = P.copy()
        P2.data = P.data * (1.0 + 0.3 * rng.uniform(size=P.nnz))
        P2 = sp.csc_matrix(np.triu((P2 + sp.triu(P2, 1).T).toarray() + (k + 1) * np.diag(np.abs(P.diagonal()))))
        assert np.array_equal(entries(P2)[0], entries(P)[0])  # the same pattern
        A2 = A.copy()
        A2.data = A.data * (1.0 + 0.2 * rng.normal(size=A.nnz))
        q2 = q + rng.normal(size=q.size) * np.abs(q).max() * 0.1
        b.update(q=q2, l=lo, u=hi, Px=P2.data, Ax=A2.data)
        res = b.solve()
        fresh = OSQPBackend(P2, q2, A2, lo, hi, _PATIENT).solve()
        oracle = solve_clarabel(P2, q2, A2, lo, hi)
        assert res.polished and fresh.polished
        scale = np.abs(oracle.x).max()
        np.testing.assert_allclose(res.x, fresh.x, atol=1e-8 * scale)
        np.testing.assert_allclose(res.x, oracle.x, atol=1e-7 * scale)
        assert res.objective == pytest.approx(fresh.objective, rel=1e-9)
        assert _kkt(P2, q2, A2, res.x, res.y) <= 1e-8


def test_the_switch_keeps_the_warm_start() -> None:
    """A matrix update with the same values after a solve: the next solve starts at the solution."""
    P, q, A, lo, hi = _qp()
    warm = OSQPBackend(P, q, A, lo, hi)
    first = warm.solve()
    assert first.iterations > 10
    warm.update(Px=P.data.copy(), Ax=A.data.copy())
    again = warm.solve()
    assert again.iterations == 10  # the first termination check
    np.testing.assert_allclose(again.x, first.x, atol=1e-9 * np.abs(first.x).max())
    cold = OSQPBackend(P, q, A, lo, hi)
    cold.solve()
    cold.update(Px=P.data.copy(), Ax=A.data.copy())
    cold.cold_start()
    assert cold.solve().iterations > again.iterations


def test_an_explicit_warm_start_before_the_switch_is_kept() -> None:
    P, q, A, lo, hi = _qp()
    ref = OSQPBackend(P, q, A, lo, hi).solve()
    b = OSQPBackend(P, q, A, lo, hi)
    b.warm_start(ref.x, ref.y)
    b.update(Ax=A.data.copy())
    assert b.solve().iterations == 10


@pytest.mark.parametrize("switched", [False, True])
def test_a_refused_matrix_update_is_held_back(switched: bool) -> None:
    """At the switch to the kept equilibration, or after it: the refused values stay out until valid ones arrive."""
    P, q, A, lo, hi = _qp()
    b = OSQPBackend(P, q, A, lo, hi)
    if switched:
        b.update(Ax=A.data.copy())
        assert b._eq is not None
    good = b.solve()
    bad = P.copy()
    bad.data = -P.data  # not PSD: OSQP refuses the KKT matrix
    b.update(Px=bad.data)
    assert b.invalid is not None and "not quasi-definite" in b.invalid
    assert b.solve().status.startswith(INVALID_DATA)
    b.update(q=q)  # the refused matrix is held and offered again: still refused
    assert b.invalid is not None and b.solve().status.startswith(INVALID_DATA)
    b.update(Px=P.data.copy())
    assert b.invalid is None and b._eq is not None
    res = b.solve()
    assert res.polished
    np.testing.assert_allclose(res.x, good.x, atol=1e-8 * np.abs(good.x).max())


@pytest.mark.parametrize("spread", [2.0, 5.0])
def test_an_exact_flag_on_the_kept_equilibration_is_honest(spread: float) -> None:
    """On badly scaled QPs, a solution is marked polished only if it meets the KKT conditions of the QP given to POLISH_TOL.

    Variables spread over 10^2 (every polish exact) and 10^5 (OSQP's polishes of the
    equilibrated QP are inexact in the QP given, and refused).
    """
    rng = np.random.default_rng(int(spread))
    P, q, A, lo, hi = _qp(n=12, m_extra=8, spread=spread, rng=rng)
    b = OSQPBackend(P, q, A, lo, hi, _PATIENT)
    b.update(Ax=A.data.copy())
    assert b._eq is not None
    Pf = P + sp.triu(P, 1).T
    accepted = refused = 0
    for _ in range(5):
        q2 = q * (1.0 + 0.5 * rng.normal(size=q.size))
        b.update(q=q2)
        res = b.solve()
        if int(b._solver.info.status_polish) != 1:
            continue
        dual = np.abs(Pf @ res.x + q2 + A.T @ res.y).max() / max(1.0, np.abs(q2).max())
        Ax = A @ res.x
        prim = max(np.maximum(lo - Ax, 0.0).max(initial=0.0), np.maximum(Ax - hi, 0.0).max(initial=0.0))
        prim /= max(1.0, np.abs(A.data).max() * np.abs(res.x).max())
        if res.polished:
            accepted += 1
            assert dual <= POLISH_TOL and prim <= POLISH_TOL
            oracle = solve_clarabel(P, q2, A, lo, hi)
            np.testing.assert_allclose(res.x, oracle.x, atol=1e-7 * np.abs(oracle.x).max())
        else:
            refused += 1
            assert max(dual, prim) > POLISH_TOL  # refused because it is inexact, not by an over-cautious bound
    if spread == 2.0:
        assert accepted == 5
    else:
        assert refused >= 2


def _small_qp():
    P = sp.csc_matrix(np.diag([1.0, 10.0, 100.0]))
    A = sp.csc_matrix(np.vstack([np.diag([1.0, 2.0, 3.0]), np.ones((1, 3))]))
    return P, -10.0 * np.ones(3), A, np.array([-1.0, -2.0, -3.0, -1e30]), np.array([0.1, 0.2, 0.3, 0.5])


@pytest.mark.parametrize("keep", [True, False])
def test_columns_lists_and_a_full_cost_matrix_are_read_as_osqp_reads_them(keep: bool) -> None:
    """Column-shaped vectors (kept from before the switch too), lists, and a full symmetric P: the same QP."""
    P, q, A, lo, hi = _small_qp()
    settings = OSQPSettings(keep_equilibration=keep)
    ref = OSQPBackend(P, q, A, lo, hi, settings).solve()
    b = OSQPBackend(P, q[:, None], A, lo, hi, settings)
    b.update(l=lo[:, None], u=hi[:, None])
    b.update(Ax=A.data.copy())  # the switch rebuilds the QP from the vectors kept
    res = b.solve()
    np.testing.assert_allclose(res.x, ref.x, atol=1e-9)
    b.warm_start(res.x[:, None], res.y[:, None])
    b.update(q=list(q), Px=list(P.data))
    assert b.solve().iterations == 10  # a column warm start is the start given
    Pfull = sp.csc_matrix(np.diag([1.0, 10.0, 100.0]) + np.diag([0.5, 0.5], 1) + np.diag([0.5, 0.5], -1))
    full = OSQPBackend(Pfull, q, A, lo, hi, settings)
    upper = sp.triu(Pfull, format="csc")
    full.update(Px=upper.data * 2.0, Ax=A.data.copy())
    expected = OSQPBackend(sp.csc_matrix(upper * 2.0), q, A, lo, hi, settings).solve()
    np.testing.assert_allclose(full.solve().x, expected.x, atol=1e-9)


def test_no_start_is_kept_from_an_infeasible_solve() -> None:
    """After a primal infeasible solve the switch starts OSQP from zero, not from the diverged iterates."""
    P = sp.eye(3, format="csc")
    A = sp.csc_matrix(np.vstack([np.eye(3), np.ones((1, 3))]))
    lo, hi = np.array([0.0, 0.0, 0.0, 5.0]), np.array([1.0, 1.0, 1.0, 6.0])
    b = OSQPBackend(P, np.ones(3), A, lo, hi)
    assert b.solve().status == "primal infeasible"
    lo2, hi2 = np.array([0.0, 0.0, 0.0, 1.0]), np.array([1.0, 1.0, 1.0, 2.0])
    b.update(l=lo2, u=hi2, Ax=A.data.copy())
    res = b.solve()
    oracle = solve_clarabel(P, np.ones(3), A, lo2, hi2)
    assert res.status == "solved" and res.polished
    np.testing.assert_allclose(res.x, oracle.x, atol=1e-8)


def test_the_statuses_with_an_iterate_are_osqps() -> None:
    from convexmpc.qp.osqp_backend import _HAS_ITERATE

    names = ("OSQP_SOLVED", "OSQP_SOLVED_INACCURATE", "OSQP_MAX_ITER_REACHED", "OSQP_TIME_LIMIT_REACHED")
    assert _HAS_ITERATE == {int(getattr(osqp.SolverStatus, name)) for name in names}
