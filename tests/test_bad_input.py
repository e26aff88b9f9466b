"""Bad input raises a clear exception of the convexmpc.errors hierarchy (DESIGN.md, "Errors and bad input").

Every exception must derive from ConvexMPCError (and from ValueError for the
ValueError-based classes) and its message must name the offending argument.
"""

from __future__ import annotations

import numpy as np
import pytest

from convexmpc import LMPC, MPCProblem, OSQPSettings
from convexmpc.errors import (
    BoundsError,
    ConfigurationError,
    ConvexMPCError,
    DimensionError,
    NotFiniteError,
    WeightError,
)
from plants import QuadrupleTank

N = 5
X0 = np.full(4, 0.6)


@pytest.fixture(scope="module")
def plant() -> QuadrupleTank:
    return QuadrupleTank()


@pytest.fixture(scope="module")
def refs(plant: QuadrupleTank) -> tuple[np.ndarray, np.ndarray]:
    return plant.steady_state(0.65, 0.65)


@pytest.fixture
def ctrl(plant: QuadrupleTank) -> LMPC:
    return LMPC(plant)


def check_error(excinfo: pytest.ExceptionInfo[BaseException], cls: type[Exception], name: str) -> None:
    """The exception is ``cls``, part of the hierarchy, a ValueError, and names ``name``."""
    exc = excinfo.value
    assert type(exc) is cls, f"expected {cls.__name__}, got {type(exc).__name__}: {exc}"
    assert isinstance(exc, ConvexMPCError)
    assert isinstance(exc, ValueError)
    assert name in str(exc), f"message does not name {name!r}: {exc}"


class FakeModel:
    """A user model delegating to the quadruple tank, with attributes overridden or removed."""

    def __init__(self, base: object, remove: tuple[str, ...] = (), **override: object) -> None:
        self._base = base
        self._remove = remove
        self._override = override

    def __getattr__(self, name: str) -> object:
        if name.startswith("_"):
            raise AttributeError(name)
        if name in self._remove:
            raise AttributeError(name)
        if name in self._override:
            return self._override[name]
        return getattr(self._base, name)


# ---- step(x, x_ref, u_ref) ---------------------------------------------------------------


@pytest.mark.parametrize(
    "x",
    [np.full(3, 0.6), np.full((4, 1), 0.6), "abcd", np.full(5, 0.6), np.float64(0.6)],
    ids=["shape3", "shape4x1", "string", "shape5", "scalar"],
)
def test_step_x_wrong_shape(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray], x: object) -> None:
    xr, ur = refs
    with pytest.raises(DimensionError) as ei:
        ctrl.step(x, xr, ur)
    check_error(ei, DimensionError, "x")
    msg = str(ei.value)
    assert ("numeric" in msg) if isinstance(x, str) else ("(4,)" in msg)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("arg", ["x", "x_ref", "u_ref"])
def test_step_not_finite(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray], arg: str, bad: float) -> None:
    args = {"x": X0.copy(), "x_ref": refs[0].copy(), "u_ref": refs[1].copy()}
    args[arg][1] = bad
    with pytest.raises(NotFiniteError) as ei:
        ctrl.step(**args)
    check_error(ei, NotFiniteError, arg)
    assert "finite" in str(ei.value)


def test_finite_check_of_a_vector_whose_sum_overflows() -> None:
    """The finite check sums the entries first; a sum that overflows falls back to the entry-by-entry test."""
    from convexmpc.validation import as_vector

    big = as_vector("x", [1e308, 1e308, -1e308, 0.0], 4)
    assert big[0] == 1e308
    for bad, index in (([np.inf, -np.inf, 0.0, 0.0], 0), ([1e308, 1e308, np.nan, 0.0], 2)):
        with pytest.raises(NotFiniteError, match=rf"x: .*index \({index},\)"):
            as_vector("x", bad, 4)
    long = np.full(100, 1e307)
    assert as_vector("x", long, 100) is not None
    long[57] = np.nan
    with pytest.raises(NotFiniteError, match=r"index \(57,\)"):
        as_vector("x", long, 100)


