"""Example 12: references over time with a preview, a measured disturbance, and weights changed online.

``simulate`` takes a ``Schedule`` (piecewise constant, no preview: the set-point changes come
as a surprise), a ``ReferenceTrajectory`` (previewed over the horizon: the controller starts
before the change) or a function of time.  ``d=`` passes a measured disturbance into the
prediction (here a known extra inflow into tank 3).  ``set_weights`` changes ``Q`` while the
loop runs: numbers written into the built QP, warm start kept.
Run: ``python examples/12_previews_disturbances_online.py``
"""

import numpy as np

from convexmpc import NLMPC, ReferenceTrajectory, simulate
from plants import QuadrupleTank

plant = QuadrupleTank()
C = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])  # track h1, h2; the controller finds h3, h4 and the pumps
levels = np.array([[0.5, 0.75], [0.6, 0.75]])  # h1 up by 10 cm at 1000 s
x0 = plant.steady_state(0.5, 0.75)[0]
for preview in (False, True):
    refs = ReferenceTrajectory(levels, times=[0.0, 1000.0], duration=1500.0, preview=preview)
    traj = simulate(plant, NLMPC(plant, horizon=20, outputs=C, Q=np.eye(2)), refs, x0)
    k = int(np.flatnonzero(np.abs(np.diff(traj.u, axis=0)).max(axis=1) > 1e-3)[0]) + 1  # the pumps start to move
    late = abs(traj.x[220, 0] - 0.6) * 1e3
    print(f"preview {preview!s:5}: the pumps start to move at t = {traj.t[k]:4.0f} s; |h1 - 0.6| at 1100 s = {late:5.1f} mm")

inflow = np.array([0.0, 0.0, 0.001, 0.0])  # 1 mm per sample into tank 3, measured
for name, known in (("not in the prediction", None), ("measured, d=", inflow)):
    ctrl, x = NLMPC(plant, outputs=C, Q=np.eye(2)), np.full(4, 0.6)
    for _ in range(400):
        sol = ctrl.step(x, [0.5, 0.75], d=known)
        x = plant.step(x, sol.u) + inflow
    print(f"disturbance {name:22s} offset of h1, h2 after 2000 s: {np.round((x[:2] - [0.5, 0.75]) * 1e3, 2)} mm")

ctrl, x = NLMPC(plant), np.full(4, 0.6)
x_ref, u_ref = plant.steady_state(0.5, 0.75)
for weights in (np.eye(4), np.diag([10.0, 10.0, 0.1, 0.1])):
    ctrl.set_weights(Q=weights)  # online: no rebuild
    for _ in range(200):
        sol = ctrl.step(x, x_ref + np.array([0.0, 0.0, 0.05, -0.05]), u_ref)  # h3, h4 references no steady state meets
        x = plant.step(x, sol.u)
    err = np.abs(x[:2] - x_ref[:2]).max() * 1e3
    print(f"Q = diag({', '.join(f'{q:g}' for q in np.diag(weights))}): |h1,h2 - ref| = {err:6.2f} mm, status {sol.status}")
