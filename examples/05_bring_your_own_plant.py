"""Example 5: bring your own model through the model protocol.

Any object with ``nx, nu, dt``, bounds and ``step``/``jacobians`` works with every
controller. Here: a damped pendulum on a fixed pivot, torque-controlled, discretised by
RK4, with Jacobians by finite differences; NLMPC moves it from hanging (0 degrees) to
60 degrees and holds it there.

The protocol is *batched*: ``step(x, u)`` takes ``x`` of shape ``(..., nx)`` and ``u`` of
shape ``(..., nu)`` and returns ``(..., nx)``; ``jacobians(x, u)`` returns
``(..., nx, nx)`` and ``(..., nx, nu)``.  The SQP linearises the whole horizon in one call
this way.  So index states as ``x[..., 0]`` (not ``x[0]``, which is the first *point* of a
batch) and stack along the last axis.  ``check_model`` (which every controller calls)
evaluates the model on a batch of two points and refuses one that does not batch.
Run: ``python examples/05_bring_your_own_plant.py``
"""

import numpy as np

from convexmpc import NLMPC
from convexmpc.model import check_model


class Pendulum:
    """theta'' = -g/l sin(theta) - c theta' + u; state (theta, omega), input torque u."""

    nx, nu, dt = 2, 1, 0.05
    x_min = np.array([-np.pi, -8.0])
    x_max = np.array([np.pi, 8.0])
    u_min = np.array([-12.0])
    u_max = np.array([12.0])

    def _f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        # batched: x (..., 2), u (..., 1) -> (..., 2); x[..., 0] is theta of every point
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
        # central differences of the batched step; column j stacked on the last axis: (..., 2, 2) and (..., 2, 1)
        eps = 1e-6
        ex, eu = np.eye(2), np.eye(1)
        a = np.stack([(self.step(x + eps * e, u) - self.step(x - eps * e, u)) / (2 * eps) for e in ex], axis=-1)
        b = np.stack([(self.step(x, u + eps * e) - self.step(x, u - eps * e)) / (2 * eps) for e in eu], axis=-1)
        return a, b


model = Pendulum()
check_model(model)  # the controllers call it too: a model that does not batch is refused here, with the rule
x_batch = np.zeros((3, 2))  # three states at once
a_batch, b_batch = model.jacobians(x_batch, np.zeros((3, 1)))
print(f"batched: step {model.step(x_batch, np.zeros((3, 1))).shape}, jacobians {a_batch.shape} and {b_batch.shape}")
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
