"""Tests of the linear MPC fast path (LMPC on the sparse OSQP layout) against independent oracles.

Oracles used here, none of them the code under test:

- the CVXPY formulation (``convexmpc.control.cvxpy_formulation.CvxpyMPC``) solved by Clarabel with
  tight tolerances;
- a dense QP written in this file from the problem statement alone (its own variable
  ordering, ``z = (x_0, u_0, x_1, u_1, ..., x_N)``) and solved by the qpsolvers backends;
- ``control.dlyap`` for the terminal weight;
- explicit feasibility arguments for the infeasible cases;
- the documented behaviour (docstrings of ``SparseLayout``, ``SolveStatus``, ``Solution``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp

from convexmpc import LMPC, BoundsError, ConfigurationError, MPCProblem, SolverError, SolveStatus
from convexmpc.control.cvxpy_formulation import CvxpyMPC, CvxpySolution
from convexmpc.control.problem import SoftConstraints
from convexmpc.qp.sparse import SparseLayout
from convexmpc.sim.closed_loop import simulate
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, paper_schedule, schedule_from_levels
from plants import QuadrupleTank
from plants.quadruple_tank import TankParameters

PLAN_TOL = 1e-5  # fast path vs. oracle, on X and U
OBJ_RTOL = 1e-6
BOUND_TOL = 1e-6  # "at a bound"


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
Ref = tuple[np.ndarray, np.ndarray]


def random_refs(plant: QuadrupleTank, rng: np.random.Generator, n: int, lo: float, hi: float) -> list[Ref]:
    """Steady states of random (h1, h2) in [lo, hi]; those outside the bounds are skipped."""
    refs: list[Ref] = []
    for _ in range(10_000):
        h1, h2 = rng.uniform(lo, hi, 2)
        try:
            refs.append(plant.steady_state(float(h1), float(h2)))
        except BoundsError:
            continue
        if len(refs) == n:
            return refs
    raise AssertionError(f"could not draw {n} admissible references in [{lo}, {hi}]")


# Interior-point tolerances for the oracles.  Near-degenerate active sets (a bound active
# with a multiplier ~1e-7, flat cost along u because R = 0.01) leave ~1e-5 in the plan at
# gap tolerances of 1e-12; these give ~1e-8 (checked against the exact active-set KKT solution).
CLARABEL_ORACLE = {"tol_gap_abs": 1e-14, "tol_gap_rel": 1e-14, "tol_feas": 1e-14, "tol_ktratio": 1e-12, "max_iter": 500}


def cvxpy_oracle(ocp: CvxpyMPC, ctrl: LMPC, x, x_ref, u_ref) -> CvxpySolution | None:
    """CVXPY/Clarabel solution of the controller's problem, or None if Clarabel proves it infeasible."""
    lin = ctrl.linear_model
    try:
        sol = ocp.solve(x, x_ref, u_ref, lin.A, lin.B, lin.c, ctrl.terminal_weight, solver="CLARABEL", **CLARABEL_ORACLE)
    except SolverError:
        if ocp.cvx_problem.status in ("infeasible", "infeasible_inaccurate"):
            return None
        raise
    assert sol.status == "optimal", f"oracle status {sol.status}"
    return sol


def plan_error(X1, U1, X2, U2) -> float:
    return float(max(np.abs(np.asarray(X1) - X2).max(), np.abs(np.asarray(U1) - U2).max()))


