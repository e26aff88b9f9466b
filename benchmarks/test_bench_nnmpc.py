"""NN-MPC step (the shipped network in the SQP core), in the same run as the other controllers.

``test_nnmpc_step_osqp`` steps through the LMPC loop's states on the nominal tank, as the
other controllers' step benchmarks do.  ``test_nnmpc_own_loop`` is issue #16's target:
NN-MPC, plain and offset-free, replays its own closed loop on each plant preset (the
network identified on that plant, the paper's schedule from the paper's initial levels,
as ``convexmpc compare`` runs it), every sample after the warm-up once, in order.  Replayed
from the start with the recorded measurements, the controller retraces its loop exactly
(warm starts, filter and target move as they did), so the timed steps are those of the
closed loop; the target is a median of at most 600 µs (``summarize.py`` checks it).  The
machine's speed changes by 2-3x within minutes, so each loop's steps are interleaved with a
reference loop measured in the same run (``conftest.run_paired``): the bare DAQP loop on the
tank's condensed LMPC QP (``peer_table._daqp_bare``, the reference of the design's policy and
of issue #17's ``test_lmpc_step_daqp_vs_bare``), one step of it on the LMPC loop's recorded
states (the ``recorded`` fixture, the same beside every loop) just before each NN-MPC step;
``summarize.py`` prints the two medians and their ratio.

Run: ``pytest -n 0 benchmarks/test_bench_nnmpc.py --benchmark-only --benchmark-json=nn.json``
then ``python benchmarks/summarize.py nn.json``.
"""

from __future__ import annotations

import warnings

import pytest
from conftest import Recorded, run_cyclic, run_paired
from peer_table import _daqp_bare

from convexmpc import NNMPC, ConvergenceWarning, OffsetFreeMPC, simulate
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from convexmpc.study.identify import load_shipped_model
from convexmpc.study.registry import SETPOINT_LEVELS, make_plant, prediction_model
from plants import QuadrupleTank

_WARMUP = 20


@pytest.mark.benchmark(group="nmpc-step")
def test_nnmpc_step_osqp(benchmark, recorded: Recorded) -> None:  # type: ignore[no-untyped-def]
    ctrl = NNMPC(load_shipped_model())
    run_cyclic(benchmark, ctrl.step, recorded)


def _make(plant_key: str, offset_free: bool) -> NNMPC | OffsetFreeMPC:
    ctrl = NNMPC(prediction_model("nnmpc", plant_key))  # type: ignore[arg-type]
    return OffsetFreeMPC(ctrl, controlled=SETPOINT_LEVELS) if offset_free else ctrl


@pytest.mark.parametrize("loop", ["plain", "of"])
@pytest.mark.parametrize("plant_key", ["rig", "paper"])
@pytest.mark.benchmark(group="nnmpc-own-loop")
def test_nnmpc_own_loop(benchmark, plant: QuadrupleTank, recorded: Recorded, plant_key: str, loop: str) -> None:  # type: ignore[no-untyped-def]
    """NN-MPC (``loop="of"``: inside ``OffsetFreeMPC``) stepping through its own closed loop on ``plant_key``.

    The bare DAQP loop takes one step on the LMPC loop's recorded states just before each step.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        traj = simulate(make_plant(plant_key), _make(plant_key, loop == "of"), paper_schedule(QuadrupleTank()), PAPER_X0)
        rec = Recorded(traj.y, traj.x_ref, traj.u_ref)
        ctrl = _make(plant_key, loop == "of")
        rounds = len(rec.x_ref) - _WARMUP
        run_paired(benchmark, ctrl.step, _daqp_bare(plant), rec, rounds, warmup_rounds=_WARMUP, peer_recorded=recorded)
