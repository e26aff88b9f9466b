"""Offset-free MPC step against the plain controller's, on the same measurements.

The measurements are those of an offset-free LMPC closed loop on the fine plant (the
default comparison: noise-free, the Torricelli model mismatched), so the disturbance
estimate and the target move as they do in use.  The offset-free step is the whole
``OffsetFreeMPC.step``: filter correction, steady-state target, the wrapped controller's
step with the disturbance in its prediction, filter prediction.  Target (issue #9): at
most 1.5 times the plain controller's median (``benchmarks/summarize.py`` checks it).

Run: ``pytest benchmarks/test_bench_offset_free.py --benchmark-only --benchmark-json=of.json``
then ``python benchmarks/summarize.py of.json``.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
from conftest import Recorded, run_cyclic

from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, OffsetFreeMPC
from convexmpc.schedule import Schedule
from convexmpc.simulation import simulate
from plants import FineEffects, FinePlant, QuadrupleTank


def _nn(plant: QuadrupleTank) -> NNMPC:
    from nn.identify import load_shipped_model

    return NNMPC(load_shipped_model())


FACTORIES: dict[str, Callable[[QuadrupleTank], object]] = {
    "lmpc": LMPC,
    "ltvmpc": LTVMPC,
    "nlmpc": NLMPC,
    "nnmpc": _nn,
}


@pytest.fixture(scope="module")
def measured(plant: QuadrupleTank) -> Recorded:
    """Measurements of an offset-free LMPC closed loop on the fine plant (2,400 steps)."""
    traj = simulate(FinePlant(effects=FineEffects.noise_free()), OffsetFreeMPC(LMPC(plant)), Schedule.paper(plant))
    return Recorded(traj.y, traj.x_ref, traj.u_ref)


@pytest.mark.parametrize("name", list(FACTORIES))
@pytest.mark.benchmark(group="offset-free")
def test_plain_step(benchmark, plant: QuadrupleTank, measured: Recorded, name: str) -> None:  # type: ignore[no-untyped-def]
    ctrl = FACTORIES[name](plant)
    run_cyclic(benchmark, ctrl.step, measured)  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", list(FACTORIES))
@pytest.mark.benchmark(group="offset-free")
def test_offset_free_step(benchmark, plant: QuadrupleTank, measured: Recorded, name: str) -> None:  # type: ignore[no-untyped-def]
    ctrl = OffsetFreeMPC(FACTORIES[name](plant))
    run_cyclic(benchmark, ctrl.step, measured)


@pytest.mark.parametrize("name", list(FACTORIES))
@pytest.mark.benchmark(group="offset-free")
def test_offset_free_references_step(benchmark, plant: QuadrupleTank, measured: Recorded, name: str) -> None:  # type: ignore[no-untyped-def]
    """``target="references"``: the steady state closest to all four references."""
    ctrl = OffsetFreeMPC(FACTORIES[name](plant), target="references")
    run_cyclic(benchmark, ctrl.step, measured)
