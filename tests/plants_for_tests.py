"""Plants the project has never seen, written for the tests: an exothermic CSTR and a double integrator.

- :func:`cstr`: the classic A -> B reactor (Seborg et al.; Hedengren's APMonitor benchmark):
  states the concentration ``Ca`` (mol/L) and the temperature ``T`` (K), input the jacket
  temperature ``Tc`` (K); time in minutes, ``dt = 0.1`` min.  Open-loop unstable between
  about ``Tc = 300`` and ``305`` K.
- :func:`double_integrator`: position and velocity, input the acceleration; linear.
- :class:`LinearSystem`: any ``x+ = A x + B u`` with ``|x| <= 10``, ``|u| <= 1``.
- :func:`scaled_reactor`: a badly scaled van de Vusse reactor (Klatt-Engell parameters):
  concentrations of order 1 mol/L next to temperatures of order 400 K, a dilution rate of
  order 10 1/h next to a jacket heat duty of order -1e3..-1e4 kJ/h, and a reactor
  temperature bound (1000 K) far above its operating range.

The CasADi twins (:func:`cstr_casadi_ode`, :func:`scaled_reactor_casadi_ode`) are the
same right-hand sides written in CasADi symbols, for the Ipopt oracle of ``tests/nlp_oracle.py``.
"""

from __future__ import annotations

import numpy as np

from convexmpc.model import RK4Model


class LinearSystem:
    """``x+ = A x + B u`` behind the Model protocol (affine), ``|x| <= 10``, ``|u| <= 1``, nominal state 0."""

    affine = True

    def __init__(self, A: np.ndarray, B: np.ndarray) -> None:
        self.A, self.B = A, B
        self.nx, self.nu = B.shape
        self.dt = 1.0
        self.x_min, self.x_max = np.full(self.nx, -10.0), np.full(self.nx, 10.0)
        self.u_min, self.u_max = np.full(self.nu, -1.0), np.full(self.nu, 1.0)
        self.nominal_state = np.zeros(self.nx)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(np.asarray(x) @ self.A.T + np.asarray(u) @ self.B.T)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lead = np.shape(x)[:-1]
        return np.broadcast_to(self.A, (*lead, self.nx, self.nx)), np.broadcast_to(self.B, (*lead, self.nx, self.nu))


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


def cstr_casadi_ode():
    """The CSTR right-hand side ``f(x, u)`` of :func:`cstr` as a ``casadi.Function`` (same parameters)."""
    import casadi as ca

    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    ca_, t, tc = x[0], x[1], u[0]
    rate = K0 * ca.exp(-E_OVER_R / t) * ca_
    dca = Q_FLOW / V * (CAF - ca_) - rate
    dt = Q_FLOW / V * (TF - t) + MDELH / (RHO * CP) * rate + UA / (V * RHO * CP) * (tc - t)
    return ca.Function("cstr_f", [x, u], [ca.vertcat(dca, dt)], ["x", "u"], ["dxdt"])


def cstr_steady_state(t: float) -> tuple[np.ndarray, np.ndarray]:
    """The CSTR's equilibrium ``(x_s, u_s)`` at reactor temperature ``t`` (K): ``Ca`` and ``Tc`` from ``f = 0``."""
    k = K0 * np.exp(-E_OVER_R / t)
    ca_s = Q_FLOW / V * CAF / (Q_FLOW / V + k)
    tc = t - (Q_FLOW / V * (TF - t) + MDELH / (RHO * CP) * k * ca_s) / (UA / (V * RHO * CP))
    return np.array([ca_s, t]), np.array([tc])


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


# Van de Vusse reactor A -> B -> C, 2 A -> D (Klatt and Engell 1998; the parameters of do-mpc's CSTR example),
# temperatures in K, time in hours.
VDV_K10, VDV_K20, VDV_K30 = 1.287e12, 1.287e12, 9.043e9  # 1/h, 1/h, L/(mol h)
VDV_E1, VDV_E2, VDV_E3 = 9758.3, 9758.3, 8560.0  # activation energies over R, K
VDV_DH_AB, VDV_DH_BC, VDV_DH_AD = 4.2, -11.0, -41.85  # kJ/mol
VDV_RHO, VDV_CP, VDV_CPK = 0.9342, 3.01, 2.0  # kg/L, kJ/(kg K), kJ/(kg K)
VDV_AR, VDV_VR, VDV_MK, VDV_KW = 0.215, 10.01, 5.0, 4032.0  # m^2, L, kg, kJ/(h m^2 K)
VDV_CA0, VDV_TIN = 5.1, 378.05  # mol/L, K (104.9 degC)


