"""Tests of plants.QuadrupleTank and convexmpc.model.linearization against independent oracles.

The oracles are the paper's equations (10-13) with the Table 1 numbers written out again
here, the paper's Table 3, the figures in /work/shared/reference/qtp-facts.md, finite
differences, scipy's ODE integrator and scipy's ZOH discretisation.  Nothing below
compares against numbers printed by our own code.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve, least_squares, lsq_linear
from scipy.signal import cont2discrete

from convexmpc.errors import (
    BoundsError,
    ConfigurationError,
    ConvexMPCError,
    DimensionError,
    NotFiniteError,
    SolverError,
    WeightError,
)
from convexmpc.model.linearization import AffineModel, linearize_step, linearize_zoh, steady_input, zoh
from convexmpc.model.protocol import ContinuousModel, Model
from convexmpc.model.protocol import step_and_jacobians as protocol_step_and_jacobians
from plants import NOMINAL_LEVELS, QuadrupleTank, TankParameters

# --------------------------------------------------------------------------------------
# Independent oracle: paper eqs. (10)-(13) with Table 1 numbers, written out by hand.
# --------------------------------------------------------------------------------------
S_REF = 0.06  # m²
A_REF = (1.31e-4, 1.51e-4, 9.27e-5, 8.82e-5)  # m²
GA_REF = 0.3
GB_REF = 0.4
G_REF = 9.81
H_MIN_REF = np.array([0.2, 0.2, 0.2, 0.2])
H_MAX_REF = np.array([1.36, 1.36, 1.30, 1.30])
Q_MIN_REF = np.array([0.0, 0.0])
Q_MAX_REF = np.array([3.26, 4.0])
H0 = np.array([0.65, 0.66, 0.65, 0.66])
Q_NOMINAL = np.array([1.63, 2.00])

TABLE3 = [
    # (h1, h2), (x3, x4, u1, u2) from the paper's Table 3
    ((0.65, 0.65), (0.652, 0.664, 1.637, 1.988)),
    ((0.30, 0.30), (0.301, 0.306, 1.112, 1.351)),
    ((0.50, 0.75), (0.305, 1.200, 2.201, 1.361)),
    ((0.90, 0.75), (1.062, 0.579, 1.528, 2.539)),
]


def f_ref(h, q, ga=GA_REF, gb=GB_REF, sqrt=math.sqrt):
    """Right-hand side of eqs. (10)-(13) for one state (levels above the regularisation)."""
    h1, h2, h3, h4 = (float(v) for v in h)
    qa, qb = (float(v) / 3600.0 for v in q)
    a1, a2, a3, a4 = A_REF
    r = math.sqrt(2.0 * G_REF)
    return np.array(
        [
            (-a1 * r * sqrt(h1) + a3 * r * sqrt(h3) + ga * qa) / S_REF,
            (-a2 * r * sqrt(h2) + a4 * r * sqrt(h4) + gb * qb) / S_REF,
            (-a3 * r * sqrt(h3) + (1.0 - gb) * qb) / S_REF,
            (-a4 * r * sqrt(h4) + (1.0 - ga) * qa) / S_REF,
        ]
    )


def jac_ref(h, ga=GA_REF, gb=GB_REF):
    """Analytic Jacobians of :func:`f_ref` (levels above the regularisation)."""
    a1, a2, a3, a4 = A_REF
    r = math.sqrt(2.0 * G_REF)
    d = [a * r / (2.0 * math.sqrt(float(x)) * S_REF) for a, x in zip((a1, a2, a3, a4), h, strict=True)]
    a = np.array(
        [
            [-d[0], 0.0, d[2], 0.0],
            [0.0, -d[1], 0.0, d[3]],
            [0.0, 0.0, -d[2], 0.0],
            [0.0, 0.0, 0.0, -d[3]],
        ]
    )
    return a, b_ref(ga, gb)


def b_ref(ga=GA_REF, gb=GB_REF):
    """Input matrix of eqs. (10)-(13), m/s per m³/h (independent of the levels)."""
    return np.array([[ga, 0.0], [0.0, gb], [0.0, 1.0 - gb], [1.0 - ga, 0.0]]) / (3600.0 * S_REF)


def steady_ref(h1, h2, ga=GA_REF, gb=GB_REF):
    """Independent static solution of f_ref = 0 given (h1, h2).

    The equations are linear in (sqrt(h3), sqrt(h4), qa, qb): solve that 4x4 system.
    """
    a1, a2, a3, a4 = A_REF
    r = math.sqrt(2.0 * G_REF)
    m = np.array(
        [
            [a3 * r, 0.0, ga / 3600.0, 0.0],
            [0.0, a4 * r, 0.0, gb / 3600.0],
            [a3 * r, 0.0, 0.0, -(1.0 - gb) / 3600.0],
            [0.0, a4 * r, -(1.0 - ga) / 3600.0, 0.0],
        ]
    )
    rhs = np.array([a1 * r * math.sqrt(h1), a2 * r * math.sqrt(h2), 0.0, 0.0])
    s3, s4, qa, qb = np.linalg.solve(m, rhs)
    assert s3 >= 0 and s4 >= 0
    return np.array([h1, h2, s3**2, s4**2]), np.array([qa, qb])


def random_points(seed, n, lo=H_MIN_REF, hi=H_MAX_REF):
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, size=(n, 4)), rng.uniform(Q_MIN_REF, Q_MAX_REF, size=(n, 2))


def fd_jacobian(fun, z, eps):
    """Central finite-difference Jacobian of ``fun`` with respect to the vector ``z``."""
    z = np.asarray(z, dtype=np.float64)
    cols = []
    for j in range(z.size):
        e = np.zeros_like(z)
        e[j] = eps
        cols.append((fun(z + e) - fun(z - e)) / (2.0 * eps))
    return np.stack(cols, axis=-1)


def assert_jac_close(got, want, rel):
    scale = np.max(np.abs(want))
    np.testing.assert_allclose(got, want, rtol=rel, atol=rel * scale)


@pytest.fixture(scope="module")
def plant():
    return QuadrupleTank()


@pytest.fixture(scope="module")
def equilibrium_163_200(plant):
    """Equilibrium for q = (1.63, 2.00), found with fsolve on plant.derivatives."""
    x, _, ier, msg = fsolve(lambda x: plant.derivatives(x, Q_NOMINAL) * 1e3, H0, xtol=1e-14, full_output=True)
    assert ier == 1, msg
    return x


# --------------------------------------------------------------------------------------
# 0. The model equations themselves and the defaults
# --------------------------------------------------------------------------------------
def test_default_parameters_are_table1():
    p = TankParameters()
    assert p.S == S_REF
    np.testing.assert_array_equal(p.a, A_REF)
    assert (p.gamma_a, p.gamma_b, p.g) == (GA_REF, GB_REF, G_REF)
    plant = QuadrupleTank()
    np.testing.assert_array_equal(plant.x_min, H_MIN_REF)
    np.testing.assert_array_equal(plant.x_max, H_MAX_REF)
    np.testing.assert_array_equal(plant.u_min, Q_MIN_REF)
    np.testing.assert_array_equal(plant.u_max, Q_MAX_REF)
    np.testing.assert_array_equal(plant.nominal_state, H0)
    np.testing.assert_array_equal(NOMINAL_LEVELS, H0)
    assert plant.dt == 5.0 and plant.nx == 4 and plant.nu == 2
    assert isinstance(plant, Model) and isinstance(plant, ContinuousModel)


def test_bound_arrays_are_read_only(plant):
    for arr in (plant.x_min, plant.x_max, plant.u_min, plant.u_max, plant.nominal_state):
        with pytest.raises(ValueError):
            arr[0] = 123.0
    np.testing.assert_array_equal(QuadrupleTank().x_min, H_MIN_REF)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_derivatives_equal_paper_equations(plant, seed):
    x, u = random_points(seed, 20, lo=np.full(4, 1.001e-3), hi=np.full(4, 1.5))
    for xi, ui in zip(x, u, strict=True):
        np.testing.assert_allclose(plant.derivatives(xi, ui), f_ref(xi, ui), rtol=0, atol=1e-15)
    # batched call gives the same rows
    want = np.array([f_ref(xi, ui) for xi, ui in zip(x, u, strict=True)])
    np.testing.assert_allclose(plant.derivatives(x, u), want, rtol=0, atol=1e-15)


def test_derivatives_just_above_regularisation(plant):
    h = np.array([1.0000001e-3, 2e-3, 1.5e-3, 1.0001e-3])
    u = np.array([0.7, 3.1])
    np.testing.assert_allclose(plant.derivatives(h, u), f_ref(h, u), rtol=0, atol=1e-15)


# --------------------------------------------------------------------------------------
# 1. Table 3 steady states
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(("ref", "paper"), TABLE3, ids=["ref1", "ref2", "ref3", "ref4"])
def test_table3_steady_states(plant, ref, paper):
    x, u = plant.steady_state(*ref)
    assert x.shape == (4,) and u.shape == (2,)
    np.testing.assert_array_equal(x[:2], ref)
    np.testing.assert_allclose([x[2], x[3], u[0], u[1]], paper, rtol=0, atol=1e-3)
    assert np.max(np.abs(plant.derivatives(x, u))) < 1e-12
    assert np.max(np.abs(f_ref(x, u))) < 1e-12
    # and the independent static solution
    x_o, u_o = steady_ref(*ref)
    np.testing.assert_allclose(x, x_o, rtol=0, atol=1e-10)
    np.testing.assert_allclose(u, u_o, rtol=0, atol=1e-10)
    # an equilibrium is a fixed point of the discrete step too
    np.testing.assert_allclose(plant.step(x, u), x, rtol=0, atol=1e-13)


def test_steady_state_docstring_example(plant):
    _, u = plant.steady_state(0.5, 0.75)
    np.testing.assert_array_equal(np.round(u, 3), [2.201, 1.361])


# --------------------------------------------------------------------------------------
# 2. qtp-facts figures
# --------------------------------------------------------------------------------------
def test_equilibrium_for_nominal_flows(equilibrium_163_200):
    # qtp-facts: h ≈ (0.654, 0.650, 0.659, 0.658)
    np.testing.assert_allclose(equilibrium_163_200, [0.654, 0.650, 0.659, 0.658], rtol=0, atol=1e-3)
    assert np.max(np.abs(f_ref(equilibrium_163_200, Q_NOMINAL))) < 1e-12


def test_continuous_jacobian_qtp_facts(plant, equilibrium_163_200):
    a, b = plant.continuous_jacobians(equilibrium_163_200, Q_NOMINAL)
    assert a.shape == (4, 4) and b.shape == (4, 2)
    expected = {(0, 0): -0.00598, (0, 2): 0.004215, (1, 1): -0.006914, (1, 3): 0.004013, (2, 2): -0.004215, (3, 3): -0.004013}
    for (i, j), v in expected.items():
        assert a[i, j] == pytest.approx(v, abs=5e-6), (i, j)
    mask = np.ones((4, 4), dtype=bool)
    for i, j in expected:
        mask[i, j] = False
    np.testing.assert_array_equal(a[mask], 0.0)
    b_expected = np.array([[1.389e-3, 0.0], [0.0, 1.852e-3], [0.0, 2.778e-3], [3.241e-3, 0.0]])
    np.testing.assert_allclose(b, b_expected, rtol=0, atol=1e-6)
    # and against the analytic oracle, tightly
    a_o, b_o = jac_ref(equilibrium_163_200)
    np.testing.assert_allclose(a, a_o, rtol=1e-13, atol=1e-18)
    np.testing.assert_allclose(b, b_o, rtol=1e-13, atol=1e-18)


def test_zoh_diagonal_qtp_facts(plant, equilibrium_163_200):
    a, b = plant.continuous_jacobians(equilibrium_163_200, Q_NOMINAL)
    ad, _, _ = zoh(a, b, 5.0)
    np.testing.assert_allclose(np.diag(ad), [0.9705, 0.9660, 0.9791, 0.9801], rtol=0, atol=2e-4)
    # upper-triangular a: the diagonal of e^{a dt} is e^{a_ii dt}
    np.testing.assert_allclose(np.diag(ad), np.exp(5.0 * np.diag(a)), rtol=1e-13)


def test_static_gain_qtp_facts(plant, equilibrium_163_200):
    a, b = plant.continuous_jacobians(equilibrium_163_200, Q_NOMINAL)
    c = np.eye(4)[:2]
    gain = -c @ np.linalg.solve(a, b)
    np.testing.assert_allclose(gain, [[0.232, 0.465], [0.469, 0.268]], rtol=0, atol=2e-3)
    # RGA diagonal element -0.4 (qtp-facts): the wrong pairing for decentralised control
    rga = gain * np.linalg.inv(gain).T
    assert rga[0, 0] == pytest.approx(-0.4, abs=0.01)


def transmission_zeros(a, b):
    c = np.eye(4)[:2]
    m = np.block([[a, b], [c, np.zeros((2, 2))]])
    n = scipy.linalg.block_diag(np.eye(4), np.zeros((2, 2)))
    w = scipy.linalg.eigvals(m, n)
    return np.sort(w[np.isfinite(w)].real)


def test_non_minimum_phase_zero_qtp_facts(plant):
    # qtp-facts: RHP transmission zero near +0.0036 rad/s at h0, +0.0053 at (0.3, 0.3)
    for h, z_expected in ((H0, 0.0036), (np.full(4, 0.3), 0.0053)):
        a, b = plant.continuous_jacobians(h, Q_NOMINAL)
        z = transmission_zeros(a, b)
        assert z.size == 2
        assert z.max() == pytest.approx(z_expected, abs=1e-4)
        assert z.min() < 0


def test_nominal_point_residual(plant):
    r = plant.derivatives(H0, Q_NOMINAL)
    assert 3e-5 < np.max(np.abs(r)) < 1e-4
    np.testing.assert_allclose(r, f_ref(H0, Q_NOMINAL), rtol=0, atol=1e-15)


# --------------------------------------------------------------------------------------
# 3. Jacobians vs finite differences
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [10, 11, 12, 13])
def test_continuous_jacobians_vs_finite_differences(plant, seed):
    x, u = random_points(seed, 5)
    for xi, ui in zip(x, u, strict=True):
        a, b = plant.continuous_jacobians(xi, ui)
        a_fd = fd_jacobian(lambda z, ui=ui: plant.derivatives(z, ui), xi, 1e-6)
        b_fd = fd_jacobian(lambda z, xi=xi: plant.derivatives(xi, z), ui, 1e-4)
        assert_jac_close(a, a_fd, 1e-7)
        assert_jac_close(b, b_fd, 1e-7)
        a_o, b_o = jac_ref(xi)
        np.testing.assert_allclose(a, a_o, rtol=1e-13, atol=1e-18)
        np.testing.assert_allclose(b, b_o, rtol=1e-13, atol=1e-18)


def test_continuous_jacobians_batched(plant):
    x, u = random_points(20, 5)
    a, b = plant.continuous_jacobians(x, u)
    assert a.shape == (5, 4, 4) and b.shape == (5, 4, 2)
    for k in range(5):
        a_k, b_k = plant.continuous_jacobians(x[k], u[k])
        np.testing.assert_allclose(a[k], a_k, rtol=1e-15, atol=0)
        np.testing.assert_allclose(b[k], b_k, rtol=1e-15, atol=0)
        a_fd = fd_jacobian(lambda z, k=k: plant.derivatives(z, u[k]), x[k], 1e-6)
        assert_jac_close(a[k], a_fd, 1e-7)
    b[0, 0, 0] = 99.0  # returned arrays are owned copies
    assert plant.continuous_jacobians(x, u)[1][0, 0, 0] != 99.0


@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize("seed", [30, 31])
def test_rk4_jacobians_vs_finite_differences(seed, substeps):
    plant = QuadrupleTank(substeps=substeps)
    x, u = random_points(seed, 4)
    for xi, ui in zip(x, u, strict=True):
        a_fd = fd_jacobian(lambda z, ui=ui: plant.step(z, ui), xi, 1e-5)
        b_fd = fd_jacobian(lambda z, xi=xi: plant.step(xi, z), ui, 1e-4)
        a, b = plant.jacobians(xi, ui)
        assert a.shape == (4, 4) and b.shape == (4, 2)
        assert_jac_close(a, a_fd, 1e-7)
        assert_jac_close(b, b_fd, 1e-7)
        x_next, a2, b2 = plant.step_and_jacobians(xi, ui)
        np.testing.assert_allclose(x_next, plant.step(xi, ui), rtol=0, atol=1e-15)
        np.testing.assert_allclose(a2, a, rtol=0, atol=0)
        np.testing.assert_allclose(b2, b, rtol=0, atol=0)


@pytest.mark.parametrize("substeps", [1, 3])
def test_rk4_jacobians_batched(substeps):
    plant = QuadrupleTank(substeps=substeps)
    x, u = random_points(40, 5)
    x_next, a, b = plant.step_and_jacobians(x, u)
    assert x_next.shape == (5, 4) and a.shape == (5, 4, 4) and b.shape == (5, 4, 2)
    np.testing.assert_allclose(x_next, plant.step(x, u), rtol=0, atol=1e-15)
    a_j, b_j = plant.jacobians(x, u)
    np.testing.assert_allclose(a_j, a, rtol=0, atol=0)
    np.testing.assert_allclose(b_j, b, rtol=0, atol=0)
    for k in range(5):
        a_fd = fd_jacobian(lambda z, k=k: plant.step(z, u[k]), x[k], 1e-5)
        b_fd = fd_jacobian(lambda z, k=k: plant.step(x[k], z), u[k], 1e-4)
        assert_jac_close(a[k], a_fd, 1e-7)
        assert_jac_close(b[k], b_fd, 1e-7)


def test_rk4_jacobians_broadcast_single_state_many_inputs(plant):
    _, u = random_points(41, 5)
    x = H0
    x_next, a, b = plant.step_and_jacobians(x, u)
    assert x_next.shape == (5, 4) and a.shape == (5, 4, 4) and b.shape == (5, 4, 2)
    for k in range(5):
        xk, ak, bk = plant.step_and_jacobians(x, u[k])
        np.testing.assert_allclose(x_next[k], xk, rtol=1e-15, atol=0)
        np.testing.assert_allclose(a[k], ak, rtol=1e-14, atol=1e-17)
        np.testing.assert_allclose(b[k], bk, rtol=1e-14, atol=1e-17)


def test_protocol_step_and_jacobians_helper(plant):
    class StepOnly:
        """Wrapper without a combined method: the helper must call step and jacobians."""

        nx, nu, dt = 4, 2, 5.0
        x_min, x_max, u_min, u_max = plant.x_min, plant.x_max, plant.u_min, plant.u_max

        def step(self, x, u):
            return plant.step(x, u)

        def jacobians(self, x, u):
            return plant.jacobians(x, u)

    x, u = H0, Q_NOMINAL
    for model in (plant, StepOnly()):
        x_next, a, b = protocol_step_and_jacobians(model, x, u)
        np.testing.assert_allclose(x_next, plant.step(x, u), rtol=0, atol=1e-15)
        a_fd = fd_jacobian(lambda z: plant.step(z, u), x, 1e-5)
        assert_jac_close(a, a_fd, 1e-7)
        assert b.shape == (4, 2)


# --------------------------------------------------------------------------------------
# 4. ZOH and the affine model
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [50, 51, 52])
def test_zoh_matches_scipy_cont2discrete(plant, seed):
    x, u = random_points(seed, 1)
    a, b = plant.continuous_jacobians(x[0], u[0])
    f0 = plant.derivatives(x[0], u[0])
    for dt in (5.0, 0.7):
        ad, bd, ed = zoh(a, b, dt, f0)
        ad_s, bd_s, *_ = cont2discrete((a, b, np.eye(4), np.zeros((4, 2))), dt, method="zoh")
        np.testing.assert_allclose(ad, ad_s, rtol=0, atol=1e-12)
        np.testing.assert_allclose(bd, bd_s, rtol=0, atol=1e-12)
        # the drift is an extra constant input of value 1 with column f0
        _, bf_s, *_ = cont2discrete((a, f0[:, None], np.eye(4), np.zeros((4, 1))), dt, method="zoh")
        np.testing.assert_allclose(ed, bf_s[:, 0], rtol=0, atol=1e-12)
        _, _, ed_none = zoh(a, b, dt)
        np.testing.assert_array_equal(ed_none, 0.0)


def linearised_ivp(a, b, f0, x0, u0, x_start, u, dt):
    """Exact (tight-tolerance) solution of d/dt x = a (x - x0) + b (u - u0) + f0."""
    sol = solve_ivp(
        lambda t, y: a @ (y - x0) + b @ (u - u0) + f0,
        (0.0, dt),
        x_start,
        method="DOP853",
        rtol=1e-12,
        atol=1e-14,
    )
    assert sol.success
    return sol.y[:, -1]


def test_linearize_zoh_affine_term_is_exact(plant):
    x0, u0 = H0, Q_NOMINAL  # not an equilibrium: f0 is nonzero
    model = linearize_zoh(plant, x0, u0)
    assert isinstance(model, AffineModel)
    assert model.dt == plant.dt
    np.testing.assert_array_equal(model.x_lin, x0)
    np.testing.assert_array_equal(model.u_lin, u0)
    a, b = jac_ref(x0)
    f0 = f_ref(x0, u0)
    want = linearised_ivp(a, b, f0, x0, u0, x0, u0, plant.dt)
    np.testing.assert_allclose(model.predict(x0, u0), want, rtol=0, atol=1e-12)
    # the residual moves the state by ~f0 dt; dropping c would lose it
    assert np.max(np.abs(model.predict(x0, u0) - x0)) > 1e-4
    rng = np.random.default_rng(60)
    for _ in range(3):
        x = x0 + rng.uniform(-0.05, 0.05, 4)
        u = u0 + rng.uniform(-0.5, 0.5, 2)
        want = linearised_ivp(a, b, f0, x0, u0, x, u, plant.dt)
        np.testing.assert_allclose(model.predict(x, u), want, rtol=0, atol=1e-12)


def test_linearize_zoh_is_close_to_the_plant_near_the_point(plant):
    x0, u0 = H0, Q_NOMINAL
    model = linearize_zoh(plant, x0, u0)
    assert np.max(np.abs(model.predict(x0, u0) - plant.step(x0, u0))) < 1e-8
    rng = np.random.default_rng(61)
    for _ in range(5):
        d = rng.choice([-1.0, 1.0], size=4) * 1e-3
        x = x0 + d
        err = np.max(np.abs(model.predict(x, u0) - plant.step(x, u0)))
        assert err < 1e-6


def test_linearize_step_is_first_order_taylor(plant):
    x0, u0 = H0, Q_NOMINAL
    model = linearize_step(plant, x0, u0)
    np.testing.assert_allclose(model.predict(x0, u0), plant.step(x0, u0), rtol=0, atol=1e-15)
    a_fd = fd_jacobian(lambda z: plant.step(z, u0), x0, 1e-5)
    assert_jac_close(model.A, a_fd, 1e-7)
    errs = []
    for delta in (1e-2, 5e-3):
        x = x0 + delta
        errs.append(np.max(np.abs(model.predict(x, u0) - plant.step(x, u0))))
    assert errs[0] < 1e-5
    assert errs[0] / errs[1] == pytest.approx(4.0, rel=0.05)  # error is second order


# --------------------------------------------------------------------------------------
# 5. RK4 accuracy
# --------------------------------------------------------------------------------------
def exact_step(plant, x, u, dt):
    sol = solve_ivp(lambda t, y: plant.derivatives(y, u), (0.0, dt), x, method="DOP853", rtol=1e-11, atol=1e-13)
    assert sol.success
    return sol.y[:, -1]


@pytest.mark.parametrize("k", range(4))
def test_rk4_step_accuracy_at_table3_points(plant, k):
    x, u_own = plant.steady_state(*TABLE3[k][0])
    _, u_next = plant.steady_state(*TABLE3[(k + 1) % 4][0])
    for u in (u_next, plant.u_min, plant.u_max):
        np.testing.assert_allclose(plant.step(x, u), exact_step(plant, x, u, plant.dt), rtol=0, atol=1e-8)
    np.testing.assert_allclose(plant.step(x, u_own), x, rtol=0, atol=1e-13)


@pytest.mark.parametrize("seed", [70, 71])
def test_rk4_step_accuracy_at_random_points(plant, seed):
    x, u = random_points(seed, 6)
    for xi, ui in zip(x, u, strict=True):
        np.testing.assert_allclose(plant.step(xi, ui), exact_step(plant, xi, ui, plant.dt), rtol=0, atol=1e-8)


def test_substeps_and_dt():
    x, u = random_points(72, 1)
    p3 = QuadrupleTank(substeps=3)
    np.testing.assert_allclose(p3.step(x[0], u[0]), exact_step(p3, x[0], u[0], 5.0), rtol=0, atol=1e-10)
    p2 = QuadrupleTank(dt=2.0)
    np.testing.assert_allclose(p2.step(x[0], u[0]), exact_step(p2, x[0], u[0], 2.0), rtol=0, atol=1e-10)


# --------------------------------------------------------------------------------------
# 6. Batching
# --------------------------------------------------------------------------------------
def test_step_batch_equals_row_by_row(plant):
    x, u = random_points(80, 7)
    out = plant.step(x, u)
    assert out.shape == (7, 4)
    for k in range(7):
        np.testing.assert_allclose(out[k], plant.step(x[k], u[k]), rtol=1e-15, atol=0)
    # extra leading axes
    out3 = plant.step(x.reshape(7, 1, 4), u.reshape(7, 1, 2))
    assert out3.shape == (7, 1, 4)
    np.testing.assert_allclose(out3[:, 0], out, rtol=1e-15, atol=0)
    # one input for all states
    out_b = plant.step(x, u[0])
    for k in range(7):
        np.testing.assert_allclose(out_b[k], plant.step(x[k], u[0]), rtol=1e-15, atol=0)


def test_step_does_not_mutate_inputs(plant):
    x, u = random_points(81, 7)
    x_copy, u_copy = x.copy(), u.copy()
    plant.step(x, u)
    plant.step_and_jacobians(x, u)
    np.testing.assert_array_equal(x, x_copy)
    np.testing.assert_array_equal(u, u_copy)


def test_step_accepts_lists(plant):
    np.testing.assert_array_equal(plant.step(list(H0), list(Q_NOMINAL)), plant.step(H0, Q_NOMINAL))


# --------------------------------------------------------------------------------------
# 7. Near-empty tanks
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("level", [0.0, -1e-9, -1e-6, -1e-3, 1e-5, 5e-4, 1e-3])
@pytest.mark.parametrize("flow", ["zero", "max"])
@pytest.mark.parametrize("substeps", [1, 3])
def test_near_empty_is_finite_and_silent(level, flow, substeps):
    plant = QuadrupleTank(substeps=substeps)
    x = np.full(4, level)
    u = np.zeros(2) if flow == "zero" else np.array(plant.u_max)
    with warnings.catch_warnings(), np.errstate(divide="raise", invalid="raise", over="raise"):
        warnings.simplefilter("error")
        outs = [
            plant.step(x, u),
            *plant.step_and_jacobians(x, u),
            *plant.jacobians(x, u),
            plant.derivatives(x, u),
            *plant.continuous_jacobians(x, u),
        ]
        # mixed: one empty tank among full ones, and a batch
        xm = np.array([[level, 0.65, level, 0.66], [0.65, level, 0.65, level]])
        outs += [plant.step(xm, u), *plant.step_and_jacobians(xm, np.stack([u, u]))]
    for o in outs:
        assert np.all(np.isfinite(o))


def test_empty_tank_outflow_is_zero(plant):
    u = np.array([1.2, 2.5])
    np.testing.assert_allclose(plant.derivatives(np.zeros(4), u), b_ref() @ u, rtol=1e-15, atol=0)


def test_regularised_sqrt_follows_documented_formula(plant):
    eps = plant.params.h_reg

    def reg_sqrt(h):
        if h >= eps:
            return math.sqrt(h)
        if h >= 0.0:
            return h * (3.0 * eps - h) / (2.0 * eps**1.5)
        return 1.5 * h / math.sqrt(eps)

    u = np.array([0.4, 1.9])
    for h in (np.array([5e-4, 2e-4, 9e-4, 1e-5]), np.array([-1e-4, 0.3, 7e-4, -2e-3])):
        np.testing.assert_allclose(plant.derivatives(h, u), f_ref(h, u, sqrt=reg_sqrt), rtol=0, atol=1e-15)


@pytest.mark.parametrize("where", ["h_reg", "zero"])
def test_regularised_sqrt_is_c1(plant, where):
    eps = plant.params.h_reg
    c = eps if where == "h_reg" else 0.0
    d = 1e-13
    u = np.array([1.0, 1.0])
    for i in range(4):
        lo = np.full(4, 0.5)
        hi = np.full(4, 0.5)
        lo[i] = c - d
        hi[i] = c + d
        f_lo, f_hi = plant.derivatives(lo, u), plant.derivatives(hi, u)
        assert np.max(np.abs(f_hi - f_lo)) <= 1e-9 * np.max(np.abs(f_hi))
        a_lo, _ = plant.continuous_jacobians(lo, u)
        a_hi, _ = plant.continuous_jacobians(hi, u)
        assert np.max(np.abs(a_hi - a_lo)) <= 1e-9 * np.max(np.abs(a_hi))
    # slope of the regularisation at h_reg is that of sqrt: (1/2) h_reg^-1/2
    if where == "h_reg":
        a, _ = plant.continuous_jacobians(np.full(4, eps), u)
        a_o, _ = jac_ref(np.full(4, eps))
        np.testing.assert_allclose(a, a_o, rtol=1e-13)


def test_empty_tanks_with_zero_inflow_stay_empty(plant):
    x = np.zeros(4)
    lowest = 0.0
    for _ in range(1000):
        x = plant.step(x, np.zeros(2))
        lowest = min(lowest, float(x.min()))
    assert lowest >= -1e-9
    assert np.all(np.isfinite(x)) and np.max(np.abs(x)) <= 1e-9


def test_draining_with_more_substeps_stays_non_negative():
    plant = QuadrupleTank(substeps=10)
    for level in (1e-5, 1e-3, 0.05):
        x = np.full(4, level)
        lowest = np.inf
        for _ in range(300):
            x = plant.step(x, np.zeros(2))
            lowest = min(lowest, float(x.min()))
        assert lowest >= -1e-9


@pytest.mark.xfail(
    strict=True,
    reason="known: with dt=5 s and substeps=1 the RK4 map overshoots below zero when upper tanks drain "
    "into nearly empty lower tanks (regularised sqrt is stiff near 0): min level about -4.8e-5 m",
)
def test_draining_near_empty_tanks_stay_non_negative(plant):
    x = np.array([0.0, 0.0, 1e-3, 1e-3])
    lowest = np.inf
    for _ in range(100):
        x = plant.step(x, np.zeros(2))
        lowest = min(lowest, float(x.min()))
    assert lowest >= -1e-9


# --------------------------------------------------------------------------------------
# 8. Bad input
# --------------------------------------------------------------------------------------
METHODS = ["step", "jacobians", "step_and_jacobians", "derivatives", "continuous_jacobians"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    ("x", "u", "name"),
    [
        (np.ones(3), np.ones(2), "x"),
        (np.ones(5), np.ones(2), "x"),
        (np.ones((2, 3)), np.ones((2, 2)), "x"),
        (1.0, np.ones(2), "x"),
        (np.ones(4), np.ones(3), "u"),
        (np.ones(4), np.ones(1), "u"),
        (np.ones(4), 1.0, "u"),
    ],
)
def test_wrong_shapes_raise_dimension_error(plant, method, x, u, name):
    with pytest.raises(DimensionError) as info:
        getattr(plant, method)(x, u)
    assert f"{name}:" in str(info.value)
    assert isinstance(info.value, ConvexMPCError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("where", ["x_nan", "x_inf", "u_nan", "u_inf", "batch"])
def test_non_finite_raises(plant, method, where):
    x = np.array(H0, dtype=float)
    u = np.array(Q_NOMINAL, dtype=float)
    if where == "x_nan":
        x[1] = np.nan
    elif where == "x_inf":
        x[0] = np.inf
    elif where == "u_nan":
        u[0] = np.nan
    elif where == "u_inf":
        u[1] = -np.inf
    else:
        x = np.tile(x, (3, 1))
        x[2, 3] = np.nan
    with pytest.raises(NotFiniteError) as info:
        getattr(plant, method)(x, u)
    msg = str(info.value)
    assert ("x" in msg) and ("u" in msg)


@pytest.mark.parametrize(
    ("kwargs", "exc", "name"),
    [
        ({"a": (-1.31e-4, 1.51e-4, 9.27e-5, 8.82e-5)}, BoundsError, "a"),
        ({"a": (1.31e-4, 0.0, 9.27e-5, 8.82e-5)}, BoundsError, "a"),
        ({"a": (1.31e-4, 1.51e-4, 9.27e-5)}, DimensionError, "a"),
        ({"a": (1.31e-4, np.nan, 9.27e-5, 8.82e-5)}, NotFiniteError, "a"),
        ({"gamma_a": 1.2}, BoundsError, "gamma_a"),
        ({"gamma_a": -0.1}, BoundsError, "gamma_a"),
        ({"gamma_b": 1.0001}, BoundsError, "gamma_b"),
        ({"gamma_b": float("nan")}, BoundsError, "gamma_b"),
        ({"h_min": (0.2, 0.2, 1.3, 0.2)}, BoundsError, "h_min"),
        ({"h_min": (0.2, 0.2, 0.2, 1.5)}, BoundsError, "h_min"),
        ({"h_max": (1.36, 0.1, 1.3, 1.3)}, BoundsError, "h_max"),
        ({"q_min": (0.0, 4.0)}, BoundsError, "q_min"),
        ({"q_max": (3.26, -1.0)}, BoundsError, "q_min"),
        ({"S": 0.0}, BoundsError, "S"),
        ({"S": -0.06}, BoundsError, "S"),
        ({"g": float("inf")}, BoundsError, "g"),
        ({"h_reg": 0.0}, BoundsError, "h_reg"),
    ],
)
def test_bad_tank_parameters(kwargs, exc, name):
    with pytest.raises(exc) as info:
        TankParameters(**kwargs)
    assert str(info.value).startswith(name) or f"{name}:" in str(info.value) or f"{name}/" in str(info.value)
    assert isinstance(info.value, ConvexMPCError)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"dt": 0}, "dt"),
        ({"dt": 0.0}, "dt"),
        ({"dt": -5.0}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"dt": float("inf")}, "dt"),
        ({"dt": "5"}, "dt"),
        ({"substeps": 0}, "substeps"),
        ({"substeps": -1}, "substeps"),
        ({"substeps": 1.5}, "substeps"),
        ({"substeps": True}, "substeps"),
        ({"params": "Table 1"}, "params"),
    ],
)
def test_bad_plant_configuration(kwargs, name):
    with pytest.raises(ConfigurationError) as info:
        QuadrupleTank(**kwargs)
    assert name in str(info.value)
    assert isinstance(info.value, ConvexMPCError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("h1", "h2", "name"),
    [
        (0.0, 0.5, "h1"),
        (-0.1, 0.5, "h1"),
        (float("nan"), 0.5, "h1"),
        (0.5, 0.0, "h2"),
        (0.5, -1.0, "h2"),
        (0.5, float("inf"), "h2"),
    ],
)
def test_steady_state_non_positive_level(plant, h1, h2, name):
    for check in (True, False):
        with pytest.raises(BoundsError) as info:
            plant.steady_state(h1, h2, check_bounds=check)
        assert name in str(info.value)


def test_steady_state_flows_above_q_max(plant):
    h1, h2 = 0.5, 1.3
    x_o, u_o = steady_ref(h1, h2)
    assert np.all(u_o > 0) and u_o[0] > Q_MAX_REF[0]  # independently: the reference needs qa > 3.26 m³/h
    with pytest.raises(BoundsError) as info:
        plant.steady_state(h1, h2)
    assert "flow" in str(info.value)
    x, u = plant.steady_state(h1, h2, check_bounds=False)
    np.testing.assert_allclose(u, u_o, rtol=0, atol=1e-10)
    np.testing.assert_allclose(x, x_o, rtol=0, atol=1e-10)
    assert np.max(np.abs(plant.derivatives(x, u))) < 1e-12


def test_steady_state_levels_above_h_max(plant):
    # h1 = h2 = 1.36 is within the flow bounds but needs h3, h4 above their 1.30 m bound
    x_o, u_o = steady_ref(1.36, 1.36)
    assert np.all(u_o <= Q_MAX_REF) and np.all(u_o >= Q_MIN_REF)
    assert x_o[2] > H_MAX_REF[2] and x_o[3] > H_MAX_REF[3]
    with pytest.raises(BoundsError) as info:
        plant.steady_state(1.36, 1.36)
    assert "level" in str(info.value)
    x, u = plant.steady_state(1.36, 1.36, check_bounds=False)
    np.testing.assert_allclose(x, x_o, rtol=0, atol=1e-10)
    np.testing.assert_allclose(u, u_o, rtol=0, atol=1e-10)


def test_steady_state_requiring_negative_flow(plant):
    # (1.3, 0.2): qa would have to be negative, no physical equilibrium
    mat = np.array([[GA_REF, 1 - GB_REF], [1 - GA_REF, GB_REF]]) / 3600.0
    r = math.sqrt(2 * G_REF)
    q = np.linalg.solve(mat, [A_REF[0] * r * math.sqrt(1.3), A_REF[1] * r * math.sqrt(0.2)])
    assert q.min() < 0
    with pytest.raises(BoundsError):
        plant.steady_state(1.3, 0.2)
    try:
        x, u = plant.steady_state(1.3, 0.2, check_bounds=False)
    except BoundsError:
        pass
    else:  # if it returns, it must at least be a true equilibrium
        assert np.max(np.abs(plant.derivatives(x, u))) < 1e-12


def test_steady_state_singular_valves():
    plant = QuadrupleTank(TankParameters(gamma_a=0.5, gamma_b=0.5))
    with pytest.raises(BoundsError) as info:
        plant.steady_state(0.5, 0.5)
    assert "gamma" in str(info.value)


def test_error_hierarchy():
    for cls in (DimensionError, NotFiniteError, BoundsError, WeightError, ConfigurationError):
        assert issubclass(cls, ConvexMPCError) and issubclass(cls, ValueError)
    assert issubclass(SolverError, ConvexMPCError) and issubclass(SolverError, RuntimeError)
    assert issubclass(ConvexMPCError, Exception)


def test_parameters_and_plant_are_frozen(plant):
    p = TankParameters()
    with pytest.raises(AttributeError):
        p.S = 1.0  # type: ignore[misc]
    with pytest.raises(AttributeError):
        plant.dt = 1.0  # type: ignore[misc]


# --------------------------------------------------------------------------------------
# 9. User-changed parameters
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(("ref", "_paper"), TABLE3, ids=["ref1", "ref2", "ref3", "ref4"])
def test_minimum_phase_configuration_steady_states(ref, _paper):
    ga, gb = 0.7, 0.6
    plant = QuadrupleTank(TankParameters(gamma_a=ga, gamma_b=gb))
    x, u = plant.steady_state(*ref, check_bounds=False)
    assert np.max(np.abs(plant.derivatives(x, u))) < 1e-12
    assert np.max(np.abs(f_ref(x, u, ga, gb))) < 1e-12
    x_o, u_o = steady_ref(*ref, ga=ga, gb=gb)
    np.testing.assert_allclose(x, x_o, rtol=0, atol=1e-10)
    np.testing.assert_allclose(u, u_o, rtol=0, atol=1e-10)
    np.testing.assert_allclose(plant.step(x, u), x, rtol=0, atol=1e-13)


def test_minimum_phase_configuration_has_lhp_zeros():
    # Johansson 2000: minimum phase iff 1 < gamma_a + gamma_b <= 2
    plant = QuadrupleTank(TankParameters(gamma_a=0.7, gamma_b=0.6))
    a, b = plant.continuous_jacobians(H0, Q_NOMINAL)
    a_o, b_o = jac_ref(H0, 0.7, 0.6)
    np.testing.assert_allclose(a, a_o, rtol=1e-13)
    np.testing.assert_allclose(b, b_o, rtol=1e-13)
    z = transmission_zeros(a, b)
    assert z.size == 2 and np.all(z < 0)


def test_other_physical_parameters():
    params = TankParameters(S=0.1, a=(2e-4, 2e-4, 1e-4, 1e-4), g=9.8, h_max=(2.0, 2.0, 2.0, 2.0), q_max=(5.0, 5.0))
    plant = QuadrupleTank(params)
    np.testing.assert_array_equal(plant.x_max, np.full(4, 2.0))
    np.testing.assert_array_equal(plant.u_max, np.full(2, 5.0))
    x = np.array([0.4, 0.5, 0.6, 0.7])
    u = np.array([1.0, 2.0])
    r = math.sqrt(2 * 9.8)
    k = np.array([2e-4, 2e-4, 1e-4, 1e-4]) * r * np.sqrt(x)
    want = (
        np.array(
            [
                -k[0] + k[2] + 0.3 * u[0] / 3600,
                -k[1] + k[3] + 0.4 * u[1] / 3600,
                -k[2] + 0.6 * u[1] / 3600,
                -k[3] + 0.7 * u[0] / 3600,
            ]
        )
        / 0.1
    )
    np.testing.assert_allclose(plant.derivatives(x, u), want, rtol=0, atol=1e-15)
    xs, us = plant.steady_state(0.5, 0.6)
    assert np.max(np.abs(plant.derivatives(xs, us))) < 1e-12


# --------------------------------------------------------------------------------------
# 10. steady_input
# --------------------------------------------------------------------------------------
def raw_drift_and_b(x):
    """Drift f(x, 0) and input matrix from the raw equations (levels 0 or above 1 mm)."""
    return f_ref(x, (0.0, 0.0)), b_ref()


def test_steady_input_at_nominal_point_is_least_squares(plant):
    drift, b = raw_drift_and_b(H0)
    u_ls, *_ = np.linalg.lstsq(b, -drift, rcond=None)
    u = steady_input(plant, H0)
    assert u.shape == (2,)
    np.testing.assert_allclose(u, u_ls, rtol=1e-12, atol=0)
    assert np.all(u >= plant.u_min) and np.all(u <= plant.u_max)
    np.testing.assert_allclose(plant.steady_input_lstsq(H0), u_ls, rtol=1e-12, atol=0)
    # least squares: the residual is orthogonal to the columns of B
    res = plant.derivatives(H0, u)
    np.testing.assert_allclose(b.T @ res, 0.0, atol=1e-18)
    assert np.max(np.abs(res)) < np.max(np.abs(plant.derivatives(H0, Q_NOMINAL)))


@pytest.mark.parametrize("k", range(4))
def test_steady_input_at_an_equilibrium_is_exact(plant, k):
    x, u_ss = plant.steady_state(*TABLE3[k][0])
    np.testing.assert_allclose(steady_input(plant, x), u_ss, rtol=1e-12)


@pytest.mark.parametrize("x", [(0.2, 0.2, 1.3, 0.0), (3.0, 3.0, 3.0, 3.0), (0.2, 0.2, 0.0, 2.0)])
def test_steady_input_is_box_constrained_least_squares(plant, x):
    x = np.array(x)
    drift, b = raw_drift_and_b(x)  # sqrt(0) = 0 = regularised value at an empty tank
    want = lsq_linear(b, -drift, bounds=(Q_MIN_REF, Q_MAX_REF), tol=1e-14, method="bvls").x
    u_free, *_ = np.linalg.lstsq(b, -drift, rcond=None)
    assert np.any(u_free < Q_MIN_REF) or np.any(u_free > Q_MAX_REF)  # the bounds are active here
    u = steady_input(plant, x)
    assert np.all(u >= plant.u_min) and np.all(u <= plant.u_max)
    np.testing.assert_allclose(u, want, rtol=1e-10, atol=1e-12)


def _wrapped(plant, continuous):
    class Wrapped:
        nx, nu, dt = 4, 2, plant.dt
        x_min, x_max, u_min, u_max = plant.x_min, plant.x_max, plant.u_min, plant.u_max

        def step(self, x, u):
            return plant.step(x, u)

        def jacobians(self, x, u):
            return plant.jacobians(x, u)

    if continuous:

        class WrappedContinuous(Wrapped):
            def derivatives(self, x, u):
                return plant.derivatives(x, u)

            def continuous_jacobians(self, x, u):
                return plant.continuous_jacobians(x, u)

        return WrappedContinuous()
    return Wrapped()


def test_steady_input_generic_continuous_path(plant):
    model = _wrapped(plant, continuous=True)
    assert not hasattr(model, "steady_input_lstsq")
    drift, b = raw_drift_and_b(H0)
    u_ls, *_ = np.linalg.lstsq(b, -drift, rcond=None)
    np.testing.assert_allclose(steady_input(model, H0), u_ls, rtol=1e-10)
    x, u_ss = plant.steady_state(0.5, 0.75)
    np.testing.assert_allclose(steady_input(model, x), u_ss, rtol=1e-10)


def test_steady_input_generic_discrete_path(plant):
    model = _wrapped(plant, continuous=False)
    x, u_ss = plant.steady_state(0.9, 0.75)
    np.testing.assert_allclose(steady_input(model, x), u_ss, rtol=1e-9)
    want = least_squares(
        lambda u: plant.step(H0, u) - H0, Q_NOMINAL, bounds=(Q_MIN_REF, Q_MAX_REF), xtol=1e-15, ftol=1e-15, gtol=1e-15
    ).x
    np.testing.assert_allclose(steady_input(model, H0), want, rtol=1e-8)
