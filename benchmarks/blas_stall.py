"""No BLAS surprises (issue #17, item 3): a user's own loop, no environment variable set, quiet and beside a busy core.

Runs, each in a fresh interpreter whose environment has no ``OPENBLAS_NUM_THREADS``,
``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS`` (so OpenBLAS starts one thread per core):
``--steps`` steps of LTV-MPC, LMPC (OSQP and DAQP), NLMPC and NN-MPC on the recorded
states of the paper's closed loop, timed one by one (wall time), and the same parts alone: ``scipy.linalg.expm`` of the 6x6 ZOH
block, ``np.linalg.solve`` and ``np.linalg.eigvals`` of a 4x4, ``cholesky`` and a
matrix product.  Each is measured twice: alone, then with a CPU-bound process beside
it (``--busy N`` processes spinning in Python), and as a reference with
``OPENBLAS_NUM_THREADS=1``.  The figure that matters is the ratio of the busy median to
the quiet one.

Usage::

    python benchmarks/blas_stall.py --steps 400 --busy 1 --repeat 5
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

CHILD = r"""
import json, sys, time
import numpy as np, scipy.linalg
from convexmpc import LTVMPC
from convexmpc.sim.closed_loop import simulate
from convexmpc import LMPC
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from plants import QuadrupleTank
steps = int(sys.argv[1])
plant = QuadrupleTank()
traj = simulate(plant, LMPC(plant), paper_schedule(plant), PAPER_X0)
from convexmpc import NLMPC, NNMPC
from convexmpc.study.identify import load_shipped_model
out = {}
controllers = {
    "ltv_step": LTVMPC(plant),
    "lmpc_step": LMPC(plant),
    "lmpc_daqp_step": LMPC(plant, backend="daqp"),
    "nlmpc_step": NLMPC(plant),
    "nnmpc_step": NNMPC(load_shipped_model()),
}
for name, ctrl in controllers.items():
    t = []
    for k in range(steps):
        i = k % (len(traj.x) - 1)
        t0 = time.perf_counter()
        ctrl.step(traj.x[i], traj.x_ref[i], traj.u_ref[i])
        t.append(time.perf_counter() - t0)
    out[name] = float(np.median(t) * 1e6)
rng = np.random.default_rng(0)
M6, M4 = rng.standard_normal((6, 6)) * 0.01, rng.standard_normal((4, 4)) + 4 * np.eye(4)
b = rng.standard_normal(4)
S4 = M4 @ M4.T
parts = {
    "scipy_expm_6x6": lambda: scipy.linalg.expm(M6),
    "solve_4x4": lambda: np.linalg.solve(M4, b),
    "eigvals_4x4": lambda: np.linalg.eigvals(M4),
    "cholesky_4x4": lambda: np.linalg.cholesky(S4),
    "matmul_4x4": lambda: M4 @ M4,
}
for name, f in parts.items():
    tt = []
    for _ in range(max(200, steps // 2)):
        t0 = time.perf_counter(); f(); tt.append(time.perf_counter() - t0)
    out[name] = float(np.median(tt) * 1e6)
print(json.dumps(out))
"""


def _child(steps: int, threads_one: bool) -> dict[str, float]:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if threads_one:
        env["OPENBLAS_NUM_THREADS"] = "1"
    res = subprocess.run([sys.executable, "-c", CHILD, str(steps)], env=env, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--busy", type=int, default=1, help="CPU-bound processes beside the measured one")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the four runs (quiet and busy alternate)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    rounds: list[dict[str, dict[str, float]]] = []
    for _ in range(args.repeat):
        rows: dict[str, dict[str, float]] = {}
        for label, one in (("no variable", False), ("OPENBLAS_NUM_THREADS=1", True)):
            rows[f"{label}, quiet"] = _child(args.steps, one)
            spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
            try:
                time.sleep(0.5)
                rows[f"{label}, busy"] = _child(args.steps, one)
            finally:
                for p in spinners:
                    p.kill()
                    p.wait()
        rounds.append(rows)
    names = list(next(iter(rounds[0].values())))
    steps = [n for n in names if n.endswith("_step")]
    # the machine's speed drifts by up to 2x between runs: the medians over the rounds, and each round's ratio
    med = {label: {n: float(np.median([r[label][n] for r in rounds])) for n in names} for label in rounds[0]}
    print("| run (median over rounds) | " + " | ".join(f"{n} µs" for n in names) + " |")
    print("|---|" + "---:|" * len(names))
    for label, r in med.items():
        print(f"| {label} | " + " | ".join(f"{r[n]:.1f}" for n in names) + " |")
    for label in ("no variable", "OPENBLAS_NUM_THREADS=1"):
        per = {n: [r[f"{label}, busy"][n] / r[f"{label}, quiet"][n] for r in rounds] for n in steps}
        text = ", ".join(
            f"{n.removesuffix('_step')} {np.median(v):.2f}x ({' '.join(f'{x:.2f}' for x in v)})" for n, v in per.items()
        )
        print(f"{label}: busy / quiet step, median over rounds (each round): {text}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rounds": rounds, "median": med}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
