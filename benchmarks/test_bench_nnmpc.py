"""NN-MPC step (the shipped network in the SQP core), in the same run as the other controllers."""

from __future__ import annotations

import pytest
from conftest import Recorded, run_cyclic

from convexmpc import NNMPC
from convexmpc.study.identify import load_shipped_model


@pytest.mark.benchmark(group="nmpc-step")
def test_nnmpc_step_osqp(benchmark, recorded: Recorded) -> None:
    ctrl = NNMPC(load_shipped_model())
    run_cyclic(benchmark, ctrl.step, recorded)
