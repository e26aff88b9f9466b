"""NLMPC (SQP) against the CasADi + Ipopt oracle of the same NLP, in one run (issue #16).

Three plants:

``cstr``
    The exothermic CSTR of ``tests/plants_for_tests.py`` (dt = 0.1 min, RK4 with two
    sub-steps), N = 20, the project's default weights ``Q = I`` (on ``Ca``, ``T``),
    ``R = 0.01``, a fixed terminal weight ``P = 10 I``.  Set-point path in ``T`` with the
    consistent steady ``Ca`` and ``Tc`` as state and input references
    (``cstr_steady_state``): 324.5 K (the nominal state, ``Tc = 300``) for 2 min, 390 K
    (``Tc = 316.3``) for 4 min, 324.5 K for 4 min -- 100 steps, crossing the open-loop
    unstable band (``T`` about 337-378 K, ``Tc`` about 298-303 K) up and down; from
    ``x0 = (0.877, 324.5)``.
``scaled``
    The van de Vusse reactor ``scaled_reactor`` (dt = 0.005 h, two RK4 sub-steps), N = 20,
    ``Q = diag(1, 1, 0.01, 0.01)``, ``R = diag(0.01, 1e-6)``, ``P = 10 Q``.  From the steady state
    under ``u = (10, -500)`` to the design point ``u = (14.19, -1113.5)`` for 25 steps, then
    to ``u = (25, -4000)`` for 25 steps (50 steps, 15 min).  ``--t-max`` sets the
    reactor temperature's upper bound (default 1000 K, far above the 375-395 K operating
    range; 413.15 K is the tightened variant) and ``--no-nominal`` drops the model's
    ``nominal_state`` (the controller then sets up at the bound midpoint).  The run first
    reports whether ``NLMPC`` can be constructed for both bounds with and without the
    nominal state.
``tank``
    :class:`plants.QuadrupleTank` over the paper's schedule (2,400 steps of 5 s), N = 5,
    ``Q = I``, ``R = 0.01 I`` and a fixed ``P``: the discrete Lyapunov solution at the
    first set-point (NLMPC's default recomputes ``P`` every step; the fixed one keeps the
    oracle the same NLP).

For each plant: NLMPC's closed loop on the model's own step, the oracle's closed loop
(:func:`nlp_oracle.closed_loop` of ``tests/``, same model step, warm-started by shifting), and at
every NLMPC step the oracle solved from the *same* state and the *same* start (NLMPC's
previous plan shifted; the first step cold) for the cost gap.  Step times are wall
times of ``ctrl.step`` and of Ipopt's ``nlpsol`` call (the machine's load shows in them).

Examples::

    python benchmarks/sqp_study.py cstr
    python benchmarks/sqp_study.py cstr --sqp max_iter=500
    python benchmarks/sqp_study.py cstr --sqp hessian=\\"exact\\" --opt soft=None
    python benchmarks/sqp_study.py scaled --t-max 413.15
    python benchmarks/sqp_study.py tank --steps 600

``--sqp key=value`` goes to :class:`convexmpc.SQPSettings`, ``--opt key=value`` to the
controller (values are Python literals, else strings: ``--sqp hessian=exact`` works too).
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for _p in (ROOT, ROOT / "tests"):  # the oracle and the test plants live in tests/
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from nlp_oracle import NLPOracle, closed_loop  # noqa: E402
from plants_for_tests import (  # noqa: E402
    cstr,
    cstr_casadi_ode,
    cstr_steady_state,
    scaled_reactor,
    scaled_reactor_casadi_ode,
    scaled_reactor_steady_state,
)

from convexmpc import NLMPC, SQPSettings  # noqa: E402
from convexmpc.control.terminal import dlyap_terminal  # noqa: E402
from convexmpc.study.benchmark import PAPER_X0, paper_schedule  # noqa: E402


@dataclass
class Case:
    name: str
    model: Any
    ode: Any
    horizon: int
    options: dict[str, Any]
    x0: np.ndarray
    refs: list[tuple[np.ndarray, np.ndarray]]
    x_names: tuple[str, ...]
    u_names: tuple[str, ...]


def _piecewise(segments: list[tuple[int, tuple[np.ndarray, np.ndarray]]]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(k_end, (x_ref, u_ref))`` rows as one reference pair per step."""
    refs = []
    for k_end, pair in segments:
        refs.extend([pair] * (k_end - len(refs)))
    return refs