def at_bound(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool((np.isclose(values, lo, rtol=0, atol=BOUND_TOL) | np.isclose(values, hi, rtol=0, atol=BOUND_TOL)).any())


@dataclass
class DenseQP:
    """``min 1/2 z'Hz + g'z + const  s.t.  Aeq z = beq, lb <= z <= ub`` in the interleaved ordering."""

    H: np.ndarray
    g: np.ndarray
    const: float
    Aeq: np.ndarray
    beq: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    x_index: np.ndarray  # (N+1, nx) positions of x_k in z
    u_index: np.ndarray  # (N, nu) positions of u_k in z

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return z[self.x_index], z[self.u_index]

    def objective(self, z: np.ndarray) -> float:
        return float(0.5 * z @ self.H @ z + self.g @ z + self.const)


def dense_mpc_qp(problem: MPCProblem, A, B, c, P_T, x0, x_ref, u_ref) -> DenseQP:
    """The tracking MPC written out from its statement (paper eqs. 2-8), independent of layout.py.

    cost  (x_N - r_N)' P (x_N - r_N) + sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + (u_k - v_k)' R (u_k - v_k)
    s.t.  x_0 = x_m,  x_{k+1} = A x_k + B u_k + c,  x_min <= x_k <= x_max (k >= 1),  u_min <= u_k <= u_max
    """
    nx, nu, N = problem.nx, problem.nu, problem.horizon
    Q, R = problem.Q, problem.R
    xr = np.broadcast_to(np.asarray(x_ref, dtype=float), (N + 1, nx))
    ur = np.broadcast_to(np.asarray(u_ref, dtype=float), (N, nu))
    stride = nx + nu
    n = N * stride + nx
    x_index = np.array([k * stride + np.arange(nx) for k in range(N + 1)])
    u_index = np.array([k * stride + nx + np.arange(nu) for k in range(N)])
    H = np.zeros((n, n))
    g = np.zeros(n)
    const = 0.0
    for k in range(N):
        xi, ui = x_index[k], u_index[k]
        H[np.ix_(xi, xi)] = 2.0 * Q
        g[xi] = -2.0 * Q @ xr[k]
        H[np.ix_(ui, ui)] = 2.0 * R
        g[ui] = -2.0 * R @ ur[k]
        const += xr[k] @ Q @ xr[k] + ur[k] @ R @ ur[k]
    xN = x_index[N]
    H[np.ix_(xN, xN)] = 2.0 * P_T
    g[xN] = -2.0 * P_T @ xr[N]
    const += xr[N] @ P_T @ xr[N]
    Aeq = np.zeros(((N + 1) * nx, n))
    beq = np.zeros((N + 1) * nx)
    Aeq[np.arange(nx), x_index[0]] = 1.0
    beq[:nx] = x0
    for k in range(N):
        rows = (k + 1) * nx + np.arange(nx)
        Aeq[np.ix_(rows, x_index[k])] = A
        Aeq[np.ix_(rows, u_index[k])] = B
        Aeq[rows, x_index[k + 1]] = -1.0
        beq[rows] = -np.asarray(c)
    lb = np.full(n, -np.inf)
    ub = np.full(n, np.inf)
    for k in range(1, N + 1):
        lb[x_index[k]] = problem.x_min
        ub[x_index[k]] = problem.x_max
    for k in range(N):
        lb[u_index[k]] = problem.u_min
        ub[u_index[k]] = problem.u_max
    return DenseQP(H, g, const, Aeq, beq, lb, ub, x_index, u_index)


QPSOLVER_OPTIONS = {
    "daqp": {},
    "proxqp": {"eps_abs": 1e-11, "eps_rel": 0.0},
    "clarabel": CLARABEL_ORACLE,
}
QP_SOLVERS = [s for s in QPSOLVER_OPTIONS if s in qpsolvers.available_solvers]


def solve_dense(qp: DenseQP, solver: str) -> np.ndarray:
    sparse = solver == "clarabel"  # Clarabel takes CSC; give it CSC so qpsolvers does not convert
    H = sp.csc_matrix(qp.H) if sparse else qp.H
    Aeq = sp.csc_matrix(qp.Aeq) if sparse else qp.Aeq
    z = qpsolvers.solve_qp(H, qp.g, A=Aeq, b=qp.beq, lb=qp.lb, ub=qp.ub, solver=solver, **QPSOLVER_OPTIONS[solver])
    assert z is not None, f"{solver} found no solution"
    return np.asarray(z)


PAPER = TankParameters()
TIGHT = TankParameters(h_max=(0.8, 0.8, 0.8, 0.8))  # state bounds that bind in normal operation


@pytest.fixture(scope="module")
def plant() -> QuadrupleTank:
    return QuadrupleTank()


# ---------------------------------------------------------------------------------------
# 1. fast path == CVXPY formulation
# ---------------------------------------------------------------------------------------
SCENARIOS = {
    # name: (params, level range for states and references, extra states outside the bounds)
    "paper_bounds": (
        PAPER,
        (0.2, 1.3),
        [
            [0.19, 0.6, 0.6, 0.6],  # below h_min, can re-enter in one step
            [0.6, 0.195, 0.6, 0.6],
            [0.6, 0.6, 1.305, 1.31],  # above the 1.30 m of tanks 3, 4
            [1.37, 1.37, 0.5, 0.5],  # above the 1.36 m of tanks 1, 2
            [0.2, 0.2, 1.3, 1.3],  # on the bounds
            [0.1, 0.6, 0.6, 0.6],  # infeasible: tank 1 cannot rise 0.1 m in 5 s
            [0.6, 0.6, 1.35, 1.35],  # infeasible: tanks 3, 4 cannot drain 5 cm in 5 s
        ],
    ),
    "tight_bounds": (
        TIGHT,
        (0.2, 0.8),
        [
            [0.19, 0.6, 0.6, 0.6],
            [0.81, 0.81, 0.3, 0.3],
            [0.2, 0.2, 0.8, 0.8],
            [0.1, 0.1, 0.6, 0.6],  # infeasible
        ],
    ),
}


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
@pytest.mark.parametrize("bounds", ["hard", "soft"])
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_fast_path_matches_cvxpy(scenario: str, bounds: str, backend: str) -> None:
    """The OSQP layout and the condensed DAQP form equal the CVXPY formulation of the same problem, hard or soft bounds.

    With soft bounds the states the hard problem cannot handle (infeasible) get a solution
    with positive slack, equal to CVXPY's; wherever the hard problem is feasible the soft
    one has the hard one's solution (the penalty is exact).
    """
    params, (lo, hi), outside = SCENARIOS[scenario]
    model = QuadrupleTank(params=params)
    rng = np.random.default_rng(20240611)
    soft = SoftConstraints() if bounds == "soft" else None
    ctrl = LMPC(model, soft=soft, backend=backend)  # one controller, warm started across the cases, as in use
    ocp = CvxpyMPC(ctrl.problem)
    ocp_hard = CvxpyMPC(replace(ctrl.problem, soft=None)) if soft is not None else ocp
    N = ctrl.horizon
    refs = random_refs(model, rng, 5, lo, hi)
    # preview references: a ramp between two steady states
    ramp = np.linspace(0.0, 1.0, N + 1)[:, None]
    refs.append((refs[0][0] + ramp * (refs[1][0] - refs[0][0]), np.tile(refs[1][1], (N, 1))))
    states = [*rng.uniform(lo, hi, (12, 4)), *np.array(outside)]

    mismatches: list[str] = []
    n_cmp = n_outside = n_infeasible = n_u_active = n_x_active = ref_u_active = ref_x_active = 0
    n_softened = n_exact = 0
    for x in states:
        outside_box = bool((x < model.x_min).any() or (x > model.x_max).any())
        for x_ref, u_ref in refs:
            sol = ctrl.step(x, x_ref, u_ref)
            ref = cvxpy_oracle(ocp, ctrl, x, x_ref, u_ref)
            hard = ref if soft is None else cvxpy_oracle(ocp_hard, ctrl, x, x_ref, u_ref)
            preview = "preview " if np.ndim(x_ref) == 2 else ""
            where = f"x={x.tolist()}, {preview}(h1, h2)_ref={np.atleast_2d(x_ref)[0, :2].tolist()}"
            if hard is None:
                n_infeasible += 1
            if ref is None:
                if sol.status is not SolveStatus.FALLBACK:
                    mismatches.append(f"{where}: CVXPY infeasible, fast path status {sol.status}")
                continue
            n_cmp += 1
            n_outside += outside_box
            err = plan_error(sol.X, sol.U, ref.X, ref.U)
            rel = abs(sol.objective - ref.objective) / max(abs(ref.objective), 1e-12)
            if err > PLAN_TOL or rel > OBJ_RTOL:
                mismatches.append(
                    f"{where}: status {sol.status} ({sol.qp_status}, {sol.iterations} it), "
                    f"max|plan diff|={err:.2e}, objective {sol.objective:.10g} vs {ref.objective:.10g}, "
                    f"u={sol.u.tolist()} vs {ref.U[0].tolist()}"
                )
            if soft is not None:
                assert ref.S is not None
                if abs(sol.max_slack - ref.S.max()) > PLAN_TOL:
                    mismatches.append(f"{where}: max slack {sol.max_slack:.3e} vs CVXPY {ref.S.max():.3e}")
                if hard is None:
                    n_softened += sol.max_slack > 1e-4
                else:  # exact penalty: the hard problem's solution, no slack
                    n_exact += 1
                    if plan_error(sol.X, sol.U, hard.X, hard.U) > PLAN_TOL or sol.max_slack > PLAN_TOL:
                        mismatches.append(f"{where}: soft plan differs from the feasible hard plan (slack {sol.max_slack:.2e})")
            # coverage of the case set, on the oracle's plan and on the fast path's
            ref_u_active += at_bound(ref.U, model.u_min, model.u_max)
            ref_x_active += at_bound(ref.X[1:], model.x_min, model.x_max)
            n_u_active += at_bound(sol.U, model.u_min, model.u_max)
            n_x_active += at_bound(sol.X[1:], model.x_min, model.x_max)
    summary = (
        f"{n_cmp} compared, {n_outside} from outside the bounds, {n_infeasible} infeasible with hard bounds, "
        f"{n_softened} softened, {n_exact} soft = hard"
    )
    assert n_cmp >= 50, summary
    assert n_outside >= 5, summary
    assert n_infeasible >= 5, summary
    if soft is not None:
        assert n_cmp == len(states) * len(refs), summary  # the soft QP always has a solution
        assert n_softened == n_infeasible, summary
        assert n_exact >= 50, summary
    assert ref_u_active >= 5, f"input bounds active in only {ref_u_active} oracle plans"
    assert ref_x_active >= 3, f"state bounds active in only {ref_x_active} oracle plans"
    assert not mismatches, f"{scenario}: {len(mismatches)} mismatches ({summary}):\n" + "\n".join(mismatches)
    assert n_u_active >= 5, f"input bounds active in only {n_u_active} cases"
    assert n_x_active >= 3, f"state bounds active in only {n_x_active} cases"


# ---------------------------------------------------------------------------------------
# 2. second oracle: a dense QP written here, solved through qpsolvers
# ---------------------------------------------------------------------------------------
@pytest.mark.skipif(not QP_SOLVERS, reason="none of daqp, proxqp, clarabel available in qpsolvers")
@pytest.mark.parametrize("params", [PAPER, TIGHT], ids=["paper_bounds", "tight_bounds"])
def test_fast_path_matches_qpsolvers(params: TankParameters) -> None:
    model = QuadrupleTank(params=params)
    hi = float(min(params.h_max)) - 0.05
    rng = np.random.default_rng(7)
    ctrl = LMPC(model, soft=None)  # the hand-written QP has hard state bounds
    lin = ctrl.linear_model
    refs = random_refs(model, rng, 4, 0.2, hi)
    states = [*rng.uniform(0.2, hi, (6, 4)), np.array([0.19, 0.6, 0.6, 0.6])]
    mismatches = []
    n_x_active = 0
    for x in states:
        for x_ref, u_ref in refs:
            sol = ctrl.step(x, x_ref, u_ref)
            qp = dense_mpc_qp(ctrl.problem, lin.A, lin.B, lin.c, ctrl.terminal_weight, x, x_ref, u_ref)
            zs = {solver: solve_dense(qp, solver) for solver in QP_SOLVERS}
            # the oracles agree with each other far below the tolerance of the comparison
            spread = max(np.abs(z - zs[QP_SOLVERS[0]]).max() for z in zs.values())
            assert spread < 1e-7, f"oracles disagree by {spread:.1e} at x={x.tolist()}"
            for solver, z in zs.items():
                X, U = qp.unpack(z)
                err = plan_error(sol.X, sol.U, X, U)
                if err > PLAN_TOL:
                    mismatches.append(
                        f"{solver}: x={x.tolist()}, (h1, h2)_ref={x_ref[:2].tolist()}: "
                        f"status {sol.status} ({sol.qp_status}, {sol.iterations} it), max|plan diff|={err:.2e}"
                    )
                elif solver == "daqp":  # the active-set solution: exact objective
                    assert sol.objective == pytest.approx(qp.objective(z), rel=OBJ_RTOL)
            n_x_active += at_bound(qp.unpack(zs[QP_SOLVERS[0]])[0][1:], model.x_min, model.x_max)
    if params is TIGHT:
        assert n_x_active > 0, "no case with a state bound active in the oracle plan"
    assert not mismatches, "\n".join(mismatches)


def test_layout_qp_data_is_the_written_out_qp(plant: QuadrupleTank) -> None:
    """The numbers handed to OSQP (P, q, A, l, u after a step) are the QP of the problem statement.

    There is no public accessor for the QP data, so this test reads the controller's
    private arrays; it compares them, after the variable permutation, with the dense QP
    written above.
    """
    ctrl = LMPC(plant, soft=None)  # the written-out QP has hard state bounds
    lin = ctrl.linear_model
    N, nx, nu = ctrl.horizon, plant.nx, plant.nu
    x = np.array([0.45, 0.9, 0.3, 1.1])
    x_ref, u_ref = plant.steady_state(0.5, 0.75)
    ctrl.step(x, x_ref, u_ref)
    qp = dense_mpc_qp(ctrl.problem, lin.A, lin.B, lin.c, ctrl.terminal_weight, x, x_ref, u_ref)
    lay = ctrl.qp.layout
    data = ctrl.qp.data()
    # order[i] = position in the layout's z of my variable i
    order = np.empty(qp.g.size, dtype=int)
    for k in range(N + 1):
        order[qp.x_index[k]] = k * nx + np.arange(nx)
    for k in range(N):
        order[qp.u_index[k]] = (N + 1) * nx + k * nu + np.arange(nu)
    P = data.P.toarray()
    assert np.all(np.tril(P, -1) == 0), "P must be upper triangular for OSQP"
    P_full = P + P.T - np.diag(np.diag(P))
    np.testing.assert_allclose(2.0 * P_full[np.ix_(order, order)], qp.H, rtol=0, atol=1e-12)
    np.testing.assert_allclose(2.0 * data.q[order], qp.g, rtol=1e-12, atol=1e-12)
    A = data.A.toarray()
    n_eq = (N + 1) * nx
    lo, hi = data.l, data.u
    np.testing.assert_array_equal(A[:n_eq][:, order], qp.Aeq)
    np.testing.assert_allclose(lo[:n_eq], qp.beq, rtol=0, atol=1e-15)
    np.testing.assert_allclose(hi[:n_eq], qp.beq, rtol=0, atol=1e-15)
    # remaining rows: one box row per layout variable
    np.testing.assert_array_equal(A[n_eq:], np.eye(lay.n))
    np.testing.assert_array_equal(lo[n_eq:][order], qp.lb)
    np.testing.assert_array_equal(hi[n_eq:][order], qp.ub)


# ---------------------------------------------------------------------------------------
# 3. update path == rebuild from scratch
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("warm_start", ["shift", "previous"])
def test_updated_controller_equals_fresh_controller(plant: QuadrupleTank, warm_start: str) -> None:
    rng = np.random.default_rng(3)
    refs = random_refs(plant, rng, 12, 0.2, 1.3)
    N = 5
    ctrl = LMPC(plant, horizon=N, warm_start=warm_start)
    x_buf, u_buf = refs[0][0].copy(), refs[0][1].copy()  # one array mutated in place between steps
    sequence = []
    for i in range(20):
        x = rng.uniform(0.2, 1.3, 4)
        if i in (4, 5, 6):  # same reference on consecutive steps (q is not rewritten)
            x_ref, u_ref = refs[4]
        elif i in (9, 10, 11):  # same array objects with new contents
            x_buf[:], u_buf[:] = refs[i]
            x_ref, u_ref = x_buf, u_buf
        elif i in (14, 15):  # preview trajectories
            a, b = refs[i % len(refs)], refs[(i + 1) % len(refs)]
            w = np.linspace(0, 1, N + 1)[:, None]
            x_ref, u_ref = a[0] + w * (b[0] - a[0]), np.tile(b[1], (N, 1))
        else:
            x_ref, u_ref = refs[i % len(refs)]
        sequence.append((x, np.array(x_ref), np.array(u_ref)))
        sol = ctrl.step(x, x_ref, u_ref)
        fresh = LMPC(plant, horizon=N).step(x, np.array(x_ref), np.array(u_ref))
        err = plan_error(sol.X, sol.U, fresh.X, fresh.U)
        assert sol.status is SolveStatus.SOLVED and fresh.status is SolveStatus.SOLVED, (i, sol.status, fresh.status)
        assert err < 1e-6, f"step {i}: x={x.tolist()}, h_ref={np.atleast_2d(x_ref)[0, :2].tolist()}: diff {err:.2e}"
        assert sol.objective == pytest.approx(fresh.objective, rel=1e-9)


# ---------------------------------------------------------------------------------------
# 4. warm start
# ---------------------------------------------------------------------------------------
def test_shift_warm_start_saves_iterations(plant: QuadrupleTank) -> None:
    schedule = schedule_from_levels(plant, [(250.0, 0.65, 0.65), (500.0, 0.5, 0.75)])  # 100 steps, one set-point change
    runs = {ws: simulate(plant, LMPC(plant, warm_start=ws), schedule, PAPER_X0) for ws in ("shift", "previous", "none")}
    total = {ws: int(tr.iterations.sum()) for ws, tr in runs.items()}
    for ws, tr in runs.items():
        assert len(tr.status) == 100
        assert tr.fallbacks == 0, ws
        assert all(s is SolveStatus.SOLVED for s in tr.status), ws
    assert total["shift"] < total["none"], f"total OSQP iterations: shift {total['shift']}, none {total['none']}"
    # warm starting changes the path to the solution, not the solution
    for ws in ("previous", "none"):
        np.testing.assert_allclose(runs[ws].u, runs["shift"].u, rtol=0, atol=1e-6, err_msg=ws)
        np.testing.assert_allclose(runs[ws].x, runs["shift"].x, rtol=0, atol=1e-6, err_msg=ws)


def test_invalid_warm_start_rejected(plant: QuadrupleTank) -> None:
    with pytest.raises(ConfigurationError, match="warm_start"):
        LMPC(plant, warm_start="shifted")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------
# 5. layout index maps
# ---------------------------------------------------------------------------------------
def _small_problem(nx: int = 3, nu: int = 2, N: int = 4) -> MPCProblem:
    rng = np.random.default_rng(11)
    Lq = rng.normal(size=(nx, nx))
    Lr = rng.normal(size=(nu, nu))
    return MPCProblem(
        nx=nx,
        nu=nu,
        horizon=N,
        Q=Lq @ Lq.T,
        R=Lr @ Lr.T + np.eye(nu),
        x_min=-np.arange(1.0, nx + 1),
        x_max=np.arange(1.0, nx + 1),
        u_min=-10.0 * np.arange(1.0, nu + 1),
        u_max=10.0 * np.arange(1.0, nu + 1),
    )


def _expected_A(nx: int, nu: int, N: int, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Constraint matrix from the row table in the layout docstring, z = (x_0..x_N, u_0..u_{N-1})."""
    n = (N + 1) * nx + N * nu
    M = np.zeros((nx + N * nx + n, n))
    M[:nx, :nx] = np.eye(nx)
    for k in range(N):
        r = nx + k * nx
        M[r : r + nx, k * nx : (k + 1) * nx] = A[k]
        M[r : r + nx, (N + 1) * nx + k * nu : (N + 1) * nx + (k + 1) * nu] = B[k]
        M[r : r + nx, (k + 1) * nx : (k + 2) * nx] = -np.eye(nx)
    M[nx + N * nx :, :] = np.eye(n)
    return M


@pytest.mark.parametrize("N", [1, 4])
def test_layout_write_dynamics_places_blocks(N: int) -> None:
    pr = _small_problem(N=N)
    nx, nu = pr.nx, pr.nu
    lay = SparseLayout.build(pr)
    rng = np.random.default_rng(N)
    A = rng.uniform(1.0, 2.0, (N, nx, nx))  # no zeros, so a misplaced entry cannot hide
    B = rng.uniform(3.0, 4.0, (N, nx, nu))
    Ax = lay.A_pattern.data.copy()
    lay.write_dynamics(Ax, A, B)
    dense = sp.csc_matrix((Ax, lay.A_pattern.indices, lay.A_pattern.indptr), shape=lay.A_pattern.shape).toarray()
    np.testing.assert_array_equal(dense, _expected_A(nx, nu, N, A, B))
    # one (A, B) for every stage
    Ax1 = lay.A_pattern.data.copy()
    lay.write_dynamics(Ax1, A[0], B[0])
    dense1 = sp.csc_matrix((Ax1, lay.A_pattern.indices, lay.A_pattern.indptr), shape=lay.A_pattern.shape).toarray()
    np.testing.assert_array_equal(dense1, _expected_A(nx, nu, N, np.repeat(A[:1], N, 0), np.repeat(B[:1], N, 0)))
    # every A_k, B_k entry is stored, so the pattern never changes when an entry becomes 0
    assert lay.A_pattern.nnz == nx + N * nx * nx + N * nx * nu + N * nx + lay.n


@pytest.mark.parametrize("N", [1, 2, 5])
def test_layout_shift_permutations(N: int) -> None:
    pr = _small_problem(N=N)
    nx, nu = pr.nx, pr.nu
    lay = SparseLayout.build(pr)
    # tag every entry with (kind, stage, component)
    z_x = np.array([[1000 + 10 * k + i for i in range(nx)] for k in range(N + 1)])
    z_u = np.array([[2000 + 10 * k + j for j in range(nu)] for k in range(N)])
    z = np.concatenate([z_x.ravel(), z_u.ravel()])
    shifted = z[lay.shift_z]
    next_x = [min(k + 1, N) for k in range(N + 1)]  # x_1, ..., x_N, x_N
    next_u = [min(k + 1, N - 1) for k in range(N)]  # u_1, ..., u_{N-1}, u_{N-1}
    expected = np.concatenate([z_x[next_x].ravel(), z_u[next_u].ravel()])
    np.testing.assert_array_equal(shifted, expected)
    # duals: x_0 rows kept, dynamics rows shifted like the inputs, box rows like z
    y_init = 3000 + np.arange(nx)
    y_dyn = np.array([[4000 + 10 * k + i for i in range(nx)] for k in range(N)])
    y = np.concatenate([y_init, y_dyn.ravel(), 5_000_000 + z])
    expected_y = np.concatenate([y_init, y_dyn[next_u].ravel(), 5_000_000 + expected])
    np.testing.assert_array_equal(y[lay.shift_y], expected_y)


def test_layout_cost_and_bounds_vectors() -> None:
    pr = _small_problem()
    nx, nu, N = pr.nx, pr.nu, pr.horizon
    lay = SparseLayout.build(pr)
    rng = np.random.default_rng(5)
    L = rng.normal(size=(nx, nx))
    P_T = L @ L.T
    P = sp.csc_matrix((lay.cost_data(P_T), lay.P_pattern.indices, lay.P_pattern.indptr), shape=lay.P_pattern.shape).toarray()
    blocks = [pr.Q] * N + [P_T] + [pr.R] * N
    full = np.zeros((lay.n, lay.n))
    o = 0
    for blk in blocks:
        full[o : o + blk.shape[0], o : o + blk.shape[0]] = blk
        o += blk.shape[0]
    np.testing.assert_allclose(P, np.triu(full), rtol=0, atol=1e-15)
    x_ref = rng.normal(size=(N + 1, nx))
    u_ref = rng.normal(size=(N, nu))
    q = np.full(lay.n, np.nan)
    lay.linear_cost(q, x_ref, u_ref, P_T)
    weights = [pr.Q] * N + [P_T]
    expected_q = np.concatenate([-(weights[k] @ x_ref[k]) for k in range(N + 1)] + [-(pr.R @ u_ref[k]) for k in range(N)])
    np.testing.assert_allclose(q, expected_q, rtol=1e-14, atol=1e-14)
    x0 = rng.normal(size=nx)
    c = rng.normal(size=(N, nx))
    lo, hi = lay.bounds(x0, c)
    n_eq = nx + N * nx
    np.testing.assert_array_equal(lo[:n_eq], np.concatenate([x0, -c.ravel()]))
    np.testing.assert_array_equal(hi[:n_eq], lo[:n_eq])
    box_lo = np.concatenate([np.full(nx, -np.inf), np.tile(pr.x_min, N), np.tile(pr.u_min, N)])
    box_hi = np.concatenate([np.full(nx, np.inf), np.tile(pr.x_max, N), np.tile(pr.u_max, N)])
    np.testing.assert_array_equal(lo[n_eq:], box_lo)
    np.testing.assert_array_equal(hi[n_eq:], box_hi)


# ---------------------------------------------------------------------------------------
# 6. closed loop on the Torricelli plant, paper schedule
# ---------------------------------------------------------------------------------------
def test_closed_loop_paper_schedule(plant: QuadrupleTank, record_property) -> None:
    schedule = paper_schedule(plant)
    traj = simulate(plant, LMPC(plant), schedule, PAPER_X0)
    err = steady_state_error(traj, schedule)
    offsets = [round(float(v), 4) for v in err.per_segment_mm]
    record_property("lmpc_torricelli_segment_offsets_mm", offsets)
    print(f"LMPC on the Torricelli plant: per-segment steady-state error {offsets} mm, sse {err.sse_mm:.4f} mm")
    assert traj.fallbacks == 0
    assert all(s is SolveStatus.SOLVED for s in traj.status)
    assert (traj.u >= plant.u_min).all() and (traj.u <= plant.u_max).all()
    # own computation of the metric: mean |x - x_ref| over (t_end - 600 s, t_end]
    for i, seg in enumerate(schedule.segments):
        k_end = round(seg.t_end / plant.dt)
        window = traj.x[k_end - round(600.0 / plant.dt) + 1 : k_end + 1]
        own = np.abs(window - seg.x_ref).mean() * 1e3
        assert own == pytest.approx(err.per_segment_mm[i], rel=1e-9)
        assert own < 10.0, f"segment {i} (h_ref {seg.x_ref[:2].tolist()}): offset {own:.3f} mm"
        drift = np.abs(traj.x[k_end] - traj.x[k_end - round(100.0 / plant.dt)]).max()
        assert drift < 1e-4, f"segment {i}: levels still moving by {drift:.2e} m over the last 100 s"
    # first set-point (0.65, 0.65) is next to the linearisation point h0 = (0.65, 0.66, 0.65, 0.66)
    assert err.per_segment_mm[0] < 0.5


# ---------------------------------------------------------------------------------------
# 7. terminal weight
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("Q", [None, np.diag([1.0, 2.0, 3.0, 4.0])], ids=["paper_Q", "diag_Q"])
def test_terminal_weight_is_dlyap(plant: QuadrupleTank, Q) -> None:
    control = pytest.importorskip("control")
    ctrl = LMPC(plant, Q=Q)
    A = ctrl.linear_model.A
    Qm = np.eye(4) if Q is None else Q
    P = ctrl.terminal_weight
    np.testing.assert_allclose(P, control.dlyap(A.T, Qm), rtol=0, atol=1e-10)
    np.testing.assert_allclose(P - A.T @ P @ A, Qm, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0


# ---------------------------------------------------------------------------------------
# 8. fallback on an infeasible QP
# ---------------------------------------------------------------------------------------
class NarrowTank:
    """A user model (protocol only): the Torricelli tank with levels restricted to [0.4, 0.8] m."""

    def __init__(self) -> None:
        self._tank = QuadrupleTank()
        self.nx, self.nu, self.dt = 4, 2, self._tank.dt
        self.x_min = np.full(4, 0.4)
        self.x_max = np.full(4, 0.8)
        self.u_min = self._tank.u_min.copy()
        self.u_max = self._tank.u_max.copy()
        self.nominal_state = np.array([0.65, 0.66, 0.65, 0.66])

    def step(self, x, u):
        return self._tank.step(x, u)

    def jacobians(self, x, u):
        return self._tank.jacobians(x, u)


def _cannot_enter_bounds(ctrl: LMPC, x: np.ndarray) -> bool:
    """True if no admissible u_0 puts x_1 = A x + B u_0 + c inside the state bounds (so the QP is infeasible)."""
    lin, pr = ctrl.linear_model, ctrl.problem
    base = lin.A @ x + lin.c
    lo = base + np.minimum(lin.B * pr.u_min, lin.B * pr.u_max).sum(axis=1)
    hi = base + np.maximum(lin.B * pr.u_min, lin.B * pr.u_max).sum(axis=1)
    return bool(((lo > pr.x_max) | (hi < pr.x_min)).any())


def test_infeasible_qp_falls_back_and_recovers() -> None:
    model = NarrowTank()
    ctrl = LMPC(model, soft=None)  # hard state bounds: the QP from x_bad is infeasible
    x_ref, u_ref = QuadrupleTank().steady_state(0.6, 0.6)  # levels (0.6, 0.6, 0.601, 0.613): inside [0.4, 0.8]
    x_bad = np.array([1.2, 1.2, 1.2, 1.2])
    x_good = np.array([0.6, 0.6, 0.6, 0.6])
    assert _cannot_enter_bounds(ctrl, x_bad)
    assert not _cannot_enter_bounds(ctrl, x_good)

    def check_fallback(sol, expected_u):
        assert sol.status is SolveStatus.FALLBACK
        assert not sol.success
        assert "infeasible" in sol.qp_status
        assert np.isfinite(sol.u).all() and np.isfinite(sol.X).all() and np.isfinite(sol.objective)
        assert (sol.u >= model.u_min).all() and (sol.u <= model.u_max).all()
        assert sol.u.shape == (2,) and sol.X.shape == (6, 4) and sol.U.shape == (5, 2)
        np.testing.assert_array_equal(sol.X[0], x_bad)
        np.testing.assert_allclose(sol.u, expected_u, rtol=0, atol=1e-12)

    # no previous plan: the (clipped) reference input
    check_fallback(ctrl.step(x_bad, x_ref, u_ref), np.clip(u_ref, model.u_min, model.u_max))
    good = ctrl.step(x_good, x_ref, u_ref)
    assert good.status is SolveStatus.SOLVED
    # with a previous plan: its next input
    check_fallback(ctrl.step(x_bad, x_ref, u_ref), good.U[1])
    # the next feasible step solves again, and as if the failure had not happened
    x_next = model.step(x_good, good.u)
    again = ctrl.step(x_next, x_ref, u_ref)
    assert again.status is SolveStatus.SOLVED
    fresh = LMPC(model, soft=None).step(x_next, x_ref, u_ref)
    assert plan_error(again.X, again.U, fresh.X, fresh.U) < 1e-6


def test_soft_bounds_solve_where_hard_bounds_are_infeasible() -> None:
    """From a state the hard QP cannot handle, soft bounds give a real plan that heads back inside."""
    model = NarrowTank()
    hard = LMPC(model, soft=None)
    ctrl = LMPC(model)  # soft state bounds by default
    x_ref, u_ref = QuadrupleTank().steady_state(0.6, 0.6)
    x_bad = np.array([1.2, 1.2, 1.2, 1.2])
    assert _cannot_enter_bounds(ctrl, x_bad)
    assert hard.step(x_bad, x_ref, u_ref).status is SolveStatus.FALLBACK
    sol = ctrl.step(x_bad, x_ref, u_ref)
    assert sol.status is SolveStatus.SOLVED and sol.success
    assert (sol.U >= model.u_min - 1e-12).all() and (sol.U <= model.u_max + 1e-12).all()
    viol = ctrl.problem.violation(sol.X)
    assert sol.max_slack == pytest.approx(viol.max(), abs=1e-6) and sol.max_slack > 0.3
    # the least violation: every level falls as fast as it can, so both pumps are off
    np.testing.assert_allclose(sol.U, 0.0, atol=1e-6)
    assert (np.diff(viol.max(axis=1)) < 0).all()  # the violation shrinks along the plan
    # back inside the bounds, the solution is the hard one (exact penalty)
    x_good = np.array([0.6, 0.6, 0.6, 0.6])
    a, b = ctrl.step(x_good, x_ref, u_ref), hard.step(x_good, x_ref, u_ref)
    assert a.max_slack < 1e-8 and plan_error(a.X, a.U, b.X, b.U) < 1e-6


# ---------------------------------------------------------------------------------------
# 9. Solution contract
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("N", [1, 5, 12])
def test_solution_contract(plant: QuadrupleTank, N: int) -> None:
    x_ref, u_ref = plant.steady_state(0.5, 0.75)
    ctrl = LMPC(plant, horizon=N)
    ocp = CvxpyMPC(ctrl.problem)
    x = np.array([0.6, 0.6, 0.6, 0.6])
    for _ in range(3):  # a few closed-loop steps (warm start from the shifted plan)
        sol = ctrl.step(x, x_ref, u_ref)
        assert sol.status is SolveStatus.SOLVED and sol.success and sol.sqp_iterations == 1
        assert sol.u.shape == (2,) and sol.X.shape == (N + 1, 4) and sol.U.shape == (N, 2)
        np.testing.assert_array_equal(sol.X[0], x)
        np.testing.assert_array_equal(sol.U[0], sol.u)
        assert sol.iterations > 0 and sol.solve_time > 0
        assert (sol.U >= plant.u_min).all() and (sol.U <= plant.u_max).all()
        ref = cvxpy_oracle(ocp, ctrl, x, x_ref, u_ref)
        assert ref is not None
        assert plan_error(sol.X, sol.U, ref.X, ref.U) < PLAN_TOL
        # the same references as preview trajectories give the same plan
        preview = LMPC(plant, horizon=N).step(x, np.tile(x_ref, (N + 1, 1)), np.tile(u_ref, (N, 1)))
        constant = LMPC(plant, horizon=N).step(x, x_ref, u_ref)
        np.testing.assert_allclose(preview.X, constant.X, rtol=0, atol=1e-12)
        np.testing.assert_allclose(preview.U, constant.U, rtol=0, atol=1e-12)
        assert preview.objective == pytest.approx(constant.objective, rel=1e-12)
        x = plant.step(x, sol.u)


def test_reference_shapes_checked(plant: QuadrupleTank) -> None:
    ctrl = LMPC(plant, horizon=5)
    x_ref, u_ref = plant.steady_state(0.5, 0.75)
    with pytest.raises(ValueError, match="x_ref"):
        ctrl.step(np.full(4, 0.6), np.tile(x_ref, (5, 1)), u_ref)  # N rows instead of N+1
    with pytest.raises(ValueError, match="u_ref"):
        ctrl.step(np.full(4, 0.6), x_ref, np.tile(u_ref, (6, 1)))  # N+1 rows instead of N
