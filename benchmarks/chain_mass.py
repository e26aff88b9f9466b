"""The chain of masses (the acados/CasADi NMPC example) and the NMPC part of the scaling study.

``M`` masses in 3-D joined by springs: the first fixed at the origin, the last moved by its
velocity (the input, 3 components in [-1, 1] m/s), the ``M - 2`` between free.  State: the
positions of masses ``1..M-1`` and the velocities of ``1..M-2``, so ``nx = 6 M - 9``
(9 for 3 masses, 51 for 10).  Spring force ``D (1 - L / |d|) d`` along ``d = p_{j+1} - p_j``,
mass ``m``, gravity; the example's values ``m = 0.033`` kg, ``D = 1`` N/m, ``L = 0.033`` m.
RK4 with two substeps per ``dt = 0.2`` s, written once in numpy (for NLMPC, with exact
Jacobians) and once in CasADi symbols (for acados and Ipopt).

The task: from the rest shape with the free end at (0.7, 0.3, -0.1) m, bring the chain to
the rest shape with the end at (1, 0, 0) m; cost ``Σ (x_k - x_r)'(x_k - x_r) + 0.01 |u_k|²``
plus ``(x_N - x_r)' P (x_N - x_r)``, ``P = 10 I`` fixed (the chain is not Schur stable: the
end is an integrator); no state bounds.  Contenders, each in its own closed loop, stepped in
turn: ``nlmpc`` (SQP, Gauss-Newton, OSQP, converged), ``nlmpc-daqp`` (the same on the
condensed form), ``rti`` (one QP per step), ``nlmpc-hard`` and ``rti-hard`` (``soft=None``:
the default soft state bounds add a slack per state and stage even where the bound is
infinite, as here, doubling the QP), ``acados`` (SQP to 1e-6, HPIPM, ctypes),
``acados-rti``, ``casadi`` (multiple shooting, Ipopt, warm-started).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize
from threadpoolctl import threadpool_limits

from convexmpc import NLMPC, SQPSettings
from convexmpc.model.rk4 import RK4Model

#: the tables' figure (see scaling_study.METRIC)
METRIC = "cpu_median_us"

FloatArray = np.ndarray

MASS, STIFFNESS, REST_LENGTH = 0.033, 1.0, 0.033
GRAVITY = np.array([0.0, 0.0, -9.81])
DT, SUBSTEPS = 0.2, 2


class Chain:
    """Right-hand side and Jacobians of the chain with ``M`` masses (batched over leading axes)."""

    def __init__(self, masses: int) -> None:
        if masses < 3:
            raise ValueError("masses: at least 3")
        self.M = masses
        self.nf = masses - 2  # free masses
        self.np_ = 3 * (masses - 1)  # positions (free masses and the end)
        self.nx = self.np_ + 3 * self.nf
        self.nu = 3

    def _positions(self, x: FloatArray) -> FloatArray:
        """``(..., M, 3)``: all positions, the fixed one at the origin first."""
        lead = x.shape[:-1]
        p = np.zeros((*lead, self.M, 3))
        p[..., 1:, :] = x[..., : self.np_].reshape(*lead, self.M - 1, 3)
        return p

    def rhs(self, x: FloatArray, u: FloatArray) -> FloatArray:
        x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
        p = self._positions(x)
        d = p[..., 1:, :] - p[..., :-1, :]  # (..., M-1, 3): springs
        r = np.linalg.norm(d, axis=-1, keepdims=True)
        F = STIFFNESS * (1.0 - REST_LENGTH / r) * d
        acc = (F[..., 1:, :] - F[..., :-1, :]) / MASS + GRAVITY  # free masses 1..M-2
        v = x[..., self.np_ :]
        out = np.empty_like(x)
        out[..., : 3 * self.nf] = v
        out[..., 3 * self.nf : self.np_] = u
        out[..., self.np_ :] = acc.reshape(*x.shape[:-1], 3 * self.nf)
        return out

    def jacobians(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.asarray(x, dtype=np.float64)
        lead = x.shape[:-1]
        nf, npos = self.nf, self.np_
        p = self._positions(x)
        d = p[..., 1:, :] - p[..., :-1, :]
        r = np.linalg.norm(d, axis=-1)[..., None, None]
        eye = np.eye(3)
        K = STIFFNESS * ((1.0 - REST_LENGTH / r) * eye + (REST_LENGTH / r**3) * (d[..., :, None] * d[..., None, :]))
        A = np.zeros((*lead, self.nx, self.nx))
        B = np.zeros((*lead, self.nx, 3))
        for i in range(nf):  # dp_i/dt = v_i
            A[..., 3 * i : 3 * i + 3, npos + 3 * i : npos + 3 * i + 3] = eye
        B[..., 3 * nf : npos, :] = eye  # the end's velocity is the input
        for i in range(1, self.M - 1):  # acceleration of free mass i (row block i-1 of the velocities)
            row = npos + 3 * (i - 1)
            Kr, Kl = K[..., i, :, :], K[..., i - 1, :, :]  # springs (i, i+1) and (i-1, i)
            A[..., row : row + 3, 3 * (i - 1) : 3 * i] += -(Kr + Kl) / MASS  # p_i (state block i-1)
            A[..., row : row + 3, 3 * i : 3 * i + 3] += Kr / MASS  # p_{i+1}
            if i >= 2:
                A[..., row : row + 3, 3 * (i - 2) : 3 * (i - 1)] += Kl / MASS  # p_{i-1}
        return A, B

    def rest(self, end: FloatArray) -> FloatArray:
        """The rest state with the end at ``end`` (free masses in equilibrium, at rest)."""
        end = np.asarray(end, dtype=np.float64)
        guess = np.outer(np.arange(1, self.M - 1) / (self.M - 1), end).reshape(-1)

        def residual(pf: FloatArray) -> FloatArray:
            x = np.concatenate([pf, end, np.zeros(3 * self.nf)])
            return self.rhs(x, np.zeros(3))[self.np_ :]

        sol = scipy.optimize.root(residual, guess, tol=1e-13)
        return np.concatenate([sol.x, end, np.zeros(3 * self.nf)])

    def model(self, nominal: FloatArray) -> RK4Model:
        inf = np.full(self.nx, np.inf)
        return RK4Model(
            self.rhs, self.jacobians, self.nx, 3, DT, -inf, inf, -np.ones(3), np.ones(3), substeps=SUBSTEPS, nominal_state=nominal
        )

    def casadi_step(self) -> Any:
        """``F(x, u)``: the same RK4 map in CasADi."""
        import casadi as ca

        x, u = ca.SX.sym("x", self.nx), ca.SX.sym("u", 3)

        def f(x: Any, u: Any) -> Any:
            pos = [ca.DM.zeros(3)] + [x[3 * j : 3 * j + 3] for j in range(self.M - 1)]
            F = []
            for j in range(self.M - 1):
                d = pos[j + 1] - pos[j]
                F.append(STIFFNESS * (1 - REST_LENGTH / ca.norm_2(d)) * d)
            acc = [(F[i] - F[i - 1]) / MASS + ca.DM(GRAVITY) for i in range(1, self.M - 1)]
            return ca.vertcat(x[self.np_ :], u, *acc)

        h = DT / SUBSTEPS
        xk = x
        for _ in range(SUBSTEPS):
            k1 = f(xk, u)
            k2 = f(xk + h / 2 * k1, u)
            k3 = f(xk + h / 2 * k2, u)
            k4 = f(xk + h * k3, u)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("F", [x, u], [xk])


class IpoptNMPC:
    """The chain's NMPC in CasADi (multiple shooting) solved by Ipopt, warm-started from the last plan."""

    def __init__(self, chain: Chain, N: int, x_ref: FloatArray, P: FloatArray) -> None:
        import casadi as ca

        nx, nu = chain.nx, 3
        F = chain.casadi_step()
        opti = ca.Opti()
        X, U = opti.variable(nx, N + 1), opti.variable(nu, N)
        x0 = opti.parameter(nx)
        xr = ca.DM(x_ref)
        cost = 0
        for k in range(N):
            e = X[:, k] - xr
            cost += ca.dot(e, e) + 0.01 * ca.dot(U[:, k], U[:, k])
            opti.subject_to(X[:, k + 1] == F(X[:, k], U[:, k]))
        eN = X[:, N] - xr
        cost += ca.mtimes([eN.T, ca.DM(P), eN])
        opti.minimize(cost)
        opti.subject_to(X[:, 0] == x0)
        opti.subject_to(opti.bounded(-1, ca.vec(U), 1))
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-8})
        self.opti, self.X, self.U, self.x0 = opti, X, U, x0
        self._guess: tuple[FloatArray, FloatArray] | None = None
        self.x_ref = x_ref

    def step(self, x: FloatArray) -> FloatArray:
        opti = self.opti
        opti.set_value(self.x0, x)
        if self._guess is None:
            opti.set_initial(self.X, np.tile(x[:, None], (1, self.X.shape[1])))
        else:
            Xg, Ug = self._guess
            opti.set_initial(self.X, np.hstack([Xg[:, 1:], Xg[:, -1:]]))
            opti.set_initial(self.U, np.hstack([Ug[:, 1:], Ug[:, -1:]]))
        sol = opti.solve_limited()
        Xs, Us = np.asarray(sol.value(self.X)), np.asarray(sol.value(self.U)).reshape(3, -1)
        self._guess = (Xs, Us)
        return np.asarray(Us[:, 0])


