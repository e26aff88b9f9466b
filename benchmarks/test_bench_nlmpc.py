"""LTV-MPC and NLMPC steps on the sparse OSQP path, against the same NMPC in CasADi + Ipopt.

Run: ``pytest -n 0 benchmarks/test_bench_nlmpc.py --benchmark-only --benchmark-json=bench.json``
then ``python benchmarks/summarize.py bench.json``.

Every controller is stepped through the states of the recorded closed loop (see
``conftest.py``), warm-started from its own previous step, as in a real run.
"""

from __future__ import annotations

import pytest
from conftest import Recorded, run_cyclic

from convexmpc import LTVMPC, NLMPC, SQPSettings
from plants import QuadrupleTank


@pytest.mark.benchmark(group="nmpc-step")
def test_ltvmpc_step_osqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """The paper's LTV-MPC: ZOH relinearisation at the measured state and last input."""
    ctrl = LTVMPC(plant)
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="nmpc-step")
def test_ltvmpc_traj_step_osqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """LTV-MPC linearised along the shifted previous plan (one stage model per step)."""
    ctrl = LTVMPC(plant, relinearize="trajectory")
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="nmpc-step")
def test_nlmpc_step_osqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """NLMPC: SQP iterated to convergence (default SQPSettings)."""
    ctrl = NLMPC(plant)
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="nmpc-step")
def test_nlmpc_rti_step_osqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """NLMPC as a real-time iteration: one QP per step from the shifted plan."""
    ctrl = NLMPC(plant, sqp=SQPSettings.rti())
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="nmpc-step")
def test_nlmpc_step_casadi_ipopt(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    """The same NMPC problem in CasADi (nlpsol, built once) solved by Ipopt at tol 1e-10."""
    pytest.importorskip("casadi")
    from peers.casadi_nmpc import CasadiNMPC

    ctrl = CasadiNMPC(plant)
    run_cyclic(benchmark, ctrl.step, recorded, rounds=2400)
