"""Reliability (issue #19): QP data are checked before they reach OSQP, so OSQP never prints.

OSQP's C code prints "ERROR in osqp_update_data_vec: Problem data validation" (a lower
bound above the upper one, e.g. a measured level of 1e31 clipped to OSQP's infinity) or
"KKT matrix is not quasidefinite" (NaN in the matrices) and keeps its old data.  The
backend refuses such data itself: a clear error at setup, the status "invalid data" at
the next solve (so a controller takes its documented fallback), OSQP's data unchanged
until valid data arrive.  ``capfd`` sees what C code writes to the file descriptors.
"""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from test_lmpc import cvxpy_oracle

from convexmpc import LMPC, LTVMPC, NLMPC, OSQPSettings, SolveStatus
from convexmpc.control.cvxpy_formulation import CvxpyMPC
from convexmpc.errors import BoundsError, NotFiniteError
from convexmpc.qp.checks import INVALID_DATA
from convexmpc.qp.osqp_backend import POLISH_TOL, OSQPBackend
from convexmpc.qp.refine import polish_active_set, solve_clarabel, solve_exact
from convexmpc.study.benchmark import PAPER_X0
from plants import QuadrupleTank


def _box_qp() -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
    """min 1/2 |z|^2 + q'z, -1 <= z <= 1, with q = (3, -0.5): z = (-1, 0.5), one bound active."""
    eye = sp.csc_matrix(sp.eye(2))
    return sp.triu(eye, format="csc"), np.array([3.0, -0.5]), eye, -np.ones(2), np.ones(2)


def _quiet(capfd: pytest.CaptureFixture[str]) -> None:
    out, err = capfd.readouterr()
    assert out == "" and err == "", f"the solver printed: {out!r} {err!r}"


@pytest.mark.parametrize(
    ("update", "match"),
    [
        ({"l": np.array([2.0, -1.0]), "u": np.ones(2)}, r"l\[0\] = 2\.0 > u\[0\] = 1\.0"),
        ({"l": np.array([1e31, -1.0]), "u": np.array([1e31, 1.0])}, r"l\[0\] = 1e\+31 > u\[0\] = 1e\+30"),
        ({"q": np.array([np.nan, 0.0])}, r"q\[0\] = nan is not finite"),
        ({"l": np.array([np.nan, -1.0]), "u": np.ones(2)}, r"a bound is NaN"),
        ({"Px": np.array([np.inf, 1.0])}, r"Px\[0\] = inf is not finite"),
        ({"Ax": np.array([1.0, np.nan])}, r"Ax\[1\] = nan is not finite"),
    ],
)
def test_invalid_update_is_held_back_and_reported_by_solve(
    update: dict[str, np.ndarray], match: str, capfd: pytest.CaptureFixture[str]
) -> None:
    backend = OSQPBackend(*_box_qp())
    good = backend.solve()
    assert good.status == "solved"
    backend.update(**update)
    res = backend.solve()
    assert res.status.startswith(INVALID_DATA) and not res.acceptable
    assert backend.invalid is not None
    assert re.search(match, res.status), res.status
    # valid data again: everything held back is replaced and sent, the solver is back
    backend.update(q=np.array([3.0, -0.5]), l=-np.ones(2), u=np.ones(2), Px=np.ones(2), Ax=np.ones(2))
    again = backend.solve()
    assert backend.invalid is None and again.status == "solved"
    np.testing.assert_allclose(again.x, good.x, atol=1e-6)
    _quiet(capfd)


def test_setup_refuses_bad_data_naming_the_array(capfd: pytest.CaptureFixture[str]) -> None:
    P, q, A, l, u = _box_qp()
    with pytest.raises(NotFiniteError, match=r"^q: .*q\[1\] = inf"):
        OSQPBackend(P, np.array([0.0, np.inf]), A, l, u)
    with pytest.raises(NotFiniteError, match=r"^l, u: .*NaN"):
        OSQPBackend(P, q, A, np.array([np.nan, 0.0]), u)
    with pytest.raises(BoundsError, match=r"^l, u: .*l\[1\] = 3\.0 > u\[1\] = 1\.0"):
        OSQPBackend(P, q, A, np.array([0.0, 3.0]), u)
    Pbad = P.copy()
    Pbad.data[0] = np.nan
    with pytest.raises(NotFiniteError, match=r"^P: "):
        OSQPBackend(Pbad, q, A, l, u)
    _quiet(capfd)