def test_models_and_qp_checks_refuse_infinities_of_both_signs_without_a_warning() -> None:
    """+inf next to -inf, and finite entries whose sum overflows: no floating-point warning escapes (they are errors here)."""
    from convexmpc.qp.checks import values_problem

    tank = QuadrupleTank()
    with pytest.raises(NotFiniteError, match="x, u"):
        tank.step([np.inf, -np.inf, 0.5, 0.5], [1.0, 1.0])
    with pytest.raises(NotFiniteError, match="x, u"):
        tank.step_and_jacobians([0.5, 0.5, 0.5, 0.5], [np.inf, -np.inf])
    assert np.isfinite(tank.step([1e308, 1e308, 0.5, 0.5], [1.0, 1.0])).all()
    assert values_problem("q", np.array([0.0, np.inf, -np.inf])) == "q[1] = inf is not finite"
    assert values_problem("q", np.array([1e308, 1e308])) is None
    from convexmpc.control.terminal import is_definite
    from convexmpc.validation import is_finite

    assert is_finite([1.0, 2.0]) and not is_finite([1.0, np.nan]) and not is_finite(np.array([1j, np.inf]))
    assert is_finite(np.arange(3)) and is_definite([[2.0, 0.0], [0.0, 1.0]]) and not is_definite([[1.0, np.nan], [np.nan, 1.0]])
    torch = pytest.importorskip("torch")
    from nn import Architecture, NetworkModel
    from nn.network import FNN

    net = FNN(Architecture(nx=4, nu=2, hidden=(5,), residual=True), generator=torch.Generator().manual_seed(0))
    model = NetworkModel.like(tank, net)
    with pytest.raises(NotFiniteError, match="x, u"):
        model.step([np.inf, -np.inf, 0.5, 0.5], [1.0, 1.0])
    with pytest.raises(DimensionError, match="x, u"):
        tank.step(np.ones((3, 4)), np.ones((2, 2)))


@pytest.mark.parametrize("h", [1.5, 0.1])
def test_step_x_ref_outside_bounds_is_tracked_and_flagged(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray], h: float) -> None:
    """DESIGN's reference policy: a finite reference outside the bounds is accepted, tracked within them, flagged."""
    xr, ur = refs
    bad = xr.copy()
    bad[0] = h
    sol = ctrl.step(X0, bad, ur)
    assert sol.reference_outside
    assert sol.success and np.all(sol.U >= ctrl.problem.u_min) and np.all(sol.U <= ctrl.problem.u_max)
    assert sol.max_slack < 1e-6  # the plan keeps the (soft) state bounds: tracked as closely as they allow
    assert not ctrl.step(X0, xr, ur).reference_outside


def test_step_x_ref_preview_outside_bounds_is_flagged(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray]) -> None:
    xr, ur = refs
    preview = np.tile(xr, (N + 1, 1))
    preview[N, 3] = 1.31  # tank 4 upper bound is 1.30, only the last preview point is outside
    sol = ctrl.step(X0, preview, ur)
    assert sol.reference_outside and sol.success


@pytest.mark.parametrize("ua", [-0.1, 3.27, 10.0])
def test_step_u_ref_outside_input_bounds_is_flagged(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray], ua: float) -> None:
    xr, ur = refs
    bad = ur.copy()
    bad[0] = ua
    sol = ctrl.step(X0, xr, bad)
    assert sol.reference_outside
    assert np.all(sol.U >= ctrl.problem.u_min) and np.all(sol.U <= ctrl.problem.u_max)


