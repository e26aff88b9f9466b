"""Example 2: linear MPC on the quadruple tank in about twenty lines.

The controller is linearised once at the paper's nominal point h0 and solves one sparse
QP per step with OSQP (warm-started); the loop is: controller step, plant step.
Run: ``python examples/02_lmpc_in_20_lines.py``
"""

import numpy as np

from convexmpc import LMPC
from plants import QuadrupleTank

plant = QuadrupleTank()
ctrl = LMPC(plant, horizon=5)  # Q = I, R = 0.01 I, P from the discrete Lyapunov equation
x_ref, u_ref = plant.steady_state(0.50, 0.75)

x = np.full(4, 0.6)
for k in range(600):  # 3000 s
    sol = ctrl.step(x, x_ref, u_ref)  # sol.u: pump flows, always within bounds
    x = plant.step(x, sol.u)
    if k % 100 == 0:
        print(f"t={k * 5:5d} s  u={np.round(sol.u, 3)} m³/h  h={np.round(x, 3)} m  ({sol.iterations} OSQP it.)")

print(f"offset after 3000 s: {np.round((x - x_ref) * 1e3, 2)} mm (LMPC's model is linear; see example 4)")