def test_clarabel_refinement_refuses_invalid_data_without_calling_the_solver(capfd: pytest.CaptureFixture[str]) -> None:
    P, q, A, l, u = _box_qp()
    res = solve_clarabel(P, np.array([np.nan, 0.0]), A, l, u)
    assert res.status.startswith(INVALID_DATA) and not res.acceptable
    assert solve_clarabel(P, q, A, l, u).status == "solved"
    _quiet(capfd)


def test_lmpc_with_an_absurd_measurement_falls_back_quietly_and_recovers(capfd: pytest.CaptureFixture[str]) -> None:
    model = QuadrupleTank()
    x, u = model.steady_state(0.5, 0.75)
    ctrl = LMPC(model)
    assert ctrl.step(x, x, u).status is SolveStatus.SOLVED
    with np.errstate(all="ignore"):  # the fallback plan predicts from the absurd state
        sol = ctrl.step(np.full(4, 1e31), x, u)
    assert sol.status is SolveStatus.FALLBACK and sol.qp_status.startswith(INVALID_DATA)
    assert np.all(sol.u >= model.u_min) and np.all(sol.u <= model.u_max)
    assert ctrl.step(x, x, u).status is SolveStatus.SOLVED
    _quiet(capfd)


class _NaNJacobian(QuadrupleTank):
    """The Torricelli model whose Jacobians turn NaN while ``broken`` (a model failing mid-run)."""

    broken = False

    def step_and_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x_next, A, B = super().step_and_jacobians(x, u)
        return (x_next, A * np.nan, B) if self.broken else (x_next, A, B)


def test_nlmpc_with_nan_jacobians_falls_back_quietly(capfd: pytest.CaptureFixture[str]) -> None:
    model = _NaNJacobian()
    x, u = model.steady_state(0.5, 0.75)
    ctrl = NLMPC(model)
    assert ctrl.step(x, x, u).status is SolveStatus.SOLVED
    model.broken = True
    sol = ctrl.step(x, x, u)
    assert sol.status is SolveStatus.FALLBACK and INVALID_DATA in sol.qp_status
    assert np.isfinite(sol.u).all()
    model.broken = False
    assert ctrl.step(x, x, u).status is SolveStatus.SOLVED
    _quiet(capfd)


@pytest.mark.parametrize("key", ["lmpc", "ltv", "nlmpc", "nnmpc"])
def test_a_normal_closed_loop_prints_nothing(key: str, capfd: pytest.CaptureFixture[str]) -> None:
    from convexmpc import simulate
    from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
    from convexmpc.study.registry import CONTROLLERS, make_plant, prediction_model

    model = prediction_model()
    schedule = schedule_from_levels(model, [(150.0, 0.65, 0.65), (300.0, 0.5, 0.75)])
    traj = simulate(make_plant("fine"), CONTROLLERS[key][1](model, 5), schedule, PAPER_X0)
    assert traj.fallbacks == 0
    _quiet(capfd)


@pytest.mark.parametrize("scale", [1.0, 1e5])  # the cost in other units: the regularisation must not depend on them
def test_polishing_a_degenerate_vertex_is_exact_and_quiet(scale: float, capfd: pytest.CaptureFixture[str]) -> None:
    # min 1/2 |z|^2 - (2, 2)'z with z1 <= 1, z2 <= 1 and z1 + z2 <= 2: three rows active at (1, 1),
    # one of them redundant, so the unregularised KKT matrix is singular (SuperLU printed BLAS errors)
    P = sp.triu(scale * sp.eye(2), format="csc")
    q = scale * np.array([-2.0, -2.0])
    A = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    l, u = np.full(3, -np.inf), np.array([1.0, 1.0, 2.0])
    kkt = np.block([[np.eye(2), A.toarray().T], [A.toarray(), np.zeros((3, 3))]])
    assert np.linalg.matrix_rank(kkt) == 4  # of 5
    ref = solve_clarabel(P, q, A, l, u)
    got = polish_active_set(P, q, A, l, u, ref.x, ref.y)
    assert got is not None
    x, y = got
    np.testing.assert_allclose(x, [1.0, 1.0], atol=1e-12)
    # a valid multiplier split: stationarity P x + q + A'y = 0 with y >= 0 on the active upper bounds
    np.testing.assert_allclose(scale * x + q + A.T @ y, 0.0, atol=1e-12 * scale)
    assert (y >= -1e-12 * scale).all()
    _quiet(capfd)


