"""Example 9: track chosen outputs and let the controller find the steady state that reaches them.

An exothermic CSTR (A -> B; states: concentration Ca in mol/L and temperature T in K; input:
the jacket temperature Tc) written here from its ODE through ``convexmpc.model.RK4Model``.
The controller tracks the temperature alone (``outputs=[[0, 1]]``, ``Q`` over that one
output); no input reference is given, so each step it computes the steady state and input
that reach the temperature set-point within the bounds (``sol.x_target``, ``sol.u_target``).
A set-point no steady state in the bounds can reach is tracked as closely as the bounds allow
and flagged (``sol.target_exact`` False, ``sol.reference_outside`` True).
Run: ``python examples/09_outputs_and_targets.py``
"""

import numpy as np

from convexmpc import NLMPC
from convexmpc.model import RK4Model

Q_FLOW, V, RHO, CP, MDELH, E_R, K0, UA, CAF, TF = 100.0, 100.0, 1000.0, 0.239, 5e4, 8750.0, 7.2e10, 5e4, 1.0, 350.0


def f(x, u):  # dx/dt, batched over leading axes; time in minutes
    ca, t, tc = x[..., 0], x[..., 1], u[..., 0]
    r = K0 * np.exp(-E_R / t) * ca
    return np.stack(
        [Q_FLOW / V * (CAF - ca) - r, Q_FLOW / V * (TF - t) + MDELH / (RHO * CP) * r + UA / (V * RHO * CP) * (tc - t)], -1
    )


def jac(x, u):  # (df/dx, df/du)
    ca, t = x[..., 0], x[..., 1]
    k = K0 * np.exp(-E_R / t)
    a = np.zeros((*x.shape[:-1], 2, 2))
    a[..., 0, 0], a[..., 0, 1] = -Q_FLOW / V - k, -k * E_R / t**2 * ca
    a[..., 1, 0] = MDELH / (RHO * CP) * k
    a[..., 1, 1] = -Q_FLOW / V + MDELH / (RHO * CP) * k * E_R / t**2 * ca - UA / (V * RHO * CP)
    b = np.zeros((*x.shape[:-1], 2, 1))
    b[..., 1, 0] = UA / (V * RHO * CP)
    return a, b


reactor = RK4Model(
    f, jac, 2, 1, 0.1, x_min=[0, 250], x_max=[1, 450], u_min=[250], u_max=[350], substeps=2, nominal_state=[0.877, 324.5]
)
ctrl = NLMPC(reactor, horizon=20, outputs=[[0.0, 1.0]], Q=[[1.0]], R=[[0.01]])

x = np.array([0.877, 324.5])
for setpoint in (330.0, 318.0, 500.0):  # the last one is beyond any steady state in the bounds
    for _ in range(60):  # 6 minutes
        sol = ctrl.step(x, [setpoint])
        x = reactor.step(x, sol.u)
    print(
        f"T set-point {setpoint:5.1f} K: T = {x[1]:6.2f} K, Ca = {x[0]:.3f} mol/L, Tc = {sol.u[0]:6.2f} K; "
        f"target T = {sol.x_target[1]:6.2f} K, exact {sol.target_exact}, reference outside {sol.reference_outside}"
    )