def _contenders(chain: Chain, N: int, x_ref: FloatArray, build_dir: Path, names: list[str]) -> dict[str, Any]:
    model = chain.model(x_ref)
    P = 10.0 * np.eye(chain.nx)
    ur = np.zeros(3)
    out: dict[str, Any] = {}

    def ours(**kw: Any) -> Any:
        ctrl = NLMPC(model, N, P=P, **kw)
        return (lambda x: ctrl.step(x, x_ref, ur).u), ctrl

    makers = {
        "nlmpc": lambda: ours(),
        "nlmpc-daqp": lambda: ours(backend="daqp"),
        "nlmpc-hard": lambda: ours(soft=None),  # no state bound is finite: the default slacks only double the QP
        "rti-hard": lambda: ours(soft=None, sqp=SQPSettings.rti()),
        "rti": lambda: ours(sqp=SQPSettings.rti()),
        "casadi": lambda: ((c := IpoptNMPC(chain, N, x_ref, P)).step, c),
    }

    def acados(nonlinear: bool) -> Any:
        from peers.acados_ocp import AcadosMPC

        F = chain.casadi_step()
        ac = AcadosMPC(
            f"chain{chain.M}_{N}_{'sqp' if nonlinear else 'rti'}",
            chain.nx,
            3,
            N,
            DT,
            lambda x, u: F(x, u),
            np.eye(chain.nx),
            0.01 * np.eye(3),
            P,
            np.full(chain.nx, -np.inf),
            np.full(chain.nx, np.inf),
            -np.ones(3),
            np.ones(3),
            nonlinear=nonlinear,
            build_dir=build_dir,
        )
        ac.set_references(x_ref, ur)
        return ac.step, ac

    makers["acados"] = lambda: acados(True)
    makers["acados-rti"] = lambda: acados(False)
    for name in names:
        t0 = time.perf_counter()
        try:
            out[name] = (*makers[name](), time.perf_counter() - t0)
        except Exception as exc:  # a peer that cannot be built is reported
            out[name] = exc
            print(f"  {name}: not built ({type(exc).__name__}: {str(exc)[:160]})", flush=True)
    return out


