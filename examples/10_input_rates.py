"""Example 10: input-rate weight and limits (``du_weight``, ``du_min``, ``du_max``).

The pumps of the quadruple tank may not change faster than 0.2 m³/h per 5 s sample (a hard
actuator limit on ``u_k - u_{k-1}``, from the last applied input), and each change costs
``du_weight``.  The loop settles the same set-point as the unconstrained LMPC, with smooth
inputs.  ``reset(u_prev=...)`` tells the controller the input already applied at start.
Run: ``python examples/10_input_rates.py``
"""

import numpy as np

from convexmpc import LMPC
from plants import QuadrupleTank

plant = QuadrupleTank()
x_ref, u_ref = plant.steady_state(0.50, 0.75)
for name, ctrl in (
    ("no rate terms", LMPC(plant)),
    ("du_weight 1, |du| <= 0.2", LMPC(plant, du_weight=np.eye(2), du_min=-0.2, du_max=0.2)),
):
    ctrl.reset(u_prev=[1.6, 2.0])  # what the pumps delivered before the first step
    x, u_last, largest, moves = np.full(4, 0.6), np.array([1.6, 2.0]), 0.0, 0.0
    for _ in range(600):
        sol = ctrl.step(x, x_ref, u_ref)
        largest = max(largest, float(np.abs(sol.u - u_last).max()))
        moves += float(np.abs(sol.u - u_last).sum())
        u_last = sol.u
        x = plant.step(x, sol.u)
    print(
        f"{name:26s} largest |du| = {largest:.3f} m³/h, total movement {moves:6.2f} m³/h, "
        f"|h - h_ref| = {np.abs(x - x_ref).max() * 1e3:5.2f} mm"
    )
