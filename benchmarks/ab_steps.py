"""A/B step times: this checkout against another one (an older commit in its own venv), interleaved.

Each *measure* run records the LMPC closed loop on the fine plant over the paper's schedule
(2,400 states) and times ``controller.step`` of every controller below on those states, in
order, one BLAS thread (as ``simulate`` runs them); it prints the median step time of each
in microseconds as JSON.  *compare* alternates measure runs of this checkout and of the
other one (ABBA order), ``--runs`` times each, and prints per controller the median of each
side and the median of the per-pair ratios (this / other).

Usage::

    python benchmarks/ab_steps.py measure
    python benchmarks/ab_steps.py compare --other-python ../base/.venv/bin/python --other-root ../base --runs 5

The other checkout needs only the controllers and the shipped network; the script itself is
run from this checkout's file, with the other checkout's interpreter and working directory.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _controllers() -> dict[str, Any]:
    """Factories of the controllers timed, for the API of either checkout."""
    import inspect

    from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, OffsetFreeMPC, SQPSettings
    from plants import QuadrupleTank

    try:
        from convexmpc.study.identify import load_shipped_model
    except ImportError:  # an older layout
        from nn.identify import load_shipped_model  # type: ignore[import-not-found,no-redef]

    model = QuadrupleTank()
    levels = {"controlled": (0, 1)} if "controlled" in inspect.signature(OffsetFreeMPC).parameters else {}
    network = load_shipped_model()
    return {
        "lmpc": lambda: LMPC(model),
        "lmpc_hard": lambda: LMPC(model, soft=None),
        "ltv": lambda: LTVMPC(model),
        "ltv_trajectory": lambda: LTVMPC(model, relinearize="trajectory"),
        "nlmpc": lambda: NLMPC(model),
        "nlmpc_rti": lambda: NLMPC(model, sqp=SQPSettings.rti()),
        "nnmpc": lambda: NNMPC(network),
        "lmpc+of": lambda: OffsetFreeMPC(LMPC(model), **levels),
        "lmpc+of4": lambda: OffsetFreeMPC(LMPC(model), target="references"),
        "lmpc+ofl1": lambda: OffsetFreeMPC(LMPC(model), target="references-l1"),
        "ltv+of": lambda: OffsetFreeMPC(LTVMPC(model), **levels),
        "nlmpc+of": lambda: OffsetFreeMPC(NLMPC(model), **levels),
    }


def _states() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States and references of the LMPC closed loop on the fine plant (the benchmarks' recording)."""
    from convexmpc import LMPC, simulate
    from plants import FinePlant, QuadrupleTank

    try:
        from convexmpc.study.benchmark import PAPER_X0, paper_schedule

        schedule = paper_schedule(QuadrupleTank())
        traj = simulate(FinePlant(), LMPC(QuadrupleTank()), schedule, PAPER_X0)
    except ImportError:  # an older layout
        from convexmpc import Schedule

        schedule = Schedule.paper(QuadrupleTank())  # type: ignore[attr-defined]
        traj = simulate(FinePlant(), LMPC(QuadrupleTank()), schedule)  # type: ignore[call-arg]
    return traj.y[:-1], traj.x_ref, traj.u_ref


def measure() -> dict[str, float]:
    """Median step time (µs) of every controller on the recorded states."""
    from threadpoolctl import threadpool_limits

    xs, xr, ur = _states()
    out = {}
    with threadpool_limits(limits=1, user_api="blas"):
        for name, make in _controllers().items():
            ctrl = make()
            times = np.empty(len(xs))
            for k in range(len(xs)):
                t0 = time.perf_counter()
                ctrl.step(xs[k], xr[k], ur[k])
                times[k] = time.perf_counter() - t0
            out[name] = float(np.median(times) * 1e6)
    return out


def compare(other_python: str, other_root: str, runs: int) -> int:
    """Interleaved measure runs of both checkouts; prints the table and returns 0."""
    here = Path(__file__).resolve()
    sides = {"this": (sys.executable, str(here.parents[1])), "other": (other_python, other_root)}
    results: dict[str, list[dict[str, float]]] = {"this": [], "other": []}
    for r in range(runs):
        order = ("this", "other") if r % 2 == 0 else ("other", "this")
        for side in order:
            python, root = sides[side]
            proc = subprocess.run([python, str(here), "measure"], cwd=root, capture_output=True, text=True, check=True)
            results[side].append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(f"run {r + 1} {side}: done", file=sys.stderr)
    names = list(results["this"][0])
    print(f"{'controller':<16} {'other µs':>9} {'this µs':>9} {'ratio':>7}  (median over {runs} interleaved runs each)")
    for name in names:
        a = np.array([m[name] for m in results["other"]])
        b = np.array([m[name] for m in results["this"]])
        print(f"{name:<16} {np.median(a):9.1f} {np.median(b):9.1f} {np.median(b / a):7.3f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("measure")
    c = sub.add_parser("compare")
    c.add_argument("--other-python", required=True)
    c.add_argument("--other-root", required=True)
    c.add_argument("--runs", type=int, default=5)
    args = parser.parse_args(argv)
    if args.command == "measure":
        print(json.dumps(measure()))
        return 0
    return compare(args.other_python, args.other_root, args.runs)


if __name__ == "__main__":
    sys.exit(main())