def run_chain(masses: int, N: int, steps: int, names: list[str], build_dir: Path, budget: float) -> dict[str, Any]:
    chain = Chain(masses)
    x_ref = chain.rest(np.array([1.0, 0.0, 0.0]))
    x0 = chain.rest(np.array([0.7, 0.3, -0.1]))
    model = chain.model(x_ref)
    res: dict[str, Any] = {"masses": masses, "nx": chain.nx, "nu": 3, "N": N, "n_qp_vars": N * (chain.nx + 3) + chain.nx}
    built = _contenders(chain, N, x_ref, build_dir, names)
    runs: dict[str, dict[str, Any]] = {}
    recs: dict[str, Any] = {}
    for name, item in built.items():
        if isinstance(item, Exception):
            recs[name] = {"error": f"{type(item).__name__}: {item}"[:300]}
            continue
        step, obj, build = item
        runs[name] = {"step": step, "obj": obj, "build_s": build, "x": x0.copy(), "X": [x0.copy()]}
        runs[name].update(t=[], cpu=[], c=[], it=[])
    order = list(runs)
    for k in range(steps):
        live = [n for n in order if not runs[n].get("stopped")]
        for name in live[k % max(len(live), 1) :] + live[: k % max(len(live), 1)]:
            r = runs[name]
            c0 = time.thread_time()
            t0 = time.perf_counter()
            try:
                u = r["step"](r["x"])
            except Exception as exc:
                r["stopped"] = f"step {k}: {type(exc).__name__}: {exc}"[:300]
                continue
            r["t"].append(time.perf_counter() - t0)
            r["cpu"].append(time.thread_time() - c0)
            obj = r["obj"]
            if hasattr(obj, "read_stats"):
                obj.read_stats()
                r["c"].append(obj.last_c_time)
                r["it"].append(obj.last_sqp_iter)
            elif isinstance(obj, NLMPC) and obj._last is not None:
                pass
            r["x"] = model.step(r["x"], u)
            r["X"].append(r["x"].copy())
            if sum(r["t"]) > budget and len(r["t"]) >= 3:
                r["stopped"] = f"time budget {budget:.0f} s after {len(r['t'])} steps"
    ref = np.array(runs["nlmpc"]["X"]) if "nlmpc" in runs else None
    for name, r in runs.items():
        t = np.asarray(r["t"])
        X = np.array(r["X"])
        rec: dict[str, Any] = {
            "build_s": r["build_s"],
            "steps": int(t.size),
            "median_us": float(np.median(t) * 1e6) if t.size else None,
            "p95_us": float(np.percentile(t, 95) * 1e6) if t.size else None,
            "cpu_median_us": float(np.median(r["cpu"]) * 1e6) if t.size else None,
            "final_error": float(np.abs(X[-1] - x_ref).max()),
        }
        if r["c"]:
            rec["c_time_median_us"] = float(np.median(r["c"]) * 1e6)
            rec["sqp_iter_median"] = float(np.median(r["it"]))
        if ref is not None:
            n = min(len(X), len(ref))
            rec["max_dx_vs_nlmpc"] = float(np.abs(X[:n] - ref[:n]).max())
        if r.get("stopped"):
            rec["stopped"] = r["stopped"]
        recs[name] = rec
    res["contenders"] = recs
    return res