@pytest.mark.parametrize("weight", [1.0, 1e4])
def test_polishing_a_badly_scaled_mpc_qp(weight: float) -> None:
    """The tank's LMPC QP with state weights 1e4 (cost entries of 3e5 next to constraint entries of 1) is polished exactly."""
    model = QuadrupleTank()
    ctrl = LMPC(model, 10, Q=weight * np.eye(4))
    xr, ur = model.steady_state(0.5, 0.75)
    ctrl.step(np.array([0.6, 0.6, 0.6, 0.6]), xr, ur)
    d = ctrl.qp.data()
    ref = solve_clarabel(d.P, d.q, d.A, d.l, d.u)
    got = polish_active_set(d.P, d.q, d.A, d.l, d.u, ref.x, ref.y)
    assert got is not None
    x, y = got
    full = d.P + sp.triu(d.P, 1).T
    stationarity = full @ x + d.q + d.A.T @ y
    assert np.abs(stationarity).max() <= 1e-8 * max(1.0, np.abs(d.q).max())
    np.testing.assert_allclose(x, ref.x, atol=1e-7 * (1 + np.abs(ref.x).max()))


@pytest.mark.parametrize("dense", [True, False])
def test_lmpc_on_a_degenerate_problem_prints_nothing(
    dense: bool, capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # every feature of the problem description at once: OSQP stops at an iteration limit of 100, the
    # exact path solves the QP (DAQP on the dense matrices; with dense=False Clarabel, whose active-set
    # polish then meets redundant active rows)
    from test_general_problem import CASES, _check_against_oracle, _make

    import convexmpc.qp.refine as refine

    if not dense:
        monkeypatch.setattr(refine, "DENSE_EXACT_VARIABLES", 0)
    model, options, x0, yr, ur = CASES["everything"]
    assert "settings" not in options
    ctrl = _make(LMPC, model, {**options, "settings": OSQPSettings(max_iter=100)})
    lin = ctrl.linear_model
    x = np.array(x0)
    for _ in range(2):
        sol = ctrl.step(x, yr, ur)
        _check_against_oracle(ctrl, sol, x, lin.A, lin.B, lin.c)
        assert ctrl._last.polished and ctrl._last.refined_by == ("daqp" if dense else "clarabel")
        x = model.step(x, sol.u)
    _quiet(capfd)


def test_a_polish_on_the_wrong_active_set_is_not_taken_as_exact() -> None:
    """ADMM stopped at 1e-4 on a cold-started tank QP: OSQP's polish (accepted by OSQP) is 0.054 off; the exact path corrects it.

    The QP is the LMPC of the tank linearised where LTV-MPC was on the 14th step of a run
    through three set-points (found by the LTV-MPC update test).  OSQP reports the polish
    successful with a dual residual of 7.9e-4 against |q| of about 1e3.
    """
    model = QuadrupleTank()
    ltv = LTVMPC(model, relinearize="state")
    refs = [model.steady_state(0.65, 0.65), model.steady_state(0.3, 0.3), model.steady_state(0.9, 0.75)]
    x = np.array(PAPER_X0)
    for j in range(14):
        xr, ur = refs[j // 6]
        sol = ltv.step(x, xr, ur)
        if j < 13:
            x = model.step(x, sol.u)
    lm = ltv.linear_model
    loose = LMPC(model, P=ltv.terminal_weight, x_lin=lm.x_lin, u_lin=lm.u_lin, settings=OSQPSettings(eps_abs=1e-4, eps_rel=1e-4))
    ocp = CvxpyMPC(loose.problem)
    got = loose.step(x, xr, ur)
    info = loose.qp._backend._solver.info
    assert int(info.status_polish) == 1 and info.dual_res > 100 * POLISH_TOL * max(1.0, np.abs(loose.qp.data().q).max())
    assert got.qp_status == "solved (refined by daqp)"
    oracle = cvxpy_oracle(ocp, loose, x, xr, ur)
    assert oracle is not None
    assert np.abs(got.U - oracle.U).max() <= 1e-7
    bare = LMPC(
        model,
        P=ltv.terminal_weight,
        x_lin=lm.x_lin,
        u_lin=lm.u_lin,
        settings=OSQPSettings(eps_abs=1e-4, eps_rel=1e-4, refine=False),
    ).step(x, xr, ur)
    assert np.abs(bare.U - oracle.U).max() > 1e-2  # what OSQP alone returns


def test_the_polish_check_scales_with_the_data() -> None:
    """The check is relative to |q| for the dual residual (and |A||x| for the primal one).

    A QP whose bound is active against a large ``q``: exact, its dual residual large only in
    absolute terms, so it passes through the relative branch.  A QP whose ``Px`` is large next
    to a ``q`` of 1 (regulation with a hard bound): the polish is exact too, but its dual
    residual is large next to ``|q|``, so it is not taken as exact (a controller re-solves it
    by the exact path): the check errs on the side of the exact path.
    """
    n = 6
    large_q = OSQPBackend(
        sp.csc_matrix(np.diag(np.full(n, 1e6))), np.full(n, -3e9), sp.csc_matrix(np.eye(n)), np.full(n, -1e4), np.full(n, 1e3)
    )
    res = large_q.solve()
    info = large_q._solver.info
    assert int(info.status_polish) == 1 and info.dual_res > POLISH_TOL  # the relative branch ran
    assert res.exact
    np.testing.assert_allclose(res.x, 1e3, rtol=1e-12)
    rng = np.random.default_rng(2)
    M = rng.standard_normal((n, n))
    P = 1e8 * (M @ M.T + np.eye(n))
    large_p = OSQPBackend(sp.csc_matrix(np.triu(P)), np.ones(n), sp.csc_matrix(np.eye(n)), np.full(n, 100.0), np.full(n, 1e20))
    res = large_p.solve()
    info = large_p._solver.info
    assert int(info.status_polish) == 1 and info.dual_res > POLISH_TOL
    assert not res.exact
    np.testing.assert_allclose(res.x, 100.0, rtol=1e-10)  # exact all the same: the exact path costs a solve, not accuracy


def test_the_polish_checks_primal_scale_is_the_rows_not_the_bounds() -> None:
    """``_polish_exact`` on chosen residuals: a big-M bound does not widen the primal tolerance; |A| |x| does."""
    n = 4
    A = sp.csc_matrix(np.eye(n))
    backend = OSQPBackend(sp.csc_matrix(np.eye(n)), np.ones(n), A, np.full(n, -1e10), np.full(n, 1e10))
    x = np.full(n, 2.0)
    assert not backend._polish_exact(1e-6, 0.0, x)  # 1e-6 against max(1, |A| |x|) = 2, not against the 1e10 bound
    assert backend._polish_exact(1e-9, 0.0, x)
    big = OSQPBackend(sp.csc_matrix(np.eye(n)), np.ones(n), sp.csc_matrix(1e4 * np.eye(n)), np.full(n, -1e10), np.full(n, 1e10))
    assert big._polish_exact(1e-6, 0.0, np.full(n, 300.0))  # |A| |x| = 3e6: a residual of 1e-6 is 3e-13 relative
    assert not big._polish_exact(1e-6, 1e-6, np.full(n, 300.0))  # the dual against max(1, |q|) = 1


def test_an_inexact_polish_of_an_ill_conditioned_qp_takes_the_exact_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The CSTR of example 9 (T tracked alone, N = 20): OSQP's polishes, equilibrated at every update, keep 2e-3 dual residuals.

    Oracle: the same closed loop on the condensed QP solved by DAQP (``backend="daqp"``, no
    OSQP).  The QP is flat (plans whose objectives agree to 4e-8 differ by up to 7e-5 in the
    input), so the loops are compared to 1e-4 K.  Taking OSQP's polishes as exact, the loop
    departs by more than 0.05 K in the jacket temperature.
    """
    from pathlib import Path

    import convexmpc.qp.osqp_backend as osqp_backend

    example = Path(__file__).resolve().parents[1] / "examples" / "09_outputs_and_targets.py"
    source = example.read_text().split("ctrl = NLMPC")[0]
    namespace: dict[str, object] = {}
    exec(compile(source, str(example), "exec"), namespace)  # the reactor model only, not the example's loop
    reactor = namespace["reactor"]

    def loop(**options: object) -> tuple[np.ndarray, int]:
        ctrl = NLMPC(reactor, horizon=20, outputs=[[0.0, 1.0]], Q=[[1.0]], R=[[0.01]], **options)  # type: ignore[arg-type]
        x = np.array([0.877, 324.5])
        inputs, refined = [], 0
        for _ in range(40):
            sol = ctrl.step(x, [330.0])
            refined += "refined" in sol.qp_status
            inputs.append(sol.u[0])
            x = reactor.step(x, sol.u)  # type: ignore[attr-defined]
        return np.array(inputs), refined

    oracle, _ = loop(backend="daqp")
    rescaled = OSQPSettings(keep_equilibration=False)  # OSQP's equilibration of every update: its polishes are inexact here
    checked, refined = loop(settings=rescaled)
    assert refined > 0
    np.testing.assert_allclose(checked, oracle, atol=1e-4)
    default, _ = loop()  # the kept equilibration: exact polishes, the same loop
    np.testing.assert_allclose(default, oracle, atol=1e-4)
    monkeypatch.setattr(osqp_backend.OSQPBackend, "_polish_exact", lambda self, prim, dual, x: True)
    unchecked, _ = loop(settings=rescaled)
    assert np.abs(unchecked - oracle).max() > 5e-2


def test_a_flush_while_damped_sends_the_undamped_p_and_q_together() -> None:
    """Damped, then new references (only ``q`` changes), flush, undamp: the solver holds the undamped QP."""
    model = QuadrupleTank()
    ctrl = LMPC(model, 5)
    xr, ur = model.steady_state(0.5, 0.75)
    ctrl.step(np.array([0.6, 0.6, 0.6, 0.6]), xr, ur)
    qp = ctrl.qp
    qp.damp(50.0, np.linspace(0.0, 1.0, qp.layout.n))
    refs = qp.references
    x2, u2 = model.steady_state(0.7, 0.6)
    qp.set_references(replace(refs, y=np.tile(x2, (refs.y.shape[0], 1)), u=np.tile(u2, (refs.u.shape[0], 1))))
    qp.flush()
    qp.undamp()
    res = qp.solve()
    d = qp.data()
    exact = solve_exact(d.P, d.q, d.A, d.l, d.u)
    np.testing.assert_allclose(res.x, exact.x, atol=1e-7)


def test_the_exact_path_solves_the_damped_qp_in_the_solver() -> None:
    """A QP with the SQP's proximal term that OSQP does not finish: the exact path solves the damped QP, not the undamped data.

    Oracle: the damped QP ``1/2 z'(P + w I)z + (q - w z_bar)'z`` solved by CVXPY (Clarabel).
    """
    cp = pytest.importorskip("cvxpy")
    model = QuadrupleTank()
    ctrl = LMPC(model, 5, settings=OSQPSettings(max_iter=1, eps_abs=1e-7, eps_rel=1e-7))
    xr, ur = model.steady_state(0.5, 0.75)
    ctrl.step(np.array([0.6, 0.6, 0.6, 0.6]), xr, ur)
    qp = ctrl.qp
    d = qp.data()
    weight = 50.0
    z_bar = np.linspace(0.0, 1.0, d.q.size)
    qp.damp(weight, z_bar)
    res = qp.solve()
    assert res.refined
    P = d.P.toarray()
    P = P + np.triu(P, 1).T + weight * np.eye(P.shape[0])
    z = cp.Variable(d.q.size)
    finite_l, finite_u = d.l > -1e19, d.u < 1e19
    A = d.A.toarray()
    cons = [A[finite_l] @ z >= d.l[finite_l], A[finite_u] @ z <= d.u[finite_u]]
    cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(P)) + (d.q - weight * z_bar) @ z), cons).solve(
        solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12
    )
    np.testing.assert_allclose(res.x, z.value, atol=1e-7)
    undamped = solve_exact(d.P, d.q, d.A, d.l, d.u)
    assert np.abs(undamped.x - z.value).max() > 1e-3  # the undamped QP has another answer
    qp.undamp()
    again = qp.solve()
    assert again.refined
    np.testing.assert_allclose(again.x, undamped.x, atol=1e-9)  # the undamped QP once the term is removed
