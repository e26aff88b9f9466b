"""The peer table of issue #17: every contender in its own closed loop on the nominal tank, interleaved.

Each contender runs the paper's schedule (``--steps`` samples of 5 s from the paper's
initial levels, the Table 3 references) on the Torricelli tank, one step of each in
turn (the order rotates), so a change of machine speed during the run moves all alike.
Each closed loop is compared with its group's reference (our OSQP LMPC for the linear
MPC group, our converged NLMPC for the nonlinear one): the largest |Δh| over the run is
printed beside the time, and it gates the comparison (:func:`check`).  A contender that
solves the same problem exactly must stay within :data:`SAME_LOOP_M` (1e-6 m) of the
reference; one that differs by design (another terminal cost, one QP per step, a looser
solver tolerance: :data:`BY_DESIGN` says which and why) within :data:`CLOSE_LOOP_M` (1e-3 m)
if it solves the same problem, and is marked.  A contender beyond its bound gets no ratio
("not comparable") and the script exits with status 1.  Timed: the contender's step only
(for ours ``controller.step``; for the bare loops the numbers written and the solve).

Figures: the median CPU time of the step (``time.thread_time``, which a loaded machine
disturbs far less than the wall time), the median wall time, and the ratio to our
default step of the group.  Contenders:

- ``lmpc`` (OSQP, sparse, soft state bounds: the default), ``lmpc-hard``, ``lmpc-daqp``;
- ``osqp-bare``: OSQP on the same sparse QP, the leanest Python loop (measured state into
  ``l, u``, the cached ``q`` of the reference, ``solve``);
- ``daqp-bare``: DAQP on the same condensed QP (``f`` and the bounds affine in the state,
  one matrix-vector product, DAQP's working set kept);
- ``tinympc`` (ADMM, its own LQR terminal cost: a different plan), ``cvxpy`` (the CVXPY
  formulation, OSQP, each step);
- ``ltv``, ``ltv-daqp``; ``nlmpc``, ``nlmpc-daqp``, ``rti``, ``rti-daqp``; ``nnmpc``;
- ``acados`` (SQP, Gauss-Newton, HPIPM; Cython wrapper, ``--acados-ctypes`` for ctypes;
  the terminal weight from dlyap at every step, as NLMPC), ``acados-rti``; ``casadi``
  (CasADi + Ipopt, tol 1e-10, warm-started).

Usage::

    OPENBLAS_NUM_THREADS=1 python benchmarks/peer_table.py --steps 2400 --json peers.json
    python benchmarks/peer_table.py --steps 600 --only lmpc,lmpc-daqp,daqp-bare,osqp-bare
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))

from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, SQPSettings
from convexmpc.control.condensed_qp import CondensedMPCQP
from convexmpc.control.terminal import dlyap_terminal
from convexmpc.sim.closed_loop import simulate
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from plants import QuadrupleTank

FloatArray = np.ndarray
Step = Callable[[FloatArray, FloatArray, FloatArray], FloatArray]

GROUPS = {
    "linear MPC (model at h0)": ["lmpc", "lmpc-hard", "lmpc-daqp", "osqp-bare", "daqp-bare", "tinympc", "cvxpy"],
    "LTV-MPC": ["ltv", "ltv-daqp"],
    "nonlinear MPC": ["nlmpc", "nlmpc-daqp", "rti", "rti-daqp", "acados", "acados-rti", "casadi"],
    "NN-MPC": ["nnmpc", "nnmpc-daqp"],
}
REFERENCE = {"linear MPC (model at h0)": "lmpc", "LTV-MPC": "ltv", "nonlinear MPC": "nlmpc", "NN-MPC": "nnmpc"}

#: Largest |Δh| (m) over the run for a contender that solves its group's problem exactly.
SAME_LOOP_M = 1e-6

#: Largest |Δh| (m) for a contender that solves the same problem less tightly by design.
CLOSE_LOOP_M = 1e-3

#: Contenders whose closed loop differs from the reference by design: (same problem?, why).
BY_DESIGN: dict[str, tuple[bool, str]] = {
    "tinympc": (False, "another problem (its own LQR terminal cost), and it stops at early iterates: for speed only"),
    "cvxpy": (True, "CVXPY's OSQP polishes with 3 refinement steps (ours: 10 at this size; 3 leave ~1e-5 in the plan)"),
    "rti": (True, "one QP per step (the real-time iteration)"),
    "rti-daqp": (True, "one QP per step (the real-time iteration)"),
    "acados": (True, "acados' SQP stops at its tolerance 1e-6 (HPIPM inside)"),
    "acados-rti": (True, "one QP per step (acados' real-time iteration)"),
}


def check(name: str, max_dh: float) -> tuple[bool, str]:
    """Whether ``name``'s closed loop, ``max_dh`` (m) from its group's reference, makes its time comparable, and why."""
    same, why = BY_DESIGN.get(name, (True, ""))
    if not why:
        ok = max_dh <= SAME_LOOP_M
        return ok, "same loop" if ok else f"NOT COMPARABLE: |Δh| {max_dh:.1e} m > {SAME_LOOP_M:.0e} m"
    if not same:
        return True, f"differs by design: {why}"
    ok = max_dh <= CLOSE_LOOP_M
    return ok, f"close by design: {why}" if ok else f"NOT COMPARABLE: |Δh| {max_dh:.1e} m > {CLOSE_LOOP_M:.0e} m ({why})"


def _ours(ctrl: Any) -> Step:
    return lambda x, xr, ur: ctrl.step(x, xr, ur).u


def _osqp_bare(plant: QuadrupleTank) -> Step:
    """OSQP on our sparse LMPC QP: the measured state into l and u, q per reference (cached), solve."""
    import osqp

    ctrl = LMPC(plant)
    qp = ctrl.qp
    data = qp.data()
    s = ctrl.settings.alone(ctrl.qp.layout.n)  # bare OSQP: our tolerances, no exact path, ADMM's full limit
    solver = osqp.OSQP()
    solver.setup(
        data.P, data.q, data.A, data.l, data.u,
        eps_abs=s.eps_abs, eps_rel=s.eps_rel, polishing=s.polishing, polish_refine_iter=s.polish_refine_iter,
        max_iter=s.max_iter, verbose=False, warm_starting=True,
    )  # fmt: skip
    nx = plant.nx
    l_, u_ = data.l.copy(), data.u.copy()
    lay = qp.layout
    i_u0 = lay.n_states
    cache: dict[bytes, FloatArray] = {}
    last = [b""]

    def step(x: FloatArray, xr: FloatArray, ur: FloatArray) -> FloatArray:
        key = xr.tobytes() + ur.tobytes()
        if key != last[0]:
            q = cache.get(key)
            if q is None:  # the controller writes q for this reference (once, outside the loop's work)
                ctrl.step(x, xr, ur)
                q = cache[key] = qp.data().q
            solver.update(q=q)
            last[0] = key
        l_[:nx] = x
        u_[:nx] = x
        solver.update(l=l_, u=u_)
        res = solver.solve()
        return np.clip(res.x[i_u0 : i_u0 + plant.nu], plant.u_min, plant.u_max)

    return step


def _daqp_bare(plant: QuadrupleTank) -> Step:
    """DAQP on our condensed LMPC QP: (f, bounds) = K x + d0(reference), solve, first input."""
    ctrl = LMPC(plant, backend="daqp")
    qp = ctrl.qp
    assert isinstance(qp, CondensedMPCQP)
    backend = qp._backend_d
    nv = qp.cond.nv
    K = qp._K.copy()
    cache: dict[bytes, FloatArray] = {}
    buf = np.empty(K.shape[0])
    nu = plant.nu

    def step(x: FloatArray, xr: FloatArray, ur: FloatArray) -> FloatArray:
        key = xr.tobytes() + ur.tobytes()
        d0 = cache.get(key)
        if d0 is None:
            ctrl.step(x, xr, ur)
            d0 = cache[key] = qp._d0.copy()
        np.dot(K, x, out=buf)
        np.add(buf, d0, out=buf)
        backend.update(f=buf[:nv], lower=buf[nv : 2 * nv + qp.cond.mg], upper=buf[2 * nv + qp.cond.mg :])
        v, _, _, _ = backend.solve()
        return np.clip(v[:nu], plant.u_min, plant.u_max)

    return step


def _tinympc(plant: QuadrupleTank) -> Step:
    import tinympc

    lm = LMPC(plant)
    lin, pr = lm.linear_model, lm.problem
    N = lm.horizon
    solver = tinympc.TinyMPC()
    solver.setup(
        lin.A, lin.B, pr.state_weight, pr.R, N + 1, rho=1.0, fdyn=lin.c.reshape(-1, 1),
        x_min=plant.x_min, x_max=plant.x_max, u_min=plant.u_min, u_max=plant.u_max,
        abs_pri_tol=1e-6, abs_dua_tol=1e-6, max_iter=500,
    )  # fmt: skip
    last = [b""]

    def step(x: FloatArray, xr: FloatArray, ur: FloatArray) -> FloatArray:
        key = xr.tobytes() + ur.tobytes()
        if key != last[0]:
            solver.set_x_ref(np.array(xr, dtype=float))
            solver.set_u_ref(np.array(ur, dtype=float))
            last[0] = key
        solver.set_x0(x)
        return np.clip(solver.solve()["controls"], plant.u_min, plant.u_max)

    return step


def _cvxpy(plant: QuadrupleTank) -> Step:
    from convexmpc.control.cvxpy_formulation import CvxpyMPC

    lm = LMPC(plant)
    lin = lm.linear_model
    ocp = CvxpyMPC(lm.problem)
    P = lm.terminal_weight

    def step(x: FloatArray, xr: FloatArray, ur: FloatArray) -> FloatArray:
        sol = ocp.solve(x, xr, ur, lin.A, lin.B, lin.c, P, solver="OSQP", eps_abs=1e-6, eps_rel=1e-6)
        return np.clip(sol.U[0], plant.u_min, plant.u_max)

    return step


def _acados(plant: QuadrupleTank, build_dir: Path, *, nonlinear: bool, cython: bool) -> Step:
    from peers.acados_ocp import AcadosMPC
    from peers.casadi_nmpc import rk4_step

    F = rk4_step(plant, plant.dt)
    ref = NLMPC(plant)
    N = ref.horizon
    pr = ref.problem
    ac = AcadosMPC(
        f"tank_{'sqp' if nonlinear else 'rti'}_{'cy' if cython else 'ct'}",
        plant.nx, plant.nu, N, plant.dt, lambda x, u: F(x, u),
        pr.state_weight, pr.R, np.eye(plant.nx), plant.x_min, plant.x_max, plant.u_min, plant.u_max,
        nonlinear=nonlinear, cython=cython, build_dir=build_dir, tol=1e-6,
    )  # fmt: skip
    Q = pr.state_weight
    last = [b""]
    first = [True]

    def step(x: FloatArray, xr: FloatArray, ur: FloatArray) -> FloatArray:
        key = xr.tobytes() + ur.tobytes()
        if key != last[0]:
            ac.set_references(xr, ur)
            last[0] = key
        # NLMPC's terminal weight: dlyap of the step's Jacobian at the state and the first guess input
        u_guess = np.clip(ur, plant.u_min, plant.u_max) if first[0] else np.asarray(ac.solver.get(1, "u"))
        first[0] = False
        A, _ = plant.jacobians(x, u_guess)
        ac.set_terminal_weight(dlyap_terminal(A, Q, q_definite=True))
        return np.clip(ac.step(x), plant.u_min, plant.u_max)

    step.acados = ac  # type: ignore[attr-defined]
    return step


def _casadi(plant: QuadrupleTank) -> Step:
    from peers.casadi_nmpc import CasadiNMPC

    c = CasadiNMPC(plant)
    return lambda x, xr, ur: c.step(x, xr, ur).u


def _makers(plant: QuadrupleTank, build_dir: Path, acados_cython: bool) -> dict[str, Callable[[], Step]]:
    def nn(**kw: Any) -> Step:
        from convexmpc.study.identify import load_shipped_model

        return _ours(NNMPC(load_shipped_model(), **kw))

    return {
        "lmpc": lambda: _ours(LMPC(plant)),
        "lmpc-hard": lambda: _ours(LMPC(plant, soft=None)),
        "lmpc-daqp": lambda: _ours(LMPC(plant, backend="daqp")),
        "osqp-bare": lambda: _osqp_bare(plant),
        "daqp-bare": lambda: _daqp_bare(plant),
        "tinympc": lambda: _tinympc(plant),
        "cvxpy": lambda: _cvxpy(plant),
        "ltv": lambda: _ours(LTVMPC(plant)),
        "ltv-daqp": lambda: _ours(LTVMPC(plant, backend="daqp")),
        "nlmpc": lambda: _ours(NLMPC(plant)),
        "nlmpc-daqp": lambda: _ours(NLMPC(plant, backend="daqp")),
        "rti": lambda: _ours(NLMPC(plant, sqp=SQPSettings.rti())),
        "rti-daqp": lambda: _ours(NLMPC(plant, sqp=SQPSettings.rti(), backend="daqp")),
        "nnmpc": lambda: nn(),
        "nnmpc-daqp": lambda: nn(backend="daqp"),
        "acados": lambda: _acados(plant, build_dir, nonlinear=True, cython=acados_cython),
        "acados-rti": lambda: _acados(plant, build_dir, nonlinear=False, cython=acados_cython),
        "casadi": lambda: _casadi(plant),
    }


def run(steps: int, only: list[str] | None, acados_cython: bool) -> dict[str, Any]:
    plant = QuadrupleTank()
    traj = simulate(plant, LMPC(plant), paper_schedule(plant), PAPER_X0)
    n = min(steps, len(traj.x_ref))
    x_refs, u_refs = traj.x_ref[:n], traj.u_ref[:n]
    names = [m for g in GROUPS.values() for m in g if only is None or m in only]
    runs: dict[str, dict[str, Any]] = {}
    out: dict[str, Any] = {"steps": n, "contenders": {}}
    with tempfile.TemporaryDirectory(prefix="convexmpc-acados-") as build:
        makers = _makers(plant, Path(build), acados_cython)
        for name in names:
            t0 = time.perf_counter()
            try:
                step = makers[name]()
            except Exception as exc:  # a missing peer is reported, not fatal
                out["contenders"][name] = {"error": f"{type(exc).__name__}: {exc}"[:300]}
                print(f"{name}: not built ({type(exc).__name__}: {str(exc)[:150]})", flush=True)
                continue
            runs[name] = {"step": step, "x": np.array(PAPER_X0, dtype=float), "X": [], "wall": [], "cpu": [], "c": []}
            runs[name]["build_s"] = time.perf_counter() - t0
        order = list(runs)
        for k in range(n):
            xr, ur = x_refs[k], u_refs[k]
            rot = k % len(order)
            for name in order[rot:] + order[:rot]:
                r = runs[name]
                if "stopped" in r:
                    continue
                x = r["x"]
                c0 = time.thread_time()
                t0 = time.perf_counter()
                try:
                    u = r["step"](x, xr, ur)
                except Exception as exc:
                    r["stopped"] = f"step {k}: {type(exc).__name__}: {exc}"[:300]
                    continue
                r["wall"].append(time.perf_counter() - t0)
                r["cpu"].append(time.thread_time() - c0)
                ac = getattr(r["step"], "acados", None)
                if ac is not None:
                    ac.read_stats()
                    r["c"].append(ac.last_c_time)
                r["X"].append(x)
                r["x"] = plant.step(x, u)
    for group, members in GROUPS.items():
        ref = runs.get(REFERENCE[group])
        ref_X = np.array(ref["X"]) if ref else None
        ref_cpu = float(np.median(ref["cpu"])) if ref and ref["cpu"] else None
        for name in members:
            if name not in runs:
                continue
            r = runs[name]
            X = np.array(r["X"])
            rec: dict[str, Any] = {"group": group, "build_s": r["build_s"], "steps": len(r["cpu"])}
            if r["cpu"]:
                rec["cpu_median_us"] = float(np.median(r["cpu"]) * 1e6)
                rec["cpu_p95_us"] = float(np.percentile(r["cpu"], 95) * 1e6)
                rec["wall_median_us"] = float(np.median(r["wall"]) * 1e6)
                if ref_cpu:
                    rec["vs_ours"] = float(np.median(r["cpu"])) / ref_cpu
            if r["c"]:
                rec["c_time_median_us"] = float(np.median(r["c"]) * 1e6)
            if ref_X is not None and len(X):
                m = min(len(X), len(ref_X))
                rec["max_dh_vs_ours_m"] = float(np.abs(X[:m] - ref_X[:m]).max())
                rec["comparable"], rec["check"] = check(name, rec["max_dh_vs_ours_m"])
                if "stopped" in r:  # a loop cut short is compared on its first steps only
                    rec["comparable"], rec["check"] = False, f"NOT COMPARABLE: stopped after {len(X)} steps"
                if not rec["comparable"]:
                    rec.pop("vs_ours", None)
            if "stopped" in r:
                rec["stopped"] = r["stopped"]
            out["contenders"][name] = rec
    return out


def table(out: dict[str, Any]) -> str:
    lines = [
        "| contender | median CPU µs | median wall µs | vs our step | max abs Δh vs ours (m) | note |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for group, members in GROUPS.items():
        lines.append(f"| **{group}** | | | | | |")
        for name in members:
            rec = out["contenders"].get(name)
            if rec is None:
                continue
            if "error" in rec:
                lines.append(f"| {name} | - | - | - | - | not built: {rec['error'][:60]} |")
                continue
            note = f"C time {rec['c_time_median_us']:.0f} µs" if "c_time_median_us" in rec else ""
            comparable, why = check(name, rec["max_dh_vs_ours_m"]) if "max_dh_vs_ours_m" in rec else (True, "same loop")
            if "stopped" in rec:
                comparable = False
            if why != "same loop":
                note = f"{note}; {why}" if note else why
            if "stopped" in rec:
                note += f" stopped: {rec['stopped'][:60]}"
            ratio = f"{rec['vs_ours']:.2f}" if comparable and "vs_ours" in rec else "n/c"
            lines.append(
                f"| {name} | {rec.get('cpu_median_us', float('nan')):.0f} | {rec.get('wall_median_us', float('nan')):.0f} | "
                f"{ratio} | {rec.get('max_dh_vs_ours_m', float('nan')):.1e} | {note} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=2400)
    ap.add_argument("--only", help="comma-separated contenders (default: all)")
    ap.add_argument("--acados-ctypes", action="store_true", help="acados through ctypes (no Cython build)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    only = None if not args.only else [s.strip() for s in args.only.split(",")]
    with threadpool_limits(1):
        out = run(args.steps, only, acados_cython=not args.acados_ctypes)
    print(table(out))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    failed = [n for n, rec in out["contenders"].items() if rec.get("comparable") is False]
    if failed:
        print(f"not comparable (closed loop beyond its bound): {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