def _vdv_rates(t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Rate constants and their temperature derivatives ``k E / T^2``."""
    k1 = VDV_K10 * np.exp(-VDV_E1 / t)
    k2 = VDV_K20 * np.exp(-VDV_E2 / t)
    k3 = VDV_K30 * np.exp(-VDV_E3 / t)
    return k1, k2, k3, k1 * VDV_E1 / t**2, k2 * VDV_E2 / t**2, k3 * VDV_E3 / t**2


def _vdv_f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    ca, cb, t, tk = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    dil, qk = u[..., 0], u[..., 1]
    k1, k2, k3, *_ = _vdv_rates(t)
    rcp = VDV_RHO * VDV_CP
    ua = VDV_KW * VDV_AR
    dca = dil * (VDV_CA0 - ca) - k1 * ca - k3 * ca**2
    dcb = -dil * cb + k1 * ca - k2 * cb
    dt = (
        dil * (VDV_TIN - t)
        - (k1 * ca * VDV_DH_AB + k2 * cb * VDV_DH_BC + k3 * ca**2 * VDV_DH_AD) / rcp
        + ua * (tk - t) / (rcp * VDV_VR)
    )
    dtk = (qk + ua * (t - tk)) / (VDV_MK * VDV_CPK)
    return np.stack(np.broadcast_arrays(dca, dcb, dt, dtk), axis=-1)


def _vdv_jac(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ca, cb, t = x[..., 0], x[..., 1], x[..., 2]
    dil = u[..., 0]
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    k1, k2, k3, d1, d2, d3 = _vdv_rates(t)
    rcp = VDV_RHO * VDV_CP
    ua = VDV_KW * VDV_AR
    a = np.zeros((*lead, 4, 4))
    a[..., 0, 0] = -dil - k1 - 2.0 * k3 * ca
    a[..., 0, 2] = -d1 * ca - d3 * ca**2
    a[..., 1, 0] = k1
    a[..., 1, 1] = -dil - k2
    a[..., 1, 2] = d1 * ca - d2 * cb
    a[..., 2, 0] = -(k1 * VDV_DH_AB + 2.0 * k3 * ca * VDV_DH_AD) / rcp
    a[..., 2, 1] = -k2 * VDV_DH_BC / rcp
    a[..., 2, 2] = -dil - (d1 * ca * VDV_DH_AB + d2 * cb * VDV_DH_BC + d3 * ca**2 * VDV_DH_AD) / rcp - ua / (rcp * VDV_VR)
    a[..., 2, 3] = ua / (rcp * VDV_VR)
    a[..., 3, 2] = ua / (VDV_MK * VDV_CPK)
    a[..., 3, 3] = -ua / (VDV_MK * VDV_CPK)
    b = np.zeros((*lead, 4, 2))
    b[..., 0, 0] = VDV_CA0 - ca
    b[..., 1, 0] = -cb
    b[..., 2, 0] = VDV_TIN - t
    b[..., 3, 1] = 1.0 / (VDV_MK * VDV_CPK)
    return a, b


#: The scaled reactor's bounds: ``cA``, ``cB`` (mol/L), ``T``, ``TK`` (K); ``F/V`` (1/h), ``Qk`` (kJ/h).
VDV_X_MIN = (0.0, 0.0, 323.15, 323.15)
VDV_X_MAX = (5.1, 2.0, 1000.0, 413.15)
VDV_U_MIN = (5.0, -8500.0)
VDV_U_MAX = (100.0, 0.0)


def scaled_reactor_steady_state(u: tuple[float, float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scaled reactor's equilibrium ``(x_s, u_s)`` under the constant input ``u`` (Newton from the design point)."""
    uv = np.asarray(u, dtype=np.float64)
    x = np.array([2.14, 1.09, 387.34, 386.06])
    for _ in range(50):
        dx = np.linalg.solve(_vdv_jac(x, uv)[0], -_vdv_f(x, uv))
        x = x + dx
        if np.abs(dx).max() < 1e-12 * (1.0 + np.abs(x).max()):
            break
    return x, uv.copy()


def scaled_reactor(dt: float = 0.005, substeps: int = 2, t_max: float = 1000.0, *, nominal: bool = True) -> RK4Model:
    r"""A badly scaled nonlinear plant: the van de Vusse reactor of Klatt and Engell (1998), in K and hours.

    Reactions ``A -> B -> C`` and ``2 A -> D`` in a jacketed CSTR (the parameters of
    do-mpc's CSTR example, feed at 104.9 degC as in the original benchmark):

    .. math::

        \dot c_A &= F (c_{A0} - c_A) - k_1 c_A - k_3 c_A^2 \\
        \dot c_B &= -F c_B + k_1 c_A - k_2 c_B \\
        \dot T &= F (T_{in} - T) - \frac{k_1 c_A \Delta H_{AB} + k_2 c_B \Delta H_{BC}
                   + k_3 c_A^2 \Delta H_{AD}}{\rho c_p} + \frac{k_w A_R (T_K - T)}{\rho c_p V_R} \\
        \dot T_K &= \frac{\dot Q_K + k_w A_R (T - T_K)}{m_K c_{pK}}

    with Arrhenius rates ``k_i = k_{i0} exp(-E_i / T)``.  States ``x = (cA, cB, T, TK)``
    (mol/L, mol/L, K, K: orders 1, 1, 400, 400), inputs ``u = (F, Qk)``: the dilution rate
    ``F = V̇/V_R`` in [5, 100] 1/h (order 10) and the jacket heat duty ``Qk`` in
    [-8500, 0] kJ/h (order 10^4).  Time in hours, ``dt = 0.005`` h (18 s), two RK4
    sub-steps (the fastest mode, about -50 1/h at high flow, is well resolved).

    The design point (Klatt-Engell's optimum) ``u = (14.19, -1113.5)``, ``x = (2.14, 1.09,
    387.34, 386.06)`` is the ``nominal_state``; it is open-loop stable (slowest eigenvalue
    about -13.7 1/h).  The reactor temperature's upper bound ``t_max`` defaults to
    1000 K, far above the operating range (375-395 K): the midpoint of the state bounds
    (T = 661.6 K) makes ``k_1 dt`` about 2.5e3, so an RK4 step from there explodes (the
    trap of a setup linearisation at the bound midpoint).  ``t_max=413.15`` (140 degC, the
    jacket's bound) is the tightened variant.  ``nominal=False`` leaves ``nominal_state``
    unset (as a user who gives none: controllers then set up at the bound midpoint).
    Jacobians analytic.
    """
    x_max = list(VDV_X_MAX)
    x_max[2] = float(t_max)
    return RK4Model(
        _vdv_f,
        _vdv_jac,
        4,
        2,
        dt,
        VDV_X_MIN,
        x_max,
        VDV_U_MIN,
        VDV_U_MAX,
        substeps=substeps,
        nominal_state=[2.14, 1.09, 387.34, 386.06] if nominal else None,
    )


def scaled_reactor_casadi_ode():
    """The scaled reactor's right-hand side ``f(x, u)`` as a ``casadi.Function`` (same parameters)."""
    import casadi as ca

    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    ca_, cb, t, tk = x[0], x[1], x[2], x[3]
    dil, qk = u[0], u[1]
    k1 = VDV_K10 * ca.exp(-VDV_E1 / t)
    k2 = VDV_K20 * ca.exp(-VDV_E2 / t)
    k3 = VDV_K30 * ca.exp(-VDV_E3 / t)
    rcp = VDV_RHO * VDV_CP
    ua = VDV_KW * VDV_AR
    dca = dil * (VDV_CA0 - ca_) - k1 * ca_ - k3 * ca_**2
    dcb = -dil * cb + k1 * ca_ - k2 * cb
    dt = (
        dil * (VDV_TIN - t)
        - (k1 * ca_ * VDV_DH_AB + k2 * cb * VDV_DH_BC + k3 * ca_**2 * VDV_DH_AD) / rcp
        + ua * (tk - t) / (rcp * VDV_VR)
    )
    dtk = (qk + ua * (t - tk)) / (VDV_MK * VDV_CPK)
    return ca.Function("scaled_reactor_f", [x, u], [ca.vertcat(dca, dcb, dt, dtk)], ["x", "u"], ["dxdt"])
