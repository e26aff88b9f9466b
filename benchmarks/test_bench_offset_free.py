"""Offset-free MPC step against the plain controller's, on the same measurements.

For each controller and target mode the measurements are those of that offset-free
controller's own closed loop on the fine plant (the default comparison: noise-free, the
Torricelli model mismatched).  Replayed from the start, the offset-free controller then
retraces its own loop exactly (its filter sees the inputs it applied), so the disturbance
estimate and the target move as they do in use; the plain controller steps through the
same measured states, timed on each sample just before the offset-free step
(:func:`conftest.run_paired`), so the ratio of the medians does not depend on how fast the
machine is at the moment.  The offset-free step is the whole ``OffsetFreeMPC.step``:
filter correction, steady-state target, the wrapped controller's step with the
disturbance in its prediction, filter prediction.  Target (issue #9): at most 1.5 times the
plain controller's median (``benchmarks/summarize.py`` checks it).

Run: ``pytest -n 0 benchmarks/test_bench_offset_free.py --benchmark-only --benchmark-json=of.json``
then ``python benchmarks/summarize.py of.json``.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
from conftest import Recorded, run_paired

from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, OffsetFreeMPC
from convexmpc.estimation.offset_free import TARGETS
from convexmpc.sim.closed_loop import simulate
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from plants import FineEffects, FinePlant, QuadrupleTank


def _nn(plant: QuadrupleTank) -> NNMPC:
    from convexmpc.study.identify import load_shipped_model

    return NNMPC(load_shipped_model())


FACTORIES: dict[str, Callable[[QuadrupleTank], object]] = {
    "lmpc": LMPC,
    "ltvmpc": LTVMPC,
    "nlmpc": NLMPC,
    "nnmpc": _nn,
}
_LOOPS: dict[tuple[str, str], Recorded] = {}


def _own_loop(plant: QuadrupleTank, name: str, target: str) -> Recorded:
    """Measurements of ``OffsetFreeMPC(name, target=target)`` in closed loop on the fine plant (2,400 steps)."""
    key = (name, target)
    if key not in _LOOPS:
        ctrl = OffsetFreeMPC(FACTORIES[name](plant), target=target, controlled=(0, 1))  # type: ignore[arg-type]
        traj = simulate(FinePlant(effects=FineEffects.noise_free()), ctrl, paper_schedule(plant), PAPER_X0)
        _LOOPS[key] = Recorded(traj.y, traj.x_ref, traj.u_ref)
    return _LOOPS[key]


def _rounds(rec: Recorded) -> int:
    """All samples after the 20 warm-up steps once: the replay never wraps round to the start."""
    return len(rec.x_ref) - 20


@pytest.mark.parametrize("target", TARGETS)
@pytest.mark.parametrize("name", list(FACTORIES))
@pytest.mark.benchmark(group="offset-free")
def test_offset_free_step(benchmark, plant: QuadrupleTank, name: str, target: str) -> None:  # type: ignore[no-untyped-def]
    """``OffsetFreeMPC(controller, target=target)``, the plain controller timed on the same samples in between.

    ``"setpoints"``: h1, h2 at their set-points; ``"references"``: the steady state closest to
    all four references; ``"references-l1"``: the least mean absolute error to all four.
    """
    rec = _own_loop(plant, name, target)
    ctrl = OffsetFreeMPC(FACTORIES[name](plant), target=target, controlled=(0, 1))
    run_paired(benchmark, ctrl.step, FACTORIES[name](plant).step, rec, rounds=_rounds(rec))  # type: ignore[attr-defined]
