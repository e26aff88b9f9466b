"""QPs per control step of NN-MPC in its own closed loop on the fine plant (issue #16's NN-MPC targets).

NN-MPC predicts with the network identified on the plant (as ``convexmpc compare`` does)
over the paper's 12,000 s schedule from the paper's initial levels, plain and offset-free
(the compare registry's ``nnmpc`` and ``nnmpc+of``), with the exact Hessian (NNMPC's
default) and with Gauss-Newton.  Printed per run: QPs per step (median, mean, p99, max),
steps at the iteration cap, statuses, the median and mean step time and the paper metric.

Usage::

    python benchmarks/nnmpc_qps.py                      # the rig and the paper preset
    python benchmarks/nnmpc_qps.py --plant rig --hessian exact
"""

from __future__ import annotations

import argparse
import collections
import warnings
from typing import Any

import numpy as np

from convexmpc import NNMPC, ConvergenceWarning, OffsetFreeMPC, SQPSettings, simulate
from convexmpc.control.solution import Solution
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from convexmpc.study.registry import SETPOINT_LEVELS, make_plant, prediction_model
from plants import QuadrupleTank


class _Counting:
    """A controller that records the SQP iterations (QPs) of every step of the one it wraps."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.qps: list[int] = []

    def step(self, *args: Any, **kwargs: Any) -> Solution:
        sol = self.inner.step(*args, **kwargs)
        self.qps.append(int(sol.sqp_iterations))
        return sol

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def run(plant_key: str, hessian: str, offset_free: bool) -> str:
    plant = make_plant(plant_key)
    network = prediction_model("nnmpc", plant_key)
    ctrl = NNMPC(network, sqp=SQPSettings(hessian=hessian))  # type: ignore[arg-type]
    wrapped: Any = OffsetFreeMPC(ctrl, controlled=SETPOINT_LEVELS) if offset_free else ctrl
    counting = _Counting(wrapped)
    schedule = paper_schedule(QuadrupleTank())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        traj = simulate(plant, counting, schedule, PAPER_X0)  # type: ignore[arg-type]
    q = np.asarray(counting.qps)
    statuses = collections.Counter(s.value for s in traj.status)
    sse = steady_state_error(traj, schedule)
    return (
        f"{plant_key:6s} {'+OF' if offset_free else '   '} {hessian:12s} QPs median {np.median(q):.0f} mean {q.mean():.2f} "
        f"p99 {np.percentile(q, 99):.1f} max {q.max()}; at the cap {statuses.get('max_iter', 0)}; statuses {dict(statuses)}; "
        f"step median {1e3 * np.median(traj.step_time):.2f} ms, mean {1e3 * traj.step_time.mean():.2f} ms; "
        f"sse {sse.sse_mm:.3f} mm"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", action="append", help="plant key (repeatable; default: rig and paper)")
    parser.add_argument("--hessian", action="append", choices=("exact", "gauss-newton"), help="(repeatable; default: both)")
    parser.add_argument("--no-offset-free", action="store_true", help="only the plain controller")
    args = parser.parse_args(argv)
    for plant_key in args.plant or ["rig", "paper"]:
        for hessian in args.hessian or ["exact", "gauss-newton"]:
            for of in (False,) if args.no_offset_free else (False, True):
                print(run(plant_key, hessian, of), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