def cstr_case() -> Case:
    model = cstr()
    Q = np.eye(2)
    refs = _piecewise([(20, cstr_steady_state(324.5)), (60, cstr_steady_state(390.0)), (100, cstr_steady_state(324.5))])
    return Case(
        "cstr",
        model,
        cstr_casadi_ode(),
        20,
        {"Q": Q, "R": np.array([[0.01]]), "P": 10.0 * Q},
        np.array([0.877, 324.5]),
        refs,
        ("Ca", "T"),
        ("Tc",),
    )


def scaled_case(t_max: float, nominal: bool) -> Case:
    model = scaled_reactor(t_max=t_max, nominal=nominal)
    Q = np.diag([1.0, 1.0, 0.01, 0.01])
    x0, _ = scaled_reactor_steady_state((10.0, -500.0))
    refs = _piecewise([(25, scaled_reactor_steady_state((14.19, -1113.5))), (50, scaled_reactor_steady_state((25.0, -4000.0)))])
    return Case(
        "scaled",
        model,
        scaled_reactor_casadi_ode(),
        20,
        {"Q": Q, "R": np.diag([0.01, 1e-6]), "P": 10.0 * Q},
        x0,
        refs,
        ("cA", "cB", "T", "TK"),
        ("F", "Qk"),
    )


def tank_casadi_ode(plant: Any) -> Any:
    """The Torricelli ODE of :class:`plants.QuadrupleTank` (plain sqrt) as a ``casadi.Function``."""
    import casadi as ca

    p = plant.params
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    q = [p.a[i] * ca.sqrt(2 * p.g * x[i]) for i in range(4)]
    qa, qb = u[0] / 3600.0, u[1] / 3600.0
    f = ca.vertcat(
        (-q[0] + q[2] + p.gamma_a * qa) / p.S,
        (-q[1] + q[3] + p.gamma_b * qb) / p.S,
        (-q[2] + (1 - p.gamma_b) * qb) / p.S,
        (-q[3] + (1 - p.gamma_a) * qa) / p.S,
    )
    return ca.Function("tank_f", [x, u], [f], ["x", "u"], ["dxdt"])


def tank_case() -> Case:
    from plants import QuadrupleTank

    plant = QuadrupleTank()
    sched = paper_schedule(plant)
    n = round(sched.duration / plant.dt)
    refs = []
    for k in range(n):
        seg = sched.segments[sched.index_at(k * plant.dt)]
        refs.append((np.asarray(seg.x_ref), np.asarray(seg.u_ref)))
    Q = np.eye(4)
    A, _ = plant.jacobians(refs[0][0], refs[0][1])
    return Case(
        "tank",
        plant,
        tank_casadi_ode(plant),
        5,
        {"Q": Q, "R": 0.01 * np.eye(2), "P": dlyap_terminal(A, Q)},
        np.asarray(PAPER_X0, dtype=np.float64),
        refs,
        ("h1", "h2", "h3", "h4"),
        ("qa", "qb"),
    )


def _literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _pairs(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"expected key=value, got {item!r}")
        out[key.strip()] = _literal(value.strip())
    return out


def _fmt(v: np.ndarray, names: tuple[str, ...]) -> str:
    return ", ".join(f"{n} {x:.3g}" for n, x in zip(names, np.atleast_1d(v), strict=True))