def test_step_u_ref_pump_b_upper_bound(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray]) -> None:
    xr, ur = refs
    # 3.5 is fine for pump b (0..4) but not for pump a (0..3.26)
    assert not ctrl.step(X0, xr, np.array([ur[0], 3.5])).reference_outside
    assert ctrl.step(X0, xr, np.array([3.5, ur[1]])).reference_outside


@pytest.mark.parametrize("length", [N, N + 2, 1])
def test_step_x_ref_wrong_preview_length(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray], length: int) -> None:
    xr, ur = refs
    with pytest.raises(DimensionError) as ei:
        ctrl.step(X0, np.tile(xr, (length, 1)), ur)
    check_error(ei, DimensionError, "x_ref")
    assert f"({N + 1}, 4)" in str(ei.value)


@pytest.mark.parametrize("length", [N + 1, N - 1])
def test_step_u_ref_wrong_preview_length(ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray], length: int) -> None:
    xr, ur = refs
    with pytest.raises(DimensionError) as ei:
        ctrl.step(X0, xr, np.tile(ur, (length, 1)))
    check_error(ei, DimensionError, "u_ref")
    assert f"({N}, 2)" in str(ei.value)


def test_step_accepts_valid_previews_and_measured_state_outside_bounds(
    ctrl: LMPC, refs: tuple[np.ndarray, np.ndarray], plant: QuadrupleTank
) -> None:
    xr, ur = refs
    sol = ctrl.step(X0, np.tile(xr, (N + 1, 1)), np.tile(ur, (N, 1)))
    assert sol.u.shape == (2,)
    # the measured state may lie outside the state bounds (it is measured, not chosen)
    sol = ctrl.step(np.array([0.15, 0.6, 0.6, 1.35]), xr, ur)
    assert np.all(sol.u >= plant.u_min) and np.all(sol.u <= plant.u_max)


# ---- the controller still works after a rejected call ------------------------------------------

BAD_CALLS = {
    "x_shape": lambda xr, ur: (np.ones(3), xr, ur),
    "x_nan": lambda xr, ur: (np.array([0.6, np.nan, 0.6, 0.6]), xr, ur),
    "x_ref_nan": lambda xr, ur: (X0, np.array([0.6, 0.6, np.inf, 0.6]), ur),
    "u_ref_nan_new_x_ref": lambda xr, ur: (X0, np.array([0.3, 0.3, 0.3, 0.3]), np.array([np.nan, 1.0])),
    "x_ref_preview": lambda xr, ur: (X0, np.tile(xr, (N, 1)), ur),
}


