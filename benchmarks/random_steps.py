"""A long robustness run: random states (inside and outside the bounds), references and
warm/cold starts for the four controllers; counts exceptions and out-of-bounds inputs.

Usage: ``python benchmarks/random_steps.py [steps_per_controller] [--offset-free]`` (default 2500 ->
10,000 steps).  ``--offset-free`` runs ``OffsetFreeMPC`` around LMPC, LTV-MPC and NLMPC
instead, with the set-point and the L1 targets: the random states are then measurements,
a jump at every step for the filter.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, OffsetFreeMPC
from convexmpc.study.identify import load_shipped_model
from plants import QuadrupleTank


def main(n: int, offset_free: bool = False) -> int:
    model = QuadrupleTank()
    if offset_free:
        ctrls: dict[str, object] = {
            f"{name}+{tag}": OffsetFreeMPC(make(model), target=target, controlled=(0, 1))
            for name, make in (("LMPC", LMPC), ("LTV-MPC", LTVMPC), ("NLMPC", NLMPC))
            for tag, target in (("OF", "setpoints"), ("OF-L1", "references-l1"))
        }
    else:
        ctrls = {"LMPC": LMPC(model), "LTV-MPC": LTVMPC(model), "NLMPC": NLMPC(model), "NN-MPC": NNMPC(load_shipped_model())}
    rng = np.random.default_rng(2026)
    bad = 0
    for name, ctrl in ctrls.items():
        counts: dict[str, int] = {}
        t0 = time.perf_counter()
        for _ in range(n):
            if rng.random() < 0.2:
                ctrl.reset()  # type: ignore[attr-defined]
            x = rng.uniform(0.0, 1.6, 4)
            while True:
                try:
                    x_ref, u_ref = model.steady_state(*rng.uniform(0.25, 1.0, 2))
                    break
                except ValueError:
                    continue
            try:
                sol = ctrl.step(x, x_ref, u_ref)  # type: ignore[attr-defined]
            except Exception as exc:
                counts[f"exception {type(exc).__name__}"] = counts.get(f"exception {type(exc).__name__}", 0) + 1
                bad += 1
                continue
            ok = np.isfinite(sol.u).all() and (sol.u >= model.u_min).all() and (sol.u <= model.u_max).all()
            if not ok:
                bad += 1
                counts["bad input"] = counts.get("bad input", 0) + 1
            counts[str(sol.status)] = counts.get(str(sol.status), 0) + 1
        print(f"{name:<14} {n} steps in {time.perf_counter() - t0:.1f} s: {dict(sorted(counts.items()))}", flush=True)
    print(f"total {n * len(ctrls)} steps, {bad} exceptions or out-of-bounds inputs")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    with threadpool_limits(1):  # as the benchmarks and the CLI: small solves, one BLAS thread
        args = [a for a in sys.argv[1:] if a != "--offset-free"]
        sys.exit(main(int(args[0]) if args else 2500, "--offset-free" in sys.argv[1:]))
