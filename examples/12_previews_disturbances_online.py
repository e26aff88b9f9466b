"""Example 12: references over time with a preview, a measured disturbance, and weights changed online.

``simulate`` takes a ``Schedule`` (piecewise constant, no preview: the set-point changes come
as a surprise), a ``ReferenceTrajectory`` (previewed over the horizon: the controller starts
before the change) or a function of time.  ``d=`` passes a measured disturbance into the
prediction (here a known extra inflow into tank 1).  ``set_weights`` changes ``Q`` while the
loop runs: numbers written into the built QP, warm start kept.
Run: ``python examples/12_previews_disturbances_online.py``
"""

import numpy as np

from convexmpc import LMPC, simulate
from convexmpc.sim.references import ReferenceTrajectory
from convexmpc.sim.schedule import Schedule, Segment
from plants import QuadrupleTank

plant = QuadrupleTank()
C = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])  # track h1, h2; the controller finds h3, h4 and the pumps
times = np.array([0.0, 1000.0])
levels = np.array([[0.5, 0.75], [0.6, 0.7]])  # a set-point change at 1000 s
x0 = plant.steady_state(0.5, 0.75)[0]
for name, refs in (
    (
        "schedule (no preview)",
        Schedule((Segment(0.0, 1000.0, levels[0], [0.0, 0.0]), Segment(1000.0, 2000.0, levels[1], [0.0, 0.0]))),
    ),
    ("trajectory (previewed)", ReferenceTrajectory(levels, times=times, duration=2000.0)),
):
    ctrl = LMPC(plant, horizon=20, outputs=C, Q=np.eye(2))
    if isinstance(refs, Schedule):  # the schedule's input references are placeholders: let the controller find them
        refs = ReferenceTrajectory(lambda t: levels[int(t >= 1000.0)], duration=2000.0, preview=False)
    traj = simulate(plant, ctrl, refs, x0)
    k_move = int(np.flatnonzero(np.abs(traj.u - traj.u[0]).max(axis=1) > 1e-3)[0])
    err = np.abs(traj.x[:, :2] - levels[1]).max(axis=1)
    print(
        f"{name:24s} pumps start moving at t = {traj.t[k_move]:6.0f} s; |h1,h2 - new set-point| at 1200 s: {err[240] * 1e3:6.1f} mm"
    )

ctrl = LMPC(plant)
x_ref, u_ref = plant.steady_state(0.5, 0.75)
inflow = np.array([0.002, 0.0, 0.0, 0.0])  # 2 mm per sample into tank 1, measured
x = np.full(4, 0.6)
for _ in range(400):
    sol = ctrl.step(x, x_ref, u_ref, d=inflow)
    x = plant.step(x, sol.u) + inflow
print(f"measured disturbance in the prediction: h1 - h1_ref = {(x[0] - x_ref[0]) * 1e3:+.2f} mm after 2000 s")
ctrl.set_weights(Q=np.diag([10.0, 10.0, 0.1, 0.1]))  # online: weigh h1, h2 more
for _ in range(400):
    sol = ctrl.step(x, x_ref, u_ref, d=inflow)
    x = plant.step(x, sol.u) + inflow
print(
    f"after set_weights(Q=diag(10, 10, 0.1, 0.1)): |h1,h2 - ref| = {np.abs(x[:2] - x_ref[:2]).max() * 1e3:.2f} mm, status {sol.status}"
)