@pytest.mark.parametrize("bad", sorted(BAD_CALLS))
def test_rejected_call_leaves_fresh_controller_intact(
    plant: QuadrupleTank, refs: tuple[np.ndarray, np.ndarray], bad: str
) -> None:
    xr, ur = refs
    ctrl = LMPC(plant)
    with pytest.raises(ConvexMPCError):
        ctrl.step(*BAD_CALLS[bad](xr, ur))
    got = ctrl.step(X0, xr, ur)
    want = LMPC(plant).step(X0, xr, ur)
    np.testing.assert_allclose(got.u, want.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.U, want.U, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.X, want.X, rtol=0, atol=1e-12)
    assert got.status == want.status
    assert got.objective == pytest.approx(want.objective, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("bad", sorted(BAD_CALLS))
def test_rejected_call_mid_run_changes_nothing(plant: QuadrupleTank, refs: tuple[np.ndarray, np.ndarray], bad: str) -> None:
    xr, ur = refs
    a, b = LMPC(plant), LMPC(plant)
    x1 = np.array([0.61, 0.62, 0.63, 0.64])
    a.step(X0, xr, ur)
    b.step(X0, xr, ur)
    with pytest.raises(ConvexMPCError):
        a.step(*BAD_CALLS[bad](xr, ur))
    got, want = a.step(x1, xr, ur), b.step(x1, xr, ur)
    np.testing.assert_allclose(got.U, want.U, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.X, want.X, rtol=0, atol=1e-12)
    assert got.iterations == want.iterations
    assert got.objective == pytest.approx(want.objective, rel=1e-12, abs=1e-15)


# ---- constructor ---------------------------------------------------------------------------


@pytest.mark.parametrize("horizon", [0, -1, 2.5, True, False, "5", None])
def test_constructor_bad_horizon(plant: QuadrupleTank, horizon: object) -> None:
    with pytest.raises(ConfigurationError) as ei:
        LMPC(plant, horizon=horizon)  # type: ignore[arg-type]
    check_error(ei, ConfigurationError, "horizon")
    assert ">= 1" in str(ei.value)


def test_constructor_numpy_integer_horizon_is_accepted(plant: QuadrupleTank) -> None:
    assert LMPC(plant, horizon=np.int64(3)).horizon == 3


def test_Q_not_symmetric(plant: QuadrupleTank) -> None:
    Q = np.eye(4)
    Q[0, 1] = 0.5
    with pytest.raises(WeightError) as ei:
        LMPC(plant, Q=Q)
    check_error(ei, WeightError, "Q")
    assert "symmetric" in str(ei.value)


def test_Q_negative_eigenvalue(plant: QuadrupleTank) -> None:
    # symmetric, but eigenvalues 3 and -1 in the first block
    Q = np.eye(4)
    Q[:2, :2] = [[1.0, 2.0], [2.0, 1.0]]
    with pytest.raises(WeightError) as ei:
        LMPC(plant, Q=Q)
    check_error(ei, WeightError, "Q")
    assert "semi-definite" in str(ei.value)


def test_Q_negative_diagonal_vector(plant: QuadrupleTank) -> None:
    with pytest.raises(WeightError) as ei:
        LMPC(plant, Q=np.array([1.0, 1.0, -1.0, 1.0]))
    check_error(ei, WeightError, "Q")


def test_Q_psd_but_singular_is_accepted(plant: QuadrupleTank) -> None:
    LMPC(plant, Q=np.diag([1.0, 1.0, 0.0, 0.0]))


@pytest.mark.parametrize(
    "R",
    [np.zeros((2, 2)), np.diag([1.0, 0.0]), np.diag([1.0, -0.1]), np.array([[1.0, 2.0], [2.0, 1.0]])],
    ids=["zeros", "singular", "negative", "indefinite"],
)
def test_R_not_positive_definite(plant: QuadrupleTank, R: np.ndarray) -> None:
    with pytest.raises(WeightError) as ei:
        LMPC(plant, R=R)
    check_error(ei, WeightError, "R")
    assert "positive definite" in str(ei.value)


@pytest.mark.parametrize("Q", [np.eye(3), np.eye(5), np.ones((4, 3)), np.ones(3), np.ones((2, 2, 2))])
def test_Q_wrong_shape(plant: QuadrupleTank, Q: np.ndarray) -> None:
    with pytest.raises(DimensionError) as ei:
        LMPC(plant, Q=Q)
    check_error(ei, DimensionError, "Q")
    assert "(4, 4)" in str(ei.value)


def test_R_wrong_shape(plant: QuadrupleTank) -> None:
    with pytest.raises(DimensionError) as ei:
        LMPC(plant, R=np.eye(3))
    check_error(ei, DimensionError, "R")
    assert "(2, 2)" in str(ei.value)


def test_Q_not_finite(plant: QuadrupleTank) -> None:
    with pytest.raises(NotFiniteError) as ei:
        LMPC(plant, Q=np.diag([1.0, 1.0, np.inf, 1.0]))
    check_error(ei, NotFiniteError, "Q")


def test_Q_not_numeric(plant: QuadrupleTank) -> None:
    # a string weight must give a hierarchy error naming Q (as x="abcd" does for step)
    with pytest.raises(ConvexMPCError) as ei:
        LMPC(plant, Q="abc")
    check_error(ei, DimensionError, "Q")


@pytest.mark.parametrize(
    "P",
    [-np.eye(4), np.diag([1.0, 1.0, 1.0, -1e-3]), np.array([[1.0, 2.0, 0, 0], [2.0, 1.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])],
    ids=["negative", "slightly_negative", "indefinite"],
)
def test_P_not_psd(plant: QuadrupleTank, P: np.ndarray) -> None:
    with pytest.raises(WeightError) as ei:
        LMPC(plant, P=P)
    check_error(ei, WeightError, "P")


def test_P_not_symmetric(plant: QuadrupleTank) -> None:
    with pytest.raises(WeightError) as ei:
        LMPC(plant, P=np.triu(np.ones((4, 4))))
    check_error(ei, WeightError, "P")


def test_P_wrong_shape(plant: QuadrupleTank) -> None:
    with pytest.raises(DimensionError) as ei:
        LMPC(plant, P=np.eye(3))
    check_error(ei, DimensionError, "P")


def test_P_not_finite(plant: QuadrupleTank) -> None:
    with pytest.raises(NotFiniteError) as ei:
        LMPC(plant, P=np.full((4, 4), np.nan))
    check_error(ei, NotFiniteError, "P")


@pytest.mark.parametrize("mode", ["bogus", "", None, "SHIFT"])
def test_bad_warm_start(plant: QuadrupleTank, mode: object) -> None:
    with pytest.raises(ConfigurationError) as ei:
        LMPC(plant, warm_start=mode)  # type: ignore[arg-type]
    check_error(ei, ConfigurationError, "warm_start")
    assert "'shift'" in str(ei.value)


def test_bad_discretization(plant: QuadrupleTank) -> None:
    with pytest.raises(ConfigurationError) as ei:
        LMPC(plant, discretization="euler")
    check_error(ei, ConfigurationError, "discretization")


def test_bad_settings_object(plant: QuadrupleTank) -> None:
    # settings must be an OSQPSettings; the error should say so and name the argument
    with pytest.raises(ConfigurationError) as ei:
        LMPC(plant, settings="fast")  # type: ignore[arg-type]
    check_error(ei, ConfigurationError, "settings")


@pytest.mark.parametrize("x_lin", [np.ones(3), [np.nan, 0.6, 0.6, 0.6]], ids=["shape", "nan"])
def test_bad_x_lin(plant: QuadrupleTank, x_lin: object) -> None:
    with pytest.raises((DimensionError, NotFiniteError)) as ei:
        LMPC(plant, x_lin=x_lin)
    assert isinstance(ei.value, ConvexMPCError) and isinstance(ei.value, ValueError)
    assert "x_lin" in str(ei.value)


# ---- the model object ----------------------------------------------------------------------


def test_fake_model_itself_is_valid(plant: QuadrupleTank, refs: tuple[np.ndarray, np.ndarray]) -> None:
    sol = LMPC(FakeModel(plant)).step(X0, *refs)
    np.testing.assert_allclose(sol.u, LMPC(plant).step(X0, *refs).u, atol=1e-12)


@pytest.mark.parametrize("missing", ["step", "jacobians", "x_max", "u_min", "dt", "nu"])
def test_model_missing_protocol_member(plant: QuadrupleTank, missing: str) -> None:
    with pytest.raises(ConfigurationError) as ei:
        LMPC(FakeModel(plant, remove=(missing,)))
    check_error(ei, ConfigurationError, "model")
    assert f"'{missing}'" in str(ei.value)


def test_model_without_nominal_state_needs_x_lin(plant: QuadrupleTank) -> None:
    with pytest.raises(ConfigurationError) as ei:
        LMPC(FakeModel(plant, remove=("nominal_state",)))
    check_error(ei, ConfigurationError, "x_lin")
    # with x_lin it works
    LMPC(FakeModel(plant, remove=("nominal_state",)), x_lin=plant.nominal_state)


def test_model_missing_step_without_nominal_state(plant: QuadrupleTank) -> None:
    with pytest.raises(ConfigurationError) as ei:
        LMPC(FakeModel(plant, remove=("step", "nominal_state")), x_lin=plant.nominal_state)
    check_error(ei, ConfigurationError, "model")
    assert "'step'" in str(ei.value)


@pytest.mark.parametrize(
    ("attr", "value"),
    [
        ("x_min", np.full(3, 0.2)),
        ("x_max", np.full((4, 1), 1.3)),
        ("u_min", np.zeros(3)),
        ("u_max", np.float64(4.0)),
    ],
)
def test_model_bad_bounds_shape(plant: QuadrupleTank, attr: str, value: np.ndarray) -> None:
    with pytest.raises(DimensionError) as ei:
        LMPC(FakeModel(plant, **{attr: value}))
    check_error(ei, DimensionError, attr)
    assert "model" in str(ei.value)


@pytest.mark.parametrize(
    ("attr", "value"),
    [
        ("x_min", np.array([0.2, np.nan, 0.2, 0.2])),
        ("x_max", np.array([1.36, 1.36, 1.3, np.nan])),
        ("u_min", np.array([np.nan, 0.0])),
        ("u_max", np.array([3.26, np.nan])),
        ("u_max", np.array([np.inf, 4.0])),
        ("u_min", np.array([0.0, -np.inf])),
    ],
    ids=["x_min_nan", "x_max_nan", "u_min_nan", "u_max_nan", "u_max_inf", "u_min_inf"],
)
def test_model_bad_bounds_values(plant: QuadrupleTank, attr: str, value: np.ndarray) -> None:
    with pytest.raises(BoundsError) as ei:
        LMPC(FakeModel(plant, **{attr: value}))
    check_error(ei, BoundsError, attr)


def test_model_infinite_state_bounds_are_accepted(plant: QuadrupleTank, refs: tuple[np.ndarray, np.ndarray]) -> None:
    model = FakeModel(plant, x_min=np.full(4, -np.inf), x_max=np.full(4, np.inf))
    sol = LMPC(model).step(X0, *refs)
    assert np.isfinite(sol.u).all()


@pytest.mark.parametrize("nx", [0, -4, 4.0, "four", [4]], ids=["zero", "negative", "float", "string", "list"])
def test_model_bad_nx(plant: QuadrupleTank, nx: object) -> None:
    with pytest.raises(ConvexMPCError) as ei:
        LMPC(FakeModel(plant, nx=nx), x_lin=plant.nominal_state)
    assert isinstance(ei.value, ConfigurationError), f"got {type(ei.value).__name__}: {ei.value}"
    assert "nx" in str(ei.value)


@pytest.mark.parametrize("dt", [0.0, -5.0, np.nan, np.inf, "5"])
def test_model_bad_dt(plant: QuadrupleTank, dt: object) -> None:
    with pytest.raises(ConfigurationError) as ei:
        LMPC(FakeModel(plant, dt=dt))
    check_error(ei, ConfigurationError, "dt")


# ---- MPCProblem directly -----------------------------------------------------------------


def _problem(**kw: object) -> MPCProblem:
    args: dict[str, object] = {
        "nx": 2,
        "nu": 1,
        "horizon": 3,
        "Q": np.eye(2),
        "R": np.eye(1),
        "x_min": [0.0, 0.0],
        "x_max": [1.0, 1.0],
        "u_min": [-1.0],
        "u_max": [1.0],
    }
    args.update(kw)
    return MPCProblem(**args)  # type: ignore[arg-type]


def test_problem_valid() -> None:
    pr = _problem()
    assert pr.horizon == 3 and pr.Q.shape == (2, 2)


def test_problem_x_min_above_x_max() -> None:
    with pytest.raises(BoundsError) as ei:
        _problem(x_min=[0.0, 1.0], x_max=[1.0, 0.5])
    check_error(ei, BoundsError, "x_min")
    assert "x_max" in str(ei.value)


def test_problem_u_min_above_u_max() -> None:
    with pytest.raises(BoundsError) as ei:
        _problem(u_min=[2.0], u_max=[1.0])
    check_error(ei, BoundsError, "u_min")


def test_problem_infinite_input_bounds() -> None:
    with pytest.raises(BoundsError) as ei:
        _problem(u_max=[np.inf])
    check_error(ei, BoundsError, "u_max")


def test_problem_nan_bound() -> None:
    with pytest.raises(BoundsError) as ei:
        _problem(x_max=[1.0, np.nan])
    check_error(ei, BoundsError, "x_max")


def test_problem_bound_shape() -> None:
    with pytest.raises(DimensionError) as ei:
        _problem(x_min=[0.0, 0.0, 0.0])
    check_error(ei, DimensionError, "x_min")


@pytest.mark.parametrize(("arg", "value"), [("nx", 0), ("nu", 1.5), ("horizon", 0)])
def test_problem_bad_sizes(arg: str, value: object) -> None:
    with pytest.raises(ConfigurationError) as ei:
        _problem(**{arg: value})
    check_error(ei, ConfigurationError, arg)


# ---- OSQPSettings ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kw", "name"),
    [
        ({"eps_abs": -1}, "eps_abs"),
        ({"eps_rel": 1.5}, "eps_rel"),
        ({"eps_abs": np.nan}, "eps_abs"),
        ({"eps_abs": 0.0, "eps_rel": 0.0}, "eps_rel"),
        ({"max_iter": 0}, "max_iter"),
        ({"max_iter": 10.5}, "max_iter"),
        ({"alpha": 3}, "alpha"),
        ({"alpha": 0}, "alpha"),
        ({"rho": -0.1}, "rho"),
        ({"sigma": 0.0}, "sigma"),
        ({"time_limit": -1.0}, "time_limit"),
    ],
)
def test_osqp_settings_rejected(kw: dict[str, object], name: str) -> None:
    with pytest.raises(ConfigurationError) as ei:
        OSQPSettings(**kw)  # type: ignore[arg-type]
    check_error(ei, ConfigurationError, name)


def test_osqp_settings_valid() -> None:
    s = OSQPSettings(eps_abs=1e-4, max_iter=100, alpha=1.0)
    assert s.to_osqp()["max_iter"] == 100


def test_osqp_update_names_the_bad_array_and_takes_arrays_of_any_shape() -> None:
    """One finite check of q, Px and Ax together; the bad one is named, whichever it is; no warning."""
    import scipy.sparse as sp

    from convexmpc.qp.osqp_backend import OSQPBackend
    from convexmpc.targets.steady import within_bounds

    P = sp.csc_matrix(np.diag([2.0, 1.0]))
    A = sp.csc_matrix(np.eye(2))
    backend = OSQPBackend(P, np.zeros(2), A, -np.ones(2), np.ones(2))
    for name, kwargs in (
        ("q", {"q": np.array([0.0, np.nan])}),
        ("Px", {"q": np.zeros(2), "Px": np.array([2.0, np.inf])}),
        ("Ax", {"q": np.zeros(2), "Px": np.array([2.0, 1.0]), "Ax": np.array([1.0, -np.inf])}),
    ):
        backend.update(**kwargs)
        assert backend.invalid is not None and backend.invalid.startswith(f"{name}[1] = ")
    backend.update(q=np.zeros((2, 1)), Px=np.array([2.0, 1.0]), Ax=np.array([1.0, 1.0]))  # a column q is OSQP's to read
    assert backend.invalid is None and backend.solve().status == "solved"
    tank = QuadrupleTank()
    assert not within_bounds(tank, np.array([0.5, np.nan, 0.5, 0.5]), np.array([1.0, 1.0]))
    assert within_bounds(tank, np.full(4, 0.5), np.array([1.0, 1.0]))
