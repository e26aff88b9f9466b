"""A controller under two OSQP settings, stepped in turn on the states of its own closed loop (paired A/B).

For each controller key of the compare registry (``lmpc``, ``ltv``, ``nlmpc``, ``nnmpc``,
and their ``+of`` variants), the closed loop with the default :class:`convexmpc.OSQPSettings`
on the plant over the paper's schedule is recorded first; then two fresh controllers -- A
with the default settings, B with the ``--b key=value`` changes -- step through the
recorded measurements and references in turn (the order alternating every step), one BLAS
thread.  Printed per controller: the median step of each, the median of the per-step ratios
(B / A), the mean of each, the largest difference of their inputs, and how many QPs each
sent to the exact path (:func:`convexmpc.qp.refine.solve_exact`).

Usage::

    OPENBLAS_NUM_THREADS=1 taskset -c 0 python benchmarks/osqp_settings_ab.py --b eps_abs=1e-6,eps_rel=1e-6
    python benchmarks/osqp_settings_ab.py --plant paper --controllers nnmpc,nnmpc+of --b scaling=3
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections import Counter
from typing import Any

import numpy as np
from sqp_study import _pairs
from threadpoolctl import threadpool_limits

import convexmpc.control.sparse_qp as sparse_qp
from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, ConvergenceWarning, OffsetFreeMPC, OSQPSettings, simulate
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from convexmpc.study.registry import NETWORK_CONTROLLERS, SETPOINT_LEVELS, make_plant, prediction_model
from plants import QuadrupleTank

_CLASSES: dict[str, Any] = {"lmpc": LMPC, "ltv": LTVMPC, "nlmpc": NLMPC, "nnmpc": NNMPC}


def _factory(key: str, plant: str) -> Any:
    base, _, variant = key.partition("+")
    if base not in _CLASSES or variant not in ("", "of"):
        raise SystemExit(f"--controllers: expected keys of {sorted(_CLASSES)}, each optionally with '+of', got {key!r}")
    model = prediction_model(key if base == "nnmpc" and key in NETWORK_CONTROLLERS else base, plant)

    def make(settings: OSQPSettings | None = None) -> Any:
        ctrl = _CLASSES[base](model, 5, settings=settings)
        return OffsetFreeMPC(ctrl, controlled=SETPOINT_LEVELS) if variant == "of" else ctrl

    return make


def _paired(make: Any, changes: dict[str, Any], plant: str) -> dict[str, float]:
    traj = simulate(make_plant(plant), make(), paper_schedule(QuadrupleTank()), PAPER_X0)
    ys, xr, ur = traj.y[:-1], traj.x_ref, traj.u_ref
    sides = {"A": make(), "B": make(OSQPSettings(**changes))}
    exact: Counter[str] = Counter()
    current = ["A"]
    solve_exact = sparse_qp.solve_exact

    def counted(*args: Any, **kwargs: Any) -> Any:
        exact[current[0]] += 1
        return solve_exact(*args, **kwargs)

    times = {k: np.empty(len(ys)) for k in sides}
    inputs = {k: np.empty((len(ys), ur.shape[-1])) for k in sides}
    sparse_qp.solve_exact = counted  # type: ignore[assignment]
    try:
        for k in range(len(ys)):
            for name in ("A", "B") if k % 2 == 0 else ("B", "A"):
                current[0] = name
                t0 = time.perf_counter()
                sol = sides[name].step(ys[k], xr[k], ur[k])
                times[name][k] = time.perf_counter() - t0
                inputs[name][k] = sol.u
    finally:
        sparse_qp.solve_exact = solve_exact  # type: ignore[assignment]
    return {
        "A_median_us": 1e6 * float(np.median(times["A"])),
        "B_median_us": 1e6 * float(np.median(times["B"])),
        "ratio": float(np.median(times["B"] / times["A"])),
        "A_mean_us": 1e6 * float(times["A"].mean()),
        "B_mean_us": 1e6 * float(times["B"].mean()),
        "max_du": float(np.abs(inputs["A"] - inputs["B"]).max()),
        "A_exact": exact["A"],
        "B_exact": exact["B"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--plant", default="rig")
    parser.add_argument("--controllers", default="lmpc,ltv,nlmpc,nnmpc,nnmpc+of")
    parser.add_argument("--b", required=True, help="OSQPSettings changes of side B, key=value[,key=value...]")
    args = parser.parse_args(argv)
    changes = _pairs(args.b.split(","))
    warnings.simplefilter("ignore", ConvergenceWarning)
    print(f"plant {args.plant}; B: {changes}")
    print(f"{'controller':<10} {'A µs':>8} {'B µs':>8} {'B/A':>6} {'A mean':>8} {'B mean':>8} {'max |du|':>9} {'exact A/B':>10}")
    with threadpool_limits(1, "blas"):
        for key in args.controllers.split(","):
            r = _paired(_factory(key, args.plant), changes, args.plant)
            print(
                f"{key:<10} {r['A_median_us']:8.1f} {r['B_median_us']:8.1f} {r['ratio']:6.3f} {r['A_mean_us']:8.1f} "
                f"{r['B_mean_us']:8.1f} {r['max_du']:9.1e} {r['A_exact']:>4}/{r['B_exact']:<4}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
