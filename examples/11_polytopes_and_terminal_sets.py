"""Example 11: general linear constraints and terminal sets.

``LinearConstraint(E, F, lower, upper, soft, stages)`` keeps ``lower <= E x_k + F u_k <= upper``
on the horizon: here the total level of the two upper tanks stays below 1.15 m (a safety
margin, which the set-point itself would break), first as a hard constraint,
then softened (an exact penalty: met whenever it can be).  Then a double integrator must end
its horizon at rest at the target (``terminal="equality"``): x_N equals the steady target.
Run: ``python examples/11_polytopes_and_terminal_sets.py``
"""

import numpy as np

from convexmpc import LMPC, LinearConstraint
from plants import QuadrupleTank

plant = QuadrupleTank()
x_ref, u_ref = plant.steady_state(0.50, 0.75)  # h1 + h2 = 1.25 m at the set-point
upper_tanks = LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.15)
for name, ctrl in (
    ("hard", LMPC(plant, constraints=[upper_tanks])),
    ("soft", LMPC(plant, constraints=[LinearConstraint(E=[[1.0, 1.0, 0.0, 0.0]], upper=1.15, soft=2e3)])),
):
    x, worst = np.full(4, 0.5), 0.0  # h1 + h2 = 1.0 m: inside the constraint at start
    for _ in range(600):
        sol = ctrl.step(x, x_ref, u_ref)
        x = plant.step(x, sol.u)
        worst = max(worst, x[0] + x[1])
    print(f"{name} h1 + h2 <= 1.15 m: largest h1 + h2 = {worst:.4f} m, settled at h = {np.round(x, 3)} m")


class DoubleIntegrator:
    """Position and velocity; input the acceleration, |a| <= 1."""

    nx, nu, dt = 2, 1, 0.1
    x_min, x_max, u_min, u_max = np.array([-10.0, -2.0]), np.array([10.0, 2.0]), np.array([-1.0]), np.array([1.0])
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]])
    nominal_state = np.zeros(2)

    def step(self, x, u):
        return np.asarray(x) @ self.A.T + np.asarray(u) @ self.B.T

    def jacobians(self, x, u):
        lead = np.shape(x)[:-1]
        return np.broadcast_to(self.A, (*lead, 2, 2)), np.broadcast_to(self.B, (*lead, 2, 1))


cart = DoubleIntegrator()
ctrl = LMPC(cart, horizon=40, outputs=[[1.0, 0.0]], Q=[[1.0]], R=[[0.1]], terminal="equality")
sol = ctrl.step([-3.0, 0.0], [0.0])
print(
    f"double integrator from -3 m: x_N = {np.round(sol.X[-1], 9)} (the target {sol.x_target}), first input {sol.u[0]:+.3f} m/s²"
)
