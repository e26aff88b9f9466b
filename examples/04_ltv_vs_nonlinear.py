"""Example 4: linear, linear time-varying and nonlinear MPC on the paper's benchmark schedule.

All three run the paper's 12,000 s set-point schedule (Table 3) on the Torricelli plant
and report the steady-state error (the paper's metric) and the time per step.
Run: ``python examples/04_ltv_vs_nonlinear.py``
"""

import numpy as np

from convexmpc import LMPC, LTVMPC, NLMPC, SQPSettings, simulate
from convexmpc.sim.metrics import steady_state_error, step_time_stats
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from plants import QuadrupleTank

plant = QuadrupleTank()
schedule = paper_schedule(plant)
controllers = {
    "LMPC (fixed linearisation)": LMPC(plant),
    "LTV-MPC (relinearised)": LTVMPC(plant),
    "NLMPC (SQP, converged)": NLMPC(plant),
    "NLMPC (real-time iteration)": NLMPC(plant, sqp=SQPSettings.rti()),
}
for name, ctrl in controllers.items():
    traj = simulate(plant, ctrl, schedule, PAPER_X0)
    err = steady_state_error(traj, schedule)
    t = step_time_stats(traj)
    print(
        f"{name:<30} sse = {err.sse_mm:8.4f} mm   per segment {np.round(err.per_segment_mm, 3)}   "
        f"step median {t.median_ms:.3f} ms"
    )
