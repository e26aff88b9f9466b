"""LMPC step: the sparse OSQP fast path against the same QP solved through CVXPY each step.

Run: ``pytest -n 0 benchmarks/test_bench_lmpc.py --benchmark-only --benchmark-json=bench.json``
then ``python benchmarks/summarize.py bench.json``.
"""

from __future__ import annotations

import pytest
from conftest import Recorded, run_cyclic

from convexmpc import LMPC
from convexmpc.control.cvxpy_formulation import CvxpyMPC
from plants import QuadrupleTank


@pytest.mark.benchmark(group="lmpc-step")
def test_lmpc_step_osqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    ctrl = LMPC(plant)
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="lmpc-step")
def test_lmpc_step_osqp_hard(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """Hard state bounds (``soft=None``): the QP the qpsolvers backends are given."""
    ctrl = LMPC(plant, soft=None)
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="lmpc-step")
def test_lmpc_step_cvxpy_osqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """The same problem through CVXPY (DPP, compiled once) with OSQP at the same tolerances."""
    ctrl = LMPC(plant)
    lin = ctrl.linear_model
    P = ctrl.terminal_weight
    ocp = CvxpyMPC(ctrl.problem)
    s = ctrl.settings.alone(ctrl.qp.layout.n)  # bare OSQP: our tolerances, no exact path, ADMM's full limit
    opts = {
        "eps_abs": s.eps_abs, "eps_rel": s.eps_rel, "polishing": s.polishing, "polish_refine_iter": s.polish_refine_iter,
        "max_iter": s.max_iter, "warm_start": True,
    }  # fmt: skip

    def step(x, x_ref, u_ref):  # type: ignore[no-untyped-def]
        return ocp.solve(x, x_ref, u_ref, lin.A, lin.B, lin.c, P, solver="OSQP", **opts)

    run_cyclic(benchmark, step, recorded, rounds=600)


@pytest.mark.benchmark(group="lmpc-step")
def test_lmpc_step_rate_and_polytope(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """The general problem on the tank: an input-rate weight and limit and one polytopic row
    (h1 + h2 <= 1.9 m) on every stage; the issue's budget is 1.3x the plain step."""
    import numpy as np

    from convexmpc import LinearConstraint

    ctrl = LMPC(
        plant,
        du_weight=0.1 * np.eye(2),
        du_min=-0.5,
        du_max=0.5,
        constraints=[LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=[1.9])],
    )
    run_cyclic(benchmark, ctrl.step, recorded)
