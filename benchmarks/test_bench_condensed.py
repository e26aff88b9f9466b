"""The condensed QP and DAQP (``backend="daqp"``, issue #17) in the pytest-benchmark suite.

Run: ``pytest -n 0 benchmarks/test_bench_condensed.py --benchmark-only --benchmark-json=bench.json``
then ``python benchmarks/summarize.py bench.json``.  ``test_lmpc_step_daqp_vs_bare`` times
our LMPC step on the condensed form with the bare DAQP loop on the same QP
(``peer_table._daqp_bare``: ``(f, bounds) = K x + d0``, DAQP's solve) timed on the same
sample just before each step (``conftest.run_paired``); the issue's target is 1.6x.
"""

from __future__ import annotations

import pytest
from conftest import Recorded, run_cyclic, run_paired
from peer_table import _daqp_bare

from convexmpc import LMPC, LTVMPC, NLMPC
from plants import QuadrupleTank


@pytest.mark.benchmark(group="condensed-step")
def test_lmpc_step_daqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    ctrl = LMPC(plant, backend="daqp")
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="condensed-step")
def test_lmpc_step_daqp_vs_bare(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    ctrl = LMPC(plant, backend="daqp")
    run_paired(benchmark, ctrl.step, _daqp_bare(plant), recorded, rounds=2400)


@pytest.mark.benchmark(group="condensed-step")
def test_ltvmpc_step_daqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    ctrl = LTVMPC(plant, backend="daqp")
    run_cyclic(benchmark, ctrl.step, recorded)


@pytest.mark.benchmark(group="condensed-step")
def test_nlmpc_step_daqp(benchmark, plant: QuadrupleTank, recorded: Recorded) -> None:
    ctrl = NLMPC(plant, backend="daqp")
    run_cyclic(benchmark, ctrl.step, recorded)
