"""Plants the project has never seen, written for the tests: an exothermic CSTR and a double integrator.

- :func:`cstr`: the classic A -> B reactor (Seborg et al.; Hedengren's APMonitor benchmark):
  states the concentration ``Ca`` (mol/L) and the temperature ``T`` (K), input the jacket
  temperature ``Tc`` (K); time in minutes, ``dt = 0.1`` min.  Open-loop unstable between
  about ``Tc = 300`` and ``305`` K.
- :func:`double_integrator`: position and velocity, input the acceleration; linear.
"""

from __future__ import annotations

import numpy as np

from convexmpc.model import RK4Model

# CSTR parameters (Hedengren, APMonitor "CSTR control" benchmark)
Q_FLOW, V, RHO, CP = 100.0, 100.0, 1000.0, 0.239  # L/min, L, g/L, J/(g K)
MDELH, E_OVER_R, K0, UA = 5.0e4, 8750.0, 7.2e10, 5.0e4  # J/mol, K, 1/min, J/(min K)
CAF, TF = 1.0, 350.0  # mol/L, K


def _cstr_f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    ca, t = x[..., 0], x[..., 1]
    tc = u[..., 0]
    rate = K0 * np.exp(-E_OVER_R / t) * ca
    dca = Q_FLOW / V * (CAF - ca) - rate
    dt = Q_FLOW / V * (TF - t) + MDELH / (RHO * CP) * rate + UA / (V * RHO * CP) * (tc - t)
    return np.stack([dca, dt], axis=-1)


def _cstr_jac(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ca, t = x[..., 0], x[..., 1]
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    k = K0 * np.exp(-E_OVER_R / t)
    dk_dt = k * E_OVER_R / t**2
    a = np.zeros((*lead, 2, 2))
    a[..., 0, 0] = -Q_FLOW / V - k
    a[..., 0, 1] = -dk_dt * ca
    a[..., 1, 0] = MDELH / (RHO * CP) * k
    a[..., 1, 1] = -Q_FLOW / V + MDELH / (RHO * CP) * dk_dt * ca - UA / (V * RHO * CP)
    b = np.zeros((*lead, 2, 1))
    b[..., 1, 0] = UA / (V * RHO * CP)
    return a, b


def cstr(dt: float = 0.1, substeps: int = 2) -> RK4Model:
    """The exothermic CSTR as a model: ``Ca`` in [0, 1] mol/L, ``T`` in [250, 450] K, ``Tc`` in [250, 350] K."""
    return RK4Model(
        _cstr_f,
        _cstr_jac,
        2,
        1,
        dt,
        [0.0, 250.0],
        [1.0, 450.0],
        [250.0],
        [350.0],
        substeps=substeps,
        nominal_state=[0.877, 324.5],
    )


class DoubleIntegrator:
    """``p+ = p + dt v + dt^2/2 a``, ``v+ = v + dt a``; ``|p| <= 10``, ``|v| <= 2``, ``|a| <= 1``."""

    nx, nu = 2, 1

    def __init__(self, dt: float = 0.1) -> None:
        self.dt = dt
        self.A = np.array([[1.0, dt], [0.0, 1.0]])
        self.B = np.array([[0.5 * dt * dt], [dt]])
        self.x_min = np.array([-10.0, -2.0])
        self.x_max = np.array([10.0, 2.0])
        self.u_min = np.array([-1.0])
        self.u_max = np.array([1.0])
        self.nominal_state = np.zeros(2)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(x) @ self.A.T + np.asarray(u) @ self.B.T

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lead = np.shape(x)[:-1]
        return np.broadcast_to(self.A, (*lead, 2, 2)).copy(), np.broadcast_to(self.B, (*lead, 2, 1)).copy()


def double_integrator(dt: float = 0.1) -> DoubleIntegrator:
    """The double integrator as a model."""
    return DoubleIntegrator(dt)