def _table(results: list[dict[str, Any]], names: list[str]) -> str:
    lines = [
        "| masses | nx | N | " + " | ".join(f"{n} µs" for n in names) + " | best ours / acados SQP |",
        "|" + "---:|" * (3 + len(names) + 1),
    ]
    for res in results:
        c = res["contenders"]
        cells = []
        for n in names:
            m = c.get(n, {}).get(METRIC)
            extra = f" (C {c[n]['c_time_median_us']:.0f})" if "c_time_median_us" in c.get(n, {}) else ""
            cells.append("-" if m is None else f"{m:.0f}{extra}")
        ours = [c[n][METRIC] for n in ("nlmpc", "nlmpc-daqp") if c.get(n, {}).get(METRIC)]
        ac = c.get("acados", {}).get(METRIC)
        ratio = f"{min(ours) / ac:.2f}x" if ours and ac else "-"
        lines.append(f"| {res['masses']} | {res['nx']} | {res['N']} | " + " | ".join(cells) + f" | {ratio} |")
    return "\n".join(lines)


def run_chain_study(args: Any) -> int:
    from scaling_study import plot

    names = [n.strip() for n in args.contenders.split(",") if n.strip()]
    results = []
    with tempfile.TemporaryDirectory(prefix="convexmpc-acados-") as build, threadpool_limits(1):
        for M in (int(m) for m in args.masses.split(",")):
            print(f"masses={M} N={args.N}", flush=True)
            res = run_chain(M, args.N, args.steps, names, Path(build), args.budget)
            for n, rec in res["contenders"].items():
                print(f"  {n}: {json.dumps(rec)}", flush=True)
            results.append(res)
    print()
    print(_table(results, names))
    title = f"NMPC step time, chain of masses (N = {args.N}), interleaved"
    if args.json:
        args.json.write_text(json.dumps({"title": title, "contenders": names, "results": results, "xkey": "nx"}, indent=1))
    if args.figure:
        plot(results, names, args.figure, title, xkey="nx")
    return 0
