"""How the step cost grows (issue #17, item 7): linear MPC on random stable systems, peers in the same run.

For each size (``nx`` states, ``nu = nx/2`` inputs, horizon ``N``) a random stable system
(spectral radius 0.97, seed per size) runs ``--steps`` closed-loop steps from a state that
saturates the inputs, regulated to the origin with the default weights (``Q = I``,
``R = 0.01 I``, ``P`` from dlyap), inputs in [-1, 1], states in [-10, 10].  Contenders, each
in its own closed loop, stepped in turn (interleaved: a change of machine speed moves all):

- ``osqp``: our LMPC, sparse QP and OSQP (default settings, soft state bounds);
- ``osqp-nopolish``: the same without OSQP's polishing (ADMM to eps 1e-6); the settings
  study of item 6 adds ``osqp-hard`` (hard state bounds: half the variables),
  ``osqp-eps4`` (eps 1e-4, polished: the default), ``osqp-eps6`` (eps 1e-6 at every size) and
  ``osqp-lean`` (all three) and ``osqp-refine10`` (10 refinement steps of the polished
  solution at every size: the default below 1,000 variables, 3 above), ``osqp-norho``
  (``adaptive_rho=False``), ``bare-pair`` and ``bare-stage`` (the leanest OSQP loop on our QP and
  on its variant with one slack per stage, :func:`_bare`) with ``--contenders``;
- ``daqp``: our LMPC, condensed QP and DAQP (``backend="daqp"``);
- ``cvxpy``: the same problem in CVXPY (A, B constants, ``x_0`` a Parameter, DPP) solved
  by OSQP every step (CVXPY's OSQP settings), the time of ``problem.solve``;
- ``acados``: the OCP in acados (HPIPM, partial condensing, one QP per step), ctypes
  wrapper; its own C time is reported beside the wall time.

Each contender's closed loop is compared with ``osqp``'s (max |Δx| over the run) and the
plan error of its first step against a tight Clarabel solve of the oracle.  Output: a
table of medians per size, the ratios, and with ``--figure`` a log-log plot of the step
time against the number of QP variables.

Usage::

    python benchmarks/scaling_study.py lmpc --json scaling.json --figure benchmarks/figures/scaling_lmpc.png
    python benchmarks/scaling_study.py lmpc --sizes 4x5,20x50 --steps 20 --contenders osqp,daqp,cvxpy
    python benchmarks/scaling_study.py nmpc --masses 3,4,6,8,10 --json chain.json --figure benchmarks/figures/scaling_nmpc.png
    python benchmarks/scaling_study.py plot scaling.json --figure benchmarks/figures/scaling_lmpc.png
    python benchmarks/scaling_study.py table scaling.json

Run with ``OPENBLAS_NUM_THREADS=1`` (the script also limits BLAS with threadpoolctl).
"""

from __future__ import annotations

import argparse
import itertools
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

from convexmpc import LMPC
from convexmpc.qp.osqp_backend import OSQPSettings

FloatArray = np.ndarray

#: the figure the tables and plots show: the median CPU time of the step (``time.thread_time``),
#: which a loaded machine disturbs far less than the wall time (also recorded, ``median_us``)
METRIC = "cpu_median_us"

#: the dense condensed form is skipped above this many inputs over the horizon (its setup
#: took 66 s at nx = 20, N = 100: 1,000 inputs)
DAQP_MAX_INPUTS = 500

DEFAULT_SIZES = [(nx, N) for nx in (4, 10, 20, 50) for N in (5, 20, 50, 100)]


