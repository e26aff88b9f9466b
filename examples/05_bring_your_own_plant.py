"""Example 5: bring your own model through the model protocol.

Any object with ``nx, nu, dt``, bounds and ``step``/``jacobians`` works with every
controller. Here: a damped pendulum on a cart-free pivot, torque-controlled, discretised by
RK4, with Jacobians by finite differences; NLMPC swings it from hanging to 60 degrees.
Run: ``python examples/05_bring_your_own_plant.py``
"""

import numpy as np

from convexmpc import NLMPC


class Pendulum:
    """theta'' = -g/l sin(theta) - c theta' + u; state (theta, omega), input torque u."""

    nx, nu, dt = 2, 1, 0.05
    x_min = np.array([-np.pi, -8.0])
    x_max = np.array([np.pi, 8.0])
    u_min = np.array([-12.0])
    u_max = np.array([12.0])

    def _f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        theta, omega = x[..., 0], x[..., 1]
        return np.stack([omega, -9.81 * np.sin(theta) - 0.5 * omega + u[..., 0]], axis=-1)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        h = self.dt
        k1 = self._f(x, u)
        k2 = self._f(x + 0.5 * h * k1, u)
        k3 = self._f(x + 0.5 * h * k2, u)
        k4 = self._f(x + h * k3, u)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        eps = 1e-6
        ex, eu = np.eye(2), np.eye(1)
        a = np.stack([(self.step(x + eps * e, u) - self.step(x - eps * e, u)) / (2 * eps) for e in ex], axis=-1)
        b = np.stack([(self.step(x, u + eps * e) - self.step(x, u - eps * e)) / (2 * eps) for e in eu], axis=-1)
        return a, b


model = Pendulum()
target = np.array([np.pi / 3, 0.0])
u_target = np.array([9.81 * np.sin(np.pi / 3)])  # torque holding 60 degrees
ctrl = NLMPC(model, horizon=20, Q=np.diag([10.0, 0.1]), R=[[0.01]], P=np.diag([100.0, 1.0]))
x = np.zeros(2)
for k in range(80):
    sol = ctrl.step(x, target, u_target)
    x = model.step(x, sol.u)
    if k % 20 == 0:
        print(f"t={k * model.dt:4.2f} s  theta={np.degrees(x[0]):6.1f} deg  torque={sol.u[0]:5.2f}  ({sol.sqp_iterations} QPs)")
print(f"final angle {np.degrees(x[0]):.2f} deg (target 60), status {sol.status}")
