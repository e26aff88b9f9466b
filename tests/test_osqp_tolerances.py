"""OSQP's default tolerances and refinement steps (``OSQPSettings`` fields left at None), and when a polished solution is exact.

Oracles: the CVXPY formulation solved by Clarabel at tight tolerances, and the same
controller with the tolerances given explicitly.
"""

from __future__ import annotations

import numpy as np
import pytest
from plants_for_tests import LinearSystem
from test_lmpc import cvxpy_oracle

from convexmpc import LMPC
from convexmpc.control.cvxpy_formulation import CvxpyMPC
from convexmpc.errors import ConfigurationError
from convexmpc.qp.osqp_backend import (
    LARGE_QP_REFINE_ITER,
    LARGE_QP_VARIABLES,
    MAX_ITER,
    POLISHED_EPS,
    SMALL_QP_REFINE_ITER,
    UNPOLISHED_EPS,
    OSQPSettings,
)
from plants import QuadrupleTank


def _random_stable(nx: int, seed: int) -> tuple[LinearSystem, np.ndarray]:
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((nx, nx))
    A = 0.97 * M / np.abs(np.linalg.eigvals(M)).max()
    B = rng.standard_normal((nx, nx // 2)) / np.sqrt(nx)
    return LinearSystem(A, B), rng.uniform(-4.0, 4.0, nx)


def test_the_default_tolerances_follow_polishing() -> None:
    for n in (10, LARGE_QP_VARIABLES, LARGE_QP_VARIABLES + 1):
        polished = OSQPSettings().for_size(n)
        assert (polished.eps_abs, polished.eps_rel) == (POLISHED_EPS, POLISHED_EPS) == (1e-4, 1e-4)
        plain = OSQPSettings(polishing=False).for_size(n)  # no polishing: ADMM's answer is the plan
        assert (plain.eps_abs, plain.eps_rel) == (UNPOLISHED_EPS, UNPOLISHED_EPS) == (1e-6, 1e-6)
        bare = OSQPSettings(refine=False).for_size(n)  # no exact path behind a polish on a wrong active set
        assert (bare.eps_abs, bare.eps_rel) == (UNPOLISHED_EPS, UNPOLISHED_EPS)
    given = OSQPSettings(eps_abs=1e-7).for_size(10)  # a given value holds at every size
    assert (given.eps_abs, given.eps_rel) == (1e-7, POLISHED_EPS)
    assert OSQPSettings().to_osqp()["eps_abs"] == POLISHED_EPS
    assert OSQPSettings(polishing=False).to_osqp(5000)["eps_rel"] == UNPOLISHED_EPS


def test_osqp_alone_keeps_the_tolerances_of_the_exact_path() -> None:
    """``alone``: what a bare-OSQP comparison runs: our tolerances, no exact path, ADMM's full limit."""
    for n in (54, LARGE_QP_VARIABLES + 1):
        bare = OSQPSettings().alone(n)
        assert (bare.eps_abs, bare.eps_rel, bare.refine, bare.max_iter) == (POLISHED_EPS, POLISHED_EPS, False, MAX_ITER)
        assert bare.polish_refine_iter == OSQPSettings().for_size(n).polish_refine_iter
    assert OSQPSettings(polishing=False).alone(54).eps_abs == UNPOLISHED_EPS
    assert OSQPSettings(eps_rel=1e-5, max_iter=300).alone(54).eps_rel == 1e-5
    assert OSQPSettings(max_iter=300).alone(54).max_iter == 300


def test_the_default_refinement_steps_follow_the_size() -> None:
    small, large = OSQPSettings().for_size(LARGE_QP_VARIABLES), OSQPSettings().for_size(LARGE_QP_VARIABLES + 1)
    assert (small.polish_refine_iter, large.polish_refine_iter) == (SMALL_QP_REFINE_ITER, LARGE_QP_REFINE_ITER) == (10, 3)
    assert OSQPSettings(polish_refine_iter=10).for_size(10**6).polish_refine_iter == 10  # a given value holds
    assert OSQPSettings(polish_refine_iter=0).to_osqp(10)["polish_refine_iter"] == 0
    assert OSQPSettings().to_osqp(5000)["polish_refine_iter"] == LARGE_QP_REFINE_ITER


@pytest.mark.parametrize("value", [True, 2.5, -1, "3"])
def test_a_bad_refinement_count_is_refused(value: object) -> None:
    with pytest.raises(ConfigurationError, match="polish_refine_iter"):
        OSQPSettings(polish_refine_iter=value)  # type: ignore[arg-type]


def test_numpy_integers_are_taken_as_counts() -> None:
    """A count from numpy (an array's size, a loop over ``np.arange``) is accepted and stored as an ``int``."""
    from convexmpc import SQPSettings
    from convexmpc.qp.daqp_backend import DAQPSettings

    s = OSQPSettings(polish_refine_iter=np.int64(5), max_iter=np.int32(200), check_termination=np.int64(5))  # type: ignore[arg-type]
    assert (s.polish_refine_iter, s.max_iter, s.check_termination) == (5, 200, 5)
    assert all(type(v) is int for v in (s.polish_refine_iter, s.max_iter, s.check_termination))
    assert type(s.to_osqp()["max_iter"]) is int
    assert type(SQPSettings(max_iter=np.int64(3)).max_iter) is int  # type: ignore[arg-type]
    assert type(DAQPSettings(iter_limit=np.int64(50)).iter_limit) is int  # type: ignore[arg-type]
    for bad in (np.bool_(True), np.float64(3.0), np.int64(-1)):
        with pytest.raises(ConfigurationError, match="max_iter"):
            OSQPSettings(max_iter=bad)  # type: ignore[arg-type]


def test_a_large_qp_with_three_refinements_gives_the_plan_of_ten() -> None:
    model, x0 = _random_stable(20, seed=4)
    ctrl = LMPC(model, 30)  # 620 states, 300 inputs, 600 slacks
    assert ctrl.qp.layout.n > LARGE_QP_VARIABLES
    assert ctrl.qp._backend.settings.polish_refine_iter == LARGE_QP_REFINE_ITER
    ten = LMPC(model, 30, settings=OSQPSettings(polish_refine_iter=SMALL_QP_REFINE_ITER))
    ocp = CvxpyMPC(ctrl.problem)
    xr, ur = np.zeros(model.nx), np.zeros(model.nu)
    x = x0
    for _ in range(4):
        sol, ref = ctrl.step(x, xr, ur), ten.step(x, xr, ur)
        oracle = cvxpy_oracle(ocp, ctrl, x, xr, ur)
        assert oracle is not None
        assert sol.qp_status == "solved"
        assert np.abs(sol.U - oracle.U).max() <= 1e-7
        assert np.abs(sol.U - ref.U).max() <= 1e-12
        x = model.step(x, sol.u)


@pytest.mark.parametrize("value", [True, "1e-4", -1e-4, 1.0])
def test_a_bad_tolerance_is_refused(value: object) -> None:
    with pytest.raises(ConfigurationError, match="eps_abs"):
        OSQPSettings(eps_abs=value)  # type: ignore[arg-type]


def test_the_tanks_plans_are_those_of_the_tight_tolerance() -> None:
    """The tank's LMPC through a set-point change: the plans at 1e-4 are those at 1e-6 and the oracle's, in fewer iterations."""
    model = QuadrupleTank()
    ctrl = LMPC(model)
    assert ctrl.qp._backend.settings.eps_abs == POLISHED_EPS
    tight = LMPC(model, settings=OSQPSettings(eps_abs=UNPOLISHED_EPS, eps_rel=UNPOLISHED_EPS))
    ocp = CvxpyMPC(ctrl.problem)
    xr, ur = model.steady_state(0.6, 0.7)
    x, _ = model.steady_state(0.4, 0.45)
    loose_iterations = tight_iterations = 0
    for _ in range(6):
        sol, ref = ctrl.step(x, xr, ur), tight.step(x, xr, ur)
        oracle = cvxpy_oracle(ocp, ctrl, x, xr, ur)
        assert oracle is not None
        assert sol.qp_status.startswith("solved")
        assert np.abs(sol.U - oracle.U).max() <= 1e-7
        assert np.abs(sol.U - ref.U).max() <= 1e-9
        loose_iterations += sol.iterations
        tight_iterations += ref.iterations
        x = model.step(x, sol.u)
    assert loose_iterations < tight_iterations


def test_a_large_qp_is_solved_exactly_with_the_looser_default() -> None:
    model, x0 = _random_stable(10, seed=3)
    ctrl = LMPC(model, 50)
    assert ctrl.qp.layout.n > LARGE_QP_VARIABLES  # 510 states, 250 inputs, 500 slacks
    assert ctrl.qp._backend.settings.eps_abs == POLISHED_EPS
    tight = LMPC(model, 50, settings=OSQPSettings(eps_abs=UNPOLISHED_EPS, eps_rel=UNPOLISHED_EPS))
    ocp = CvxpyMPC(ctrl.problem)
    xr, ur = np.zeros(model.nx), np.zeros(model.nu)
    x = x0
    for _ in range(4):  # the first plans of a closed loop that saturates the inputs
        sol, ref = ctrl.step(x, xr, ur), tight.step(x, xr, ur)
        oracle = cvxpy_oracle(ocp, ctrl, x, xr, ur)
        assert oracle is not None
        assert sol.qp_status == "solved"  # polished: no Clarabel re-solve
        assert np.abs(sol.U - oracle.U).max() <= 1e-7
        assert np.abs(sol.U - ref.U).max() <= 1e-7
        x = model.step(x, sol.u)
