"""Example 1: the Torricelli quadruple tank on its own (no controller).

Steady states from the static model (paper Table 3), then an open-loop step response:
both pumps held at the steady flows of (h1, h2) = (0.5, 0.75), starting from 0.6 m.
Run: ``python examples/01_simulate_tank.py``
"""

import numpy as np

from plants import QuadrupleTank

plant = QuadrupleTank()  # Table 1 parameters, dt = 5 s, RK4

print("Table 3 steady states (h1, h2 -> h3, h4, qa, qb):")
for h1, h2 in [(0.65, 0.65), (0.30, 0.30), (0.50, 0.75), (0.90, 0.75)]:
    x_ss, u_ss = plant.steady_state(h1, h2)
    print(f"  ({h1:.2f}, {h2:.2f}) -> h3={x_ss[2]:.3f} m, h4={x_ss[3]:.3f} m, q=({u_ss[0]:.3f}, {u_ss[1]:.3f}) m³/h")

x_ss, u_ss = plant.steady_state(0.50, 0.75)
x = np.full(4, 0.6)
for k in range(1, 721):  # one hour at 5 s
    x = plant.step(x, u_ss)
    if k % 120 == 0:
        print(f"t = {k * plant.dt:5.0f} s   h = {np.round(x, 4)}")
print(f"distance to the steady state after 1 h: {np.abs(x - x_ss).max() * 1e3:.1f} mm")
