"""The core without extras: LMPC, LTV-MPC and NLMPC on the Torricelli plant, no torch, no plotting, no CVXPY.

Run by ``.ci/run`` in a virtual environment made with ``pip install -e .`` alone.  Exits
non-zero when a controller fails, when an optional package is imported, or when the
missing-extra error does not name the ``pip install`` to run.
"""

from __future__ import annotations

import importlib
import sys

import numpy as np

from convexmpc import LMPC, LTVMPC, NLMPC, MissingDependencyError, simulate
from convexmpc.sim.metrics import steady_state_error
from convexmpc.study.benchmark import PAPER_X0, schedule_from_levels
from plants import QuadrupleTank, make_plant

OPTIONAL = ("torch", "safetensors", "matplotlib", "cvxpy", "fmpy", "pythonfmu", "dask", "distributed")


def main() -> int:
    """Run the three controllers for 1,000 s and check what was imported."""
    model = QuadrupleTank()
    schedule = schedule_from_levels(model, [(1000.0, 0.5, 0.75)])
    for make in (LMPC, LTVMPC, NLMPC):
        traj = simulate(make_plant("torricelli"), make(model), schedule, PAPER_X0)
        u_ok = bool(((traj.u >= model.u_min) & (traj.u <= model.u_max)).all())
        err = float(np.abs(traj.x[-1, :2] - schedule.segments[0].x_ref[:2]).max())
        print(f"{make.__name__:7s} final |h1,h2 - ref| = {err:.2e} m, fallbacks {traj.fallbacks}, inputs in bounds {u_ok}")
        if not u_ok or traj.fallbacks or err > 5e-2:
            return 1
        steady_state_error(traj, schedule)
    loaded = sorted(m for m in OPTIONAL if m in sys.modules)
    if loaded:
        print(f"optional packages imported by the core: {loaded}")
        return 1
    for module, extra in (("nn.network", "nn"), ("convexmpc.control.cvxpy_formulation", "cvxpy")):
        try:
            importlib.import_module(module)
        except MissingDependencyError as exc:
            if f"pip install 'convexmpc[{extra}]'" not in str(exc):
                print(f"{module}: the error does not name the extra: {exc}")
                return 1
            print(f"{module}: {exc}")
        except ImportError as exc:
            print(f"{module}: a raw ImportError instead of MissingDependencyError: {exc}")
            return 1
        else:
            print(f"{module} imported although its extra is not installed (is this a core-only environment?)")
            return 1
    print("core without extras: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