class LinearSystem:
    """``x+ = A x + B u`` behind the Model protocol (affine: LMPC uses it as it is)."""

    affine = True

    def __init__(self, A: FloatArray, B: FloatArray, x_bound: float = 10.0, u_bound: float = 1.0) -> None:
        self.A, self.B = A, B
        self.nx, self.nu = B.shape
        self.dt = 1.0
        self.x_min, self.x_max = np.full(self.nx, -x_bound), np.full(self.nx, x_bound)
        self.u_min, self.u_max = np.full(self.nu, -u_bound), np.full(self.nu, u_bound)
        self.nominal_state = np.zeros(self.nx)

    def step(self, x: FloatArray, u: FloatArray) -> FloatArray:
        return np.asarray(np.asarray(x) @ self.A.T + np.asarray(u) @ self.B.T)

    def jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        lead = np.shape(x)[:-1]
        if not lead:
            return self.A, self.B
        return np.broadcast_to(self.A, (*lead, self.nx, self.nx)), np.broadcast_to(self.B, (*lead, self.nx, self.nu))


def random_system(nx: int, seed: int) -> tuple[LinearSystem, FloatArray]:
    """A random stable system (spectral radius 0.97) and a start that saturates its inputs."""
    rng = np.random.default_rng(seed)
    nu = max(1, nx // 2)
    M = rng.standard_normal((nx, nx))
    A = 0.97 * M / np.abs(np.linalg.eigvals(M)).max()
    B = rng.standard_normal((nx, nu)) / np.sqrt(nx)
    x0 = rng.uniform(-4.0, 4.0, nx)
    return LinearSystem(A, B), x0


# ---- contenders: name -> factory(model, N, build_dir) -> (step(x) -> u, extra stats or None) ----
Step = Callable[[FloatArray], FloatArray]


def _ours(**options: Any) -> Callable[..., Any]:
    def make(model: LinearSystem, N: int, build_dir: Path) -> Any:
        ctrl = LMPC(model, N, **options)
        xr, ur = np.zeros(model.nx), np.zeros(model.nu)

        def step(x: FloatArray) -> FloatArray:
            return ctrl.step(x, xr, ur).u

        return step, ctrl

    return make


def _cvxpy(model: LinearSystem, N: int, build_dir: Path) -> Any:
    import cvxpy as cp

    ref = LMPC(model, N)  # for the weights and the terminal weight
    pr = ref.problem
    nx, nu = model.nx, model.nu
    X, U = cp.Variable((N + 1, nx)), cp.Variable((N, nu))
    x0 = cp.Parameter(nx)
    Lq, Lr, Lp = (np.linalg.cholesky(M) for M in (pr.state_weight, pr.R, ref.terminal_weight))
    cost = cp.sum_squares(X[:N] @ Lq) + cp.sum_squares(U @ Lr) + cp.sum_squares(X[N] @ Lp)
    cons = [
        X[0] == x0,
        X[1:] == X[:-1] @ model.A.T + U @ model.B.T,
        U >= model.u_min,
        U <= model.u_max,
        X[1:] >= model.x_min,
        X[1:] <= model.x_max,
    ]
    prob = cp.Problem(cp.Minimize(cost), cons)

    def step(x: FloatArray) -> FloatArray:
        x0.value = x
        prob.solve(solver="OSQP", warm_start=True)
        return np.clip(np.asarray(U.value[0]), model.u_min, model.u_max)

    return step, None


def _acados(model: LinearSystem, N: int, build_dir: Path) -> Any:
    import casadi as ca
    from peers.acados_ocp import AcadosMPC

    ref = LMPC(model, N)
    pr = ref.problem
    A, B = ca.DM(model.A), ca.DM(model.B)
    ac = AcadosMPC(
        f"lin_{model.nx}_{N}",
        model.nx,
        model.nu,
        N,
        model.dt,
        lambda x, u: ca.mtimes(A, x) + ca.mtimes(B, u),
        pr.state_weight,
        pr.R,
        ref.terminal_weight,
        model.x_min,
        model.x_max,
        model.u_min,
        model.u_max,
        build_dir=build_dir,
    )
    return ac.step, ac


def _bare(kind: str) -> Callable[..., Any]:
    """Bare OSQP (our settings for the size) on our soft-bounded QP (``"pair"``) or its one-slack-per-stage variant (``"stage"``).

    ``"pair"`` is the QP our LMPC writes, solved in the leanest loop (the measured state into
    the first rows, solve): the formulation's cost without our Python.  ``"stage"`` replaces
    the ``N nx`` slacks of the state bounds (one per state and stage, each in its bound's
    two rows) by ``N``, one per stage shared by the stage's state bounds: the columns are
    summed, so is the penalty (``l1`` and ``quadratic`` of the stage are the sums over its
    states, which keeps the penalty exact), and the ``N nx`` rows ``s >= 0`` become ``N``.
    Where no state bound is violated both have the same solution; the variant has fewer
    variables and rows.
    """

    def make(model: LinearSystem, N: int, build_dir: Path) -> Any:
        import osqp
        import scipy.sparse as sp

        ctrl = LMPC(model, N)
        ctrl.step(np.zeros(model.nx), np.zeros(model.nx), np.zeros(model.nu))  # references and terminal weight written
        qp, nx = ctrl.qp, model.nx
        d, lay = qp.data(), qp.layout
        P, q, A, lo, hi = d.P.tocsc(), d.q, d.A.tocsc(), d.l, d.u
        nz = lay.n - lay.n_slack
        if kind == "stage":
            ns = lay.n_slack  # N nx state slacks (the study's problem has no soft rows)
            M = sp.kron(sp.eye(N), np.ones((nx, 1)), format="csc")  # (N nx, N): slack (k, i) -> s_k
            T = sp.block_diag([sp.eye(nz), M], format="csc")
            P = sp.triu(T.T @ (P + sp.triu(P, 1).T) @ T, format="csc")
            q = T.T @ q
            keep = np.ones(A.shape[0], dtype=bool)
            s_rows = nx + N * nx + nz + np.arange(ns)  # the rows s >= 0 of the identity block
            keep[s_rows] = False
            A_new = sp.vstack([(A @ T)[np.flatnonzero(keep)], sp.hstack([sp.csc_matrix((N, nz)), sp.eye(N)])], format="csc")
            lo = np.concatenate([lo[keep], np.zeros(N)])
            hi = np.concatenate([hi[keep], np.full(N, np.inf)])
            A = A_new
        st = ctrl.settings.alone(P.shape[0])  # bare OSQP: our tolerances, no exact path, ADMM's full limit
        opts = st.to_osqp(P.shape[0])
        solver = osqp.OSQP()
        solver.setup(P, q, A, np.maximum(lo, -1e30), np.minimum(hi, 1e30), **opts)
        lo, hi = np.maximum(lo, -1e30), np.minimum(hi, 1e30)
        i_u0 = lay.n_states
        nu = model.nu

        def step(x: FloatArray) -> FloatArray:
            lo[:nx] = x
            hi[:nx] = x
            solver.update(l=lo, u=hi)
            res = solver.solve()
            return np.clip(res.x[i_u0 : i_u0 + nu], model.u_min, model.u_max)

        return step, None

    return make


CONTENDERS: dict[str, Callable[..., Any]] = {
    "osqp": _ours(),
    "osqp-lean": _ours(soft=None, settings=OSQPSettings(eps_abs=1e-4, eps_rel=1e-4, polishing=False, refine=False)),
    "osqp-hard": _ours(soft=None),
    "osqp-nopolish": _ours(settings=OSQPSettings(polishing=False)),
    "osqp-eps4": _ours(settings=OSQPSettings(eps_abs=1e-4, eps_rel=1e-4)),
    "osqp-eps6": _ours(settings=OSQPSettings(eps_abs=1e-6, eps_rel=1e-6)),  # the tolerance without polishing
    "osqp-refine10": _ours(settings=OSQPSettings(polish_refine_iter=10)),  # the default below 1,000 variables
    "osqp-norho": _ours(settings=OSQPSettings(adaptive_rho=False)),
    "bare-pair": _bare("pair"),
    "bare-stage": _bare("stage"),
    "daqp": _ours(backend="daqp"),
    "cvxpy": _cvxpy,
    "acados": _acados,
}
DEFAULT_CONTENDERS = ["osqp", "osqp-nopolish", "daqp", "cvxpy", "acados"]


def _oracle_plan(model: LinearSystem, N: int, x: FloatArray) -> FloatArray:
    """U of the default problem (soft bounds) from ``x`` by CVXPY/Clarabel at tight tolerances."""
    from convexmpc.control.cvxpy_formulation import CvxpyMPC

    ref = LMPC(model, N)
    lin = ref.linear_model
    sol = CvxpyMPC(ref.problem).solve(x, np.zeros(model.nx), np.zeros(model.nu), lin.A, lin.B, lin.c, ref.terminal_weight)
    return np.asarray(sol.U)


def run_size(nx: int, N: int, steps: int, names: list[str], build_dir: Path, budget_s: float) -> dict[str, Any]:
    """One size: every contender built, then ``steps`` interleaved closed-loop steps."""
    model, x0 = random_system(nx, seed=1000 * nx + N)
    out: dict[str, Any] = {"nx": nx, "nu": model.nu, "N": N, "n_qp_vars": N * (nx + model.nu) + nx, "contenders": {}}
    runners: dict[str, Any] = {}
    for name in names:
        if name == "daqp" and N * model.nu > DAQP_MAX_INPUTS:
            out["contenders"][name] = {
                "error": f"skipped: N nu = {N * model.nu} > {DAQP_MAX_INPUTS} (dense condensed QP too large)"
            }
            continue
        t0 = time.perf_counter()
        try:
            step, obj = CONTENDERS[name](model, N, build_dir)
        except Exception as exc:  # a peer that cannot be built here is reported, not fatal
            out["contenders"][name] = {"error": f"{type(exc).__name__}: {exc}"[:300]}
            print(f"  {name}: not built ({type(exc).__name__}: {str(exc)[:120]})", flush=True)
            continue
        build = time.perf_counter() - t0
        runners[name] = {"step": step, "obj": obj, "x": x0.copy(), "X": [x0.copy()], "build_s": build}
        runners[name].update(t=[], cpu=[], c=[])
    order = list(runners)
    for k in range(steps):
        live = [n for n in order if n in runners and not runners[n].get("stopped")]
        if not live:
            break
        for name in live[k % len(live) :] + live[: k % len(live)]:  # rotate who goes first
            r = runners[name]
            c0 = time.thread_time()
            t0 = time.perf_counter()
            try:
                u = r["step"](r["x"])
            except Exception as exc:
                r["stopped"] = f"step {k}: {type(exc).__name__}: {exc}"[:300]
                continue
            r["t"].append(time.perf_counter() - t0)
            r["cpu"].append(time.thread_time() - c0)
            if hasattr(r["obj"], "read_stats"):
                r["obj"].read_stats()
                r["c"].append(r["obj"].last_c_time)
            if k == 0:
                r["u0"] = np.array(u)
            r["x"] = model.step(r["x"], u)
            r["X"].append(r["x"].copy())
            if sum(r["t"]) > budget_s and len(r["t"]) >= 3:
                r["stopped"] = f"time budget {budget_s:.0f} s after {len(r['t'])} steps"
    ref_X = np.array(runners["osqp"]["X"]) if "osqp" in runners else None
    try:
        u_oracle = _oracle_plan(model, N, x0)[0]
    except Exception:  # pragma: no cover - the oracle is optional here
        u_oracle = None
    for name, r in runners.items():
        t = np.asarray(r["t"])
        X = np.array(r["X"])
        rec: dict[str, Any] = {
            "build_s": r["build_s"],
            "steps": int(t.size),
            "median_us": float(np.median(t) * 1e6) if t.size else None,
            "p95_us": float(np.percentile(t, 95) * 1e6) if t.size else None,
            "cpu_median_us": float(np.median(r["cpu"]) * 1e6) if t.size else None,
        }
        if r["c"]:
            rec["c_time_median_us"] = float(np.median(r["c"]) * 1e6)
        if ref_X is not None:
            n = min(len(X), len(ref_X))
            rec["max_dx_vs_osqp"] = float(np.abs(X[:n] - ref_X[:n]).max())
        if u_oracle is not None and "u0" in r:
            rec["u0_error_vs_oracle"] = float(np.abs(r["u0"] - u_oracle).max())
        if r.get("stopped"):
            rec["stopped"] = r["stopped"]
        out["contenders"][name] = rec
    return out


def _table(results: list[dict[str, Any]], names: list[str]) -> str:
    head = "| nx | nu | N | QP vars | " + " | ".join(f"{n} µs" for n in names) + " | cvxpy / best ours | best ours / acados |"
    lines = [head, "|" + "---:|" * (4 + len(names) + 2)]
    for res in results:
        c = res["contenders"]

        def med(n: str, c: dict[str, Any] = c) -> float | None:
            return c.get(n, {}).get(METRIC)

        cells = []
        for n in names:
            m = med(n)
            extra = ""
            if n == "acados" and "c_time_median_us" in c.get(n, {}):
                extra = f" (C {c[n]['c_time_median_us']:.0f})"
            cells.append("-" if m is None else f"{m:.0f}{extra}")
        ours = [m for m in (med("osqp"), med("daqp")) if m is not None]
        best = min(ours) if ours else None
        cv, ac = med("cvxpy"), med("acados")
        r1 = f"{cv / best:.1f}x" if best and cv else "-"
        r2 = f"{best / ac:.2f}x" if best and ac else "-"
        size = f"| {res['nx']} | {res['nu']} | {res['N']} | {res['n_qp_vars']} | "
        lines.append(size + " | ".join(cells) + f" | {r1} | {r2} |")
    cross = []
    for nx in sorted({r["nx"] for r in results}):
        c = crossover([r for r in results if r["nx"] == nx])
        cross.append(f"nx = {nx}: " + ("-" if c is None else f"N ≈ {c:.0f} (N nu ≈ {c * max(1, nx // 2):.0f})"))
    lines.append("")
    lines.append("Condensed (daqp) = sparse (osqp) at " + "; ".join(cross))
    return "\n".join(lines)


def crossover(group: list[dict[str, Any]], dense: str = "daqp", sparse: str = "osqp") -> float | None:
    """The horizon where the condensed form's step time meets the sparse one's, for one ``nx`` (log-log interpolation).

    None when one form is faster at every horizon measured (or a form is missing).
    """
    pts = {}
    for r in group:
        d, o = r["contenders"].get(dense, {}).get(METRIC), r["contenders"].get(sparse, {}).get(METRIC)
        if d is not None and o is not None:
            pts[r["N"]] = float(np.log(d / o))
    hs = sorted(pts)
    for a, b in itertools.pairwise(hs):
        if pts[a] < 0.0 <= pts[b]:
            t = -pts[a] / (pts[b] - pts[a])
            return float(np.exp(np.log(a) + t * (np.log(b) - np.log(a))))
    return None


def plot(results: list[dict[str, Any]], names: list[str], path: Path, title: str, xkey: str = "n_qp_vars") -> None:
    """Log-log step time against the size: for LMPC one panel per ``nx`` against ``N``; for NMPC against ``nx``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = dict(zip(names, "os^vDx*+<>", strict=False))
    if xkey == "n_qp_vars":
        panels = sorted({r["nx"] for r in results})
        groups = [([r for r in results if r["nx"] == nx], f"nx = {nx}, nu = {max(1, nx // 2)}") for nx in panels]
        key, label = "N", "horizon N"
    else:
        groups, key, label = [(results, "")], xkey, "states nx"
    cols = min(len(groups), 2)
    rows = (len(groups) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 4.2 * rows), squeeze=False)
    for ax, (group, sub) in zip(axes.ravel(), groups, strict=False):
        for n in names:
            pts = sorted(
                (r[key], r["contenders"][n][METRIC]) for r in group if r["contenders"].get(n, {}).get(METRIC) is not None
            )
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.loglog(xs, ys, marker=markers.get(n, "o"), linestyle="-", label=n)
        if xkey == "n_qp_vars":
            cross = crossover(group)
            if cross is not None:
                ax.axvline(cross, color="gray", linestyle=":", linewidth=1.0)
                ax.annotate(f"condensed = sparse\nN ≈ {cross:.0f}", (cross, ax.get_ylim()[1]), fontsize=7,
                            ha="center", va="top", color="gray")  # fmt: skip
        ax.set_xlabel(label)
        ax.set_ylabel("median step CPU time (µs)")
        ax.set_title(sub)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for ax in axes.ravel()[len(groups) :]:
        ax.set_visible(False)
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    print(f"figure: {path}")


def _parse_sizes(text: str | None) -> list[tuple[int, int]]:
    if not text:
        return DEFAULT_SIZES
    return [(int(a), int(b)) for a, b in (s.split("x") for s in text.split(","))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("lmpc", help="linear MPC on random stable systems")
    p.add_argument("--sizes", help="nx x N list, e.g. 4x5,10x20 (default: nx in 4,10,20,50 times N in 5,20,50,100)")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--contenders", default=",".join(DEFAULT_CONTENDERS), help=f"of {', '.join(CONTENDERS)}")
    p.add_argument("--budget", type=float, default=20.0, help="seconds of stepping per contender and size before it stops")
    p.add_argument("--json", type=Path)
    p.add_argument("--figure", type=Path)
    q = sub.add_parser("nmpc", help="nonlinear MPC on the chain of masses")
    q.add_argument("--masses", default="3,4,6,8,10")
    q.add_argument("--N", type=int, default=20)
    q.add_argument("--steps", type=int, default=30)
    q.add_argument("--contenders", default="nlmpc,nlmpc-daqp,rti,acados,acados-rti,casadi")
    q.add_argument("--budget", type=float, default=30.0)
    q.add_argument("--json", type=Path)
    q.add_argument("--figure", type=Path)
    r = sub.add_parser("plot", help="redraw a figure from a JSON of lmpc or nmpc")
    r.add_argument("json_in", type=Path)
    r.add_argument("--figure", type=Path, required=True)
    t = sub.add_parser("table", help="print the markdown table of a JSON of lmpc or nmpc")
    t.add_argument("json_in", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "table":
        data = json.loads(args.json_in.read_text())
        if data.get("xkey") == "nx":
            from chain_mass import _table as chain_table

            print(chain_table(data["results"], data["contenders"]))
        else:
            print(_table(data["results"], data["contenders"]))
        return 0
    if args.cmd == "plot":
        data = json.loads(args.json_in.read_text())
        names = data["contenders"]
        plot(data["results"], names, args.figure, data.get("title", ""), data.get("xkey", "n_qp_vars"))
        return 0
    if args.cmd == "nmpc":
        from chain_mass import run_chain_study

        return run_chain_study(args)
    names = [n.strip() for n in args.contenders.split(",") if n.strip()]
    unknown = [n for n in names if n not in CONTENDERS]
    if unknown:
        ap.error(f"unknown contenders {unknown}; expected some of {list(CONTENDERS)}")
    results = []
    title = "LMPC step time, random stable systems (nu = nx/2), interleaved"
    with tempfile.TemporaryDirectory(prefix="convexmpc-acados-") as build, threadpool_limits(1):
        for nx, N in _parse_sizes(args.sizes):
            print(f"nx={nx} N={N}", flush=True)
            res = run_size(nx, N, args.steps, names, Path(build), args.budget)
            for n, rec in res["contenders"].items():
                print(f"  {n}: {json.dumps(rec)}", flush=True)
            results.append(res)
            if args.json:  # after every size, so an interrupted run keeps what it measured
                args.json.write_text(json.dumps({"title": title, "contenders": names, "results": results}, indent=1))
    print()
    print(_table(results, names))
    if args.json:
        args.json.write_text(json.dumps({"title": title, "contenders": names, "results": results}, indent=1))
    if args.figure:
        plot(results, names, args.figure, title)
    return 0


if __name__ == "__main__":
    sys.exit(main())