def _shift(X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([X[1:], X[-1:]]), np.concatenate([U[1:], U[-1:]])


def construction_report(t_maxes: tuple[float, ...] = (1000.0, 413.15)) -> list[str]:
    """Whether NLMPC can be built on the scaled reactor for each bound, with and without ``nominal_state``."""
    lines = []
    for t_max in t_maxes:
        for nominal in (True, False):
            case = scaled_case(t_max, nominal)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    NLMPC(case.model, horizon=case.horizon, **case.options)
                    what = "constructed"
                except Exception as exc:
                    what = f"{type(exc).__name__}: {exc}"
            cats = Counter(type(w.message).__name__ for w in caught)
            lines.append(
                f"  T_max={t_max:g} K, nominal_state={'yes' if nominal else 'no'}: {what}"
                + (f" (warnings {dict(cats)})" if cats else "")
            )
    return lines


def run(case: Case, sqp: dict[str, Any], opts: dict[str, Any], same_state: bool) -> dict[str, Any]:
    """Both closed loops and the same-state comparison; returns the figures (printed by :func:`report`)."""
    options = {**case.options, **opts}
    settings = SQPSettings(**sqp)
    out: dict[str, Any] = {"plant": case.name, "steps": len(case.refs), "sqp": repr(settings), "options": sorted(opts)}
    if "outputs" in options:
        raise SystemExit("--opt outputs=...: the study compares state references only")
    fixed_P = options.get("P") is not None
    try:
        ctrl = NLMPC(case.model, horizon=case.horizon, sqp=settings, **options)
    except Exception as exc:
        out["construction_error"] = f"{type(exc).__name__}: {exc}"
        ctrl = None
    oracle = None
    if ctrl is not None:
        oracle = NLPOracle.for_controller(ctrl, case.ode)
    else:
        pr_soft = options.get("soft", "default")
        oracle = NLPOracle.for_model(case.model, case.ode, case.horizon, options["Q"], options["R"], options["P"])
        out["oracle_note"] = f"hard-bounded oracle (controller not built; soft={pr_soft!r} not mirrored)"

    # --- NLMPC closed loop, with the oracle from the same state and start ----------------------
    if ctrl is not None:
        x = case.x0.copy()
        xs, us, qps, statuses, t_step, t_qp = [x], [], [], [], [], []
        gaps = []
        prev = None
        max_iter = settings.max_iter
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for k, (xr, ur) in enumerate(case.refs):
                t0 = time.perf_counter()
                sol = ctrl.step(x, xr, ur)
                t_step.append(time.perf_counter() - t0)
                t_qp.append(sol.solve_time)
                qps.append(sol.sqp_iterations)
                statuses.append(str(sol.status))
                if same_state:
                    warm = None if prev is None else _shift(prev.X, prev.U)
                    P = ctrl.terminal_weight
                    Xo, Uo, so = oracle.solve(x, xr, ur, warm, P=P)
                    gaps.append(
                        {
                            "k": k,
                            "J_nlmpc": float(sol.objective),
                            "J_nlmpc_oracle": oracle.cost(sol.X, sol.U, xr, ur, P=P),
                            "J_ipopt": oracle.cost(Xo, Uo, xr, ur, P=P),
                            "du0": np.abs(sol.u - Uo[0]).tolist(),
                            "defect_nlmpc": oracle.defect(sol.X, sol.U),
                            "qps": sol.sqp_iterations,
                            "status": str(sol.status),
                            "ipopt_iter": so.iterations,
                            "ipopt_status": so.return_status,
                        }
                    )
                prev = sol
                x = np.asarray(case.model.step(x, sol.u), dtype=np.float64)
                xs.append(x)
                us.append(np.asarray(sol.u, dtype=np.float64))
        q = np.array(qps)
        out["nlmpc"] = {
            "qps_median": float(np.median(q)),
            "qps_mean": float(q.mean()),
            "qps_p99": float(np.percentile(q, 99)),
            "qps_max": int(q.max()),
            "steps_at_cap": int(((q >= max_iter) & (np.array(statuses) != "solved")).sum()),
            "statuses": dict(Counter(statuses)),
            "step_time_median": float(np.median(t_step)),
            "step_time_max": float(np.max(t_step)),
            "qp_time_median": float(np.median(t_qp)),
            "warnings": dict(Counter(f"{type(w.message).__module__}.{type(w.message).__name__}" for w in caught)),
            "first_warning": str(caught[0].message) if caught else None,
            "cap_steps": [int(i) for i in np.flatnonzero(q >= max_iter)][:20],
        }
        X_n, U_n = np.array(xs), np.array(us)
        if same_state:
            g = np.array([d["J_nlmpc"] - d["J_ipopt"] for d in gaps])
            worst = int(np.argmax(g))
            w = dict(gaps[worst])
            w["gap"] = float(g[worst])
            w["rel_gap"] = float(g[worst] / max(abs(w["J_ipopt"]), 1e-300))
            out["same_state"] = {
                "worst_cost_step": w,
                "max_du0": np.max([d["du0"] for d in gaps], axis=0).tolist(),
                "steps_gap_above_1e-6_rel": int(
                    sum(1 for d in gaps if d["J_nlmpc"] - d["J_ipopt"] > 1e-6 * max(1.0, abs(d["J_ipopt"])))
                ),
                "ipopt_statuses": dict(Counter(d["ipopt_status"] for d in gaps)),
            }

    # --- the oracle's own closed loop -----------------------------------------------------------
    loop = closed_loop(oracle, case.model, case.x0, case.refs) if fixed_P else None
    if loop is not None:
        it = np.array([s.iterations for s in loop.stats])
        wt = np.array([s.wall_time for s in loop.stats])
        out["ipopt"] = {
            "iter_median": float(np.median(it)),
            "iter_max": int(it.max()),
            "statuses": dict(Counter(s.return_status for s in loop.stats)),
            "step_time_median": float(np.median(wt)),
            "step_time_max": float(wt.max()),
            "max_defect": float(max(s.max_defect for s in loop.stats)),
        }
        if ctrl is not None:
            out["closed_loop"] = {
                "max_dx": np.abs(X_n - loop.x).max(axis=0).tolist(),
                "max_du": np.abs(U_n - loop.u).max(axis=0).tolist(),
                "final_dx": np.abs(X_n[-1] - loop.x[-1]).tolist(),
                "argmax_dx_step": int(np.abs(X_n - loop.x).max(axis=1).argmax()),
            }
    else:
        out["oracle_note"] = "no fixed P (NLMPC recomputes it): no oracle closed loop"
    return out


def report(case: Case, r: dict[str, Any]) -> str:
    L = [f"== {r['plant']}: {r['steps']} steps, N = {case.horizon}; {r['sqp']}; extra options {r['options'] or 'none'}"]
    if "construction_error" in r:
        L.append(f"NLMPC construction failed: {r['construction_error']}")
    n = r.get("nlmpc")
    if n:
        L.append(
            f"NLMPC  QPs/step median {n['qps_median']:g} (mean {n['qps_mean']:.2f}), p99 {n['qps_p99']:g}, max {n['qps_max']}; "
            f"steps at cap {n['steps_at_cap']} {n['cap_steps'] if n['cap_steps'] else ''}"
        )
        L.append(f"       statuses {n['statuses']}")
        L.append(
            f"       step time median {1e3 * n['step_time_median']:.2f} ms, max {1e3 * n['step_time_max']:.1f} ms "
            f"(QP time median {1e3 * n['qp_time_median']:.2f} ms)"
        )
        if n["warnings"]:
            L.append(f"       warnings {n['warnings']}; first: {n['first_warning']}")
    i = r.get("ipopt")
    if i:
        L.append(
            f"Ipopt  iterations median {i['iter_median']:g}, max {i['iter_max']}; statuses {i['statuses']}; "
            f"step time median {1e3 * i['step_time_median']:.2f} ms, max {1e3 * i['step_time_max']:.1f} ms; "
            f"max defect {i['max_defect']:.1e}"
        )
    c = r.get("closed_loop")
    if c:
        L.append(
            f"closed loop vs Ipopt: max |dx| {_fmt(np.array(c['max_dx']), case.x_names)} (worst at step {c['argmax_dx_step']}); "
            f"max |du| {_fmt(np.array(c['max_du']), case.u_names)}"
        )
        L.append(f"       final |dx| {_fmt(np.array(c['final_dx']), case.x_names)}")
    s = r.get("same_state")
    if s:
        w = s["worst_cost_step"]
        L.append(
            f"same state & start: worst cost gap at step {w['k']}: NLMPC {w['J_nlmpc']:.6g} vs Ipopt {w['J_ipopt']:.6g} "
            f"(gap {w['gap']:.3g}, rel {w['rel_gap']:.2e}); |du0| {_fmt(np.array(w['du0']), case.u_names)}; "
            f"NLMPC plan defect {w['defect_nlmpc']:.1e}, {w['qps']} QPs ({w['status']}); Ipopt {w['ipopt_iter']} it"
        )
        L.append(
            f"       max |du0| over steps {_fmt(np.array(s['max_du0']), case.u_names)}; steps with cost gap > 1e-6 rel: "
            f"{s['steps_gap_above_1e-6_rel']}; Ipopt {s['ipopt_statuses']}"
        )
    if "oracle_note" in r:
        L.append(f"note: {r['oracle_note']}")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("plant", choices=("cstr", "scaled", "tank"))
    ap.add_argument("--sqp", action="append", default=[], metavar="KEY=VALUE", help="SQPSettings field (repeatable)")
    ap.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE", help="controller option (repeatable)")
    ap.add_argument("--steps", type=int, default=None, help="only the first STEPS steps of the schedule")
    ap.add_argument("--t-max", type=float, default=1000.0, help="scaled: upper bound of the reactor temperature, K")
    ap.add_argument("--no-nominal", action="store_true", help="scaled: no nominal_state (setup at the bound midpoint)")
    ap.add_argument("--no-same-state", action="store_true", help="skip the per-step oracle solves from NLMPC's states")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    if args.plant == "cstr":
        case = cstr_case()
    elif args.plant == "scaled":
        print("NLMPC construction on the scaled reactor (weights of this study):")
        print("\n".join(construction_report()))
        case = scaled_case(args.t_max, not args.no_nominal)
    else:
        case = tank_case()
    if args.steps is not None:
        case.refs = case.refs[: args.steps]
    r = run(case, _pairs(args.sqp), _pairs(args.opt), not args.no_same_state)
    print(report(case, r))
    if args.json is not None:
        args.json.write_text(json.dumps(r, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
