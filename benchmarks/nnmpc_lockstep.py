"""A controller (NN-MPC, NLMPC, LMPC, LTV-MPC) of two checkouts, stepped in lockstep through the same states (paired A/B).

``nnmpc_ab.py`` pairs two settings in one process; this script pairs two *versions of the
code*: one worker process per checkout (``--a`` and ``--b``, each a directory holding
``convexmpc``, ``nn`` and ``plants``), both pinned to the same core, step the same recorded
closed-loop states in turn (the order alternating every step), each timing its own
``controller.step``.  The states are those of the controller's own closed loop on the plant over the
paper's schedule, recorded once by checkout B.  Printed: the median step of each, the ratio
of the medians, the median of the per-step ratios, the largest difference of the inputs, and
the mean, 99th percentile and largest step of each (the slow tail).

Two processes on different cores of a shared machine can run at different speeds; on one
core, stepped in turn, a change of the machine's speed moves both.

Usage::

    git worktree add /tmp/base 92276d8
    python benchmarks/nnmpc_lockstep.py --a /tmp/base --b . --plant rig
    python benchmarks/nnmpc_lockstep.py --a /tmp/base --b . --plant paper --offset-free --core 1
    python benchmarks/nnmpc_lockstep.py --a /tmp/base --b . --plant paper --controller nlmpc
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

_WORKER = r"""
import sys, time, warnings
import numpy as np
from threadpoolctl import threadpool_limits
from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, ConvergenceWarning, OffsetFreeMPC, simulate
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from convexmpc.study.registry import SETPOINT_LEVELS, make_plant, prediction_model
from plants import QuadrupleTank

plant, offset_free, states, out, kind = sys.argv[1], sys.argv[2] == "1", sys.argv[3], sys.argv[4], sys.argv[5]
model = prediction_model(kind, plant)
warnings.simplefilter("ignore", ConvergenceWarning)
threadpool_limits(1, "blas")

def make():
    ctrl = {"nnmpc": NNMPC, "nlmpc": NLMPC, "lmpc": LMPC, "ltv": LTVMPC}[kind](model, 5)
    return OffsetFreeMPC(ctrl, controlled=SETPOINT_LEVELS) if offset_free else ctrl

if out == "record":
    traj = simulate(make_plant(plant), make(), paper_schedule(QuadrupleTank()), PAPER_X0)
    np.savez(states, y=traj.y[:-1], xr=traj.x_ref, ur=traj.u_ref)
    raise SystemExit(0)
d = np.load(states)
ys, xr, ur = d["y"], d["xr"], d["ur"]
ctrl = make()
times, inputs = np.empty(len(ys)), np.empty((len(ys), ur.shape[-1]))
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() == "end":
        break
    k = int(line)
    t0 = time.perf_counter()
    sol = ctrl.step(ys[k], xr[k], ur[k])
    times[k] = time.perf_counter() - t0
    inputs[k] = sol.u
    print("ok", flush=True)
np.savez(out, t=times, u=inputs)
"""


def _env(tree: Path) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(tree), OPENBLAS_NUM_THREADS="1")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--a", type=Path, required=True, help="checkout A (the base)")
    parser.add_argument("--b", type=Path, required=True, help="checkout B (the change)")
    parser.add_argument("--plant", default="rig", help="plant key of the compare registry (default: rig)")
    parser.add_argument("--offset-free", action="store_true", help="wrap the controller in OffsetFreeMPC (the levels controlled)")
    parser.add_argument(
        "--controller",
        choices=("nnmpc", "nlmpc", "lmpc", "ltv"),
        default="nnmpc",
        help="NN-MPC (default), NLMPC, LMPC or LTV-MPC (horizon 5)",
    )
    parser.add_argument("--core", type=int, default=0, help="the core both workers run on (default 0)")
    args = parser.parse_args(argv)
    trees = {"A": args.a.resolve(), "B": args.b.resolve()}
    of = "1" if args.offset_free else "0"
    with tempfile.TemporaryDirectory() as tmp:
        states = str(Path(tmp) / "states.npz")
        subprocess.run(
            [sys.executable, "-c", _WORKER, args.plant, of, states, "record", args.controller],
            env=_env(trees["B"]),
            cwd=trees["B"],
            check=True,
        )
        n = len(np.load(states)["y"])
        procs = {}
        for name, tree in trees.items():
            procs[name] = subprocess.Popen(
                [sys.executable, "-c", _WORKER, args.plant, of, states, str(Path(tmp) / f"{name}.npz"), args.controller],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                env=_env(tree),
                cwd=tree,  # python -c puts the working directory first on sys.path
                preexec_fn=lambda: os.sched_setaffinity(0, {args.core}),
            )
            if procs[name].stdout.readline().strip() != "ready":  # type: ignore[union-attr]
                raise SystemExit(f"worker {name} ({tree}) did not start")
        for k in range(n):
            for name in ("A", "B") if k % 2 == 0 else ("B", "A"):
                p = procs[name]
                p.stdin.write(f"{k}\n")  # type: ignore[union-attr]
                p.stdin.flush()  # type: ignore[union-attr]
                p.stdout.readline()  # type: ignore[union-attr]
        for p in procs.values():
            p.stdin.write("end\n")  # type: ignore[union-attr]
            p.stdin.close()  # type: ignore[union-attr]
            p.wait()
        a, b = np.load(Path(tmp) / "A.npz"), np.load(Path(tmp) / "B.npz")
    ta, tb = a["t"], b["t"]
    print(
        f"{args.controller} on {args.plant}{' +OF' if args.offset_free else ''}, core {args.core}, {n} states: "
        f"A {1e6 * np.median(ta):.0f} us, B {1e6 * np.median(tb):.0f} us, B/A {np.median(tb) / np.median(ta):.3f}, "
        f"per-step B/A median {np.median(tb / ta):.3f}, max |u_A - u_B| {np.abs(a['u'] - b['u']).max():.1e}"
    )
    print(
        f"  mean A {1e6 * ta.mean():.0f} us, B {1e6 * tb.mean():.0f} us (B/A {tb.mean() / ta.mean():.3f}); "
        f"p99 A {1e3 * np.percentile(ta, 99):.2f} ms, B {1e3 * np.percentile(tb, 99):.2f} ms; "
        f"max A {1e3 * ta.max():.1f} ms, B {1e3 * tb.max():.1f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
