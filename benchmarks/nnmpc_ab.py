"""NN-MPC under two SQP settings, stepped in turn on the states of its own closed loop (paired A/B).

The closed loop of NN-MPC with the default settings on the fine plant over the paper's
schedule (the compare registry's network for the plant, plain or offset-free) is recorded
first; then, for ``--rounds`` rounds, two fresh controllers -- A with the default
:class:`convexmpc.SQPSettings`, B with ``--b key=value`` changes -- step through the recorded
measurements and references in turn (the order alternates every step), one BLAS thread.
Printed per round: the median step of each, the ratio of the medians, the median of the
per-step ratios and the largest difference of their inputs.  Pairing step by step keeps the
ratio meaningful while the machine's speed drifts.

Usage::

    python benchmarks/nnmpc_ab.py --b reuse_hessian=False
    python benchmarks/nnmpc_ab.py --plant paper --offset-free --rounds 3 --b reuse_hessian=False
    python benchmarks/nnmpc_ab.py --b-network numpy      # the compiled network against numpy's

``--a-network`` / ``--b-network`` choose the network's evaluation path of each side
(``NetworkModel(jacobians=...)``: ``compiled``, ``numpy`` or ``autograd``; default the
model's own).
"""

from __future__ import annotations

import argparse
import time
import warnings
from typing import Any

import numpy as np
from sqp_study import _pairs
from threadpoolctl import threadpool_limits

from convexmpc import NNMPC, ConvergenceWarning, OffsetFreeMPC, SQPSettings, simulate
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from convexmpc.study.registry import SETPOINT_LEVELS, make_plant, prediction_model
from plants import QuadrupleTank


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", default="rig", help="plant key of the compare registry (default: rig)")
    parser.add_argument("--offset-free", action="store_true", help="wrap both in OffsetFreeMPC (the levels controlled)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--b", action="append", default=[], metavar="KEY=VALUE", help="SQPSettings field of B (repeatable)")
    paths = ("compiled", "numpy", "autograd")
    parser.add_argument("--a-network", choices=paths, help="evaluation path of A's network (default: the model's)")
    parser.add_argument("--b-network", choices=paths, help="evaluation path of B's network (default: the model's)")
    args = parser.parse_args(argv)
    changes = _pairs(args.b)
    network = prediction_model("nnmpc", args.plant)
    networks = {
        side: network if path is None else network.with_jacobians(path)
        for side, path in (("A", args.a_network), ("B", args.b_network))
    }

    def make(sqp: SQPSettings | None, side: str = "A") -> Any:
        ctrl = NNMPC(networks[side], sqp=sqp)  # type: ignore[arg-type]
        return OffsetFreeMPC(ctrl, controlled=SETPOINT_LEVELS) if args.offset_free else ctrl

    b_settings = SQPSettings(**{"hessian": NNMPC.default_hessian, **changes}) if changes else None  # type: ignore[arg-type]
    schedule = paper_schedule(QuadrupleTank())
    warnings.simplefilter("ignore", ConvergenceWarning)
    traj = simulate(make_plant(args.plant), make(None), schedule, PAPER_X0)  # type: ignore[arg-type]
    ys, xr, ur = traj.y[:-1], traj.x_ref, traj.u_ref
    print(
        f"plant {args.plant}{' +OF' if args.offset_free else ''}: A = defaults ({networks['A'].jacobian_path} network), "
        f"B = {changes} ({networks['B'].jacobian_path} network); {len(ys)} states"
    )
    with threadpool_limits(limits=1, user_api="blas"):
        for r in range(args.rounds):
            ctrls = {"A": make(None, "A"), "B": make(b_settings, "B")}
            times = {k: np.empty(len(ys)) for k in ctrls}
            inputs = {k: np.empty((len(ys), traj.u.shape[1])) for k in ctrls}
            for k in range(len(ys)):
                for name in ("A", "B") if k % 2 == 0 else ("B", "A"):
                    t0 = time.perf_counter()
                    sol = ctrls[name].step(ys[k], xr[k], ur[k])
                    times[name][k] = time.perf_counter() - t0
                    inputs[name][k] = sol.u
            med = {k: 1e6 * float(np.median(v)) for k, v in times.items()}
            print(
                f"round {r}: A {med['A']:.0f} us, B {med['B']:.0f} us, A/B {med['A'] / med['B']:.3f}, "
                f"per-step A/B median {np.median(times['A'] / times['B']):.3f}, "
                f"max |u_A - u_B| {np.abs(inputs['A'] - inputs['B']).max():.1e}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
