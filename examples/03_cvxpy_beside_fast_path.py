"""Example 3: the same MPC problem written in CVXPY, beside the fast sparse OSQP path.

``CvxpyMPC`` is the readable formulation (with Parameters, DPP); the controller writes the
same problem straight into OSQP's data arrays. Both give the same plan; the fast path is
much quicker per step.
Run: ``python examples/03_cvxpy_beside_fast_path.py``
"""

import time

import numpy as np

from convexmpc import LMPC
from convexmpc.control.cvxpy_formulation import CvxpyMPC
from plants import QuadrupleTank

plant = QuadrupleTank()
ctrl = LMPC(plant)
ocp = CvxpyMPC(ctrl.problem)  # the same dimensions, weights and bounds
lin = ctrl.linear_model  # x+ = A x + B u + c around h0

x = np.array([0.4, 0.9, 0.3, 1.1])
x_ref, u_ref = plant.steady_state(0.90, 0.75)

fast = ctrl.step(x, x_ref, u_ref)
slow = ocp.solve(x, x_ref, u_ref, lin.A, lin.B, lin.c, ctrl.terminal_weight)
print("first input, OSQP fast path:", np.round(fast.u, 6))
print("first input, CVXPY/Clarabel:", np.round(slow.U[0], 6))
print(f"largest difference in the plan: {max(np.abs(fast.X - slow.X).max(), np.abs(fast.U - slow.U).max()):.1e}")

n = 200
t0 = time.perf_counter()
for _ in range(n):
    ctrl.step(x, x_ref, u_ref)
t_fast = (time.perf_counter() - t0) / n
t0 = time.perf_counter()
for _ in range(20):
    ocp.solve(x, x_ref, u_ref, lin.A, lin.B, lin.c, ctrl.terminal_weight, solver="OSQP")
t_cvx = (time.perf_counter() - t0) / 20
print(f"per step: fast path {t_fast * 1e6:.0f} µs, CVXPY + OSQP {t_cvx * 1e3:.2f} ms (ratio {t_cvx / t_fast:.0f}x)")
