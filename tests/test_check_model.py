"""check_model evaluates the model on a point and on a batch of two: a model that does not batch is refused clearly."""

from __future__ import annotations

import numpy as np
import pytest

from convexmpc import LMPC, NLMPC, simulate
from convexmpc.errors import ConfigurationError, ConvexMPCError, DimensionError
from convexmpc.model import RK4Model, check_model
from plants import QuadrupleTank
from tests.plants_for_tests import cstr, double_integrator


class ScalarPendulum:
    """A pendulum written for one point only: ``x[0]``, ``x[1]`` and ``np.array([[...]])`` Jacobians."""

    nx, nu, dt = 2, 1, 0.05
    x_min = np.array([-np.pi, -8.0])
    x_max = np.array([np.pi, 8.0])
    u_min = np.array([-12.0])
    u_max = np.array([12.0])

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        theta, omega = x[0], x[1]
        return np.array([theta + self.dt * omega, omega + self.dt * (-9.81 * np.sin(theta) - 0.5 * omega + u[0])])

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.array([[1.0, self.dt], [-9.81 * self.dt * np.cos(x[0]), 1.0 - 0.5 * self.dt]])
        return a, np.array([[0.0], [self.dt]])


class BatchedStepScalarJacobians(ScalarPendulum):
    """``step`` batched, ``jacobians`` not: constant matrices whatever the batch."""

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        theta, omega = x[..., 0], x[..., 1]
        return np.stack([theta + self.dt * omega, omega + self.dt * (-9.81 * np.sin(theta) - 0.5 * omega + u[..., 0])], -1)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.array([[1.0, self.dt], [-9.81 * self.dt, 1.0]]), np.array([[0.0], [self.dt]])


class TransposedBatch(BatchedStepScalarJacobians):
    """Shapes right for a batch of two, numbers wrong: ``x[0]`` read as the first state (it is the first point)."""

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        return x + self.dt * np.stack([x[1], -9.81 * np.sin(x[0])], axis=0) if x.ndim == 2 else super().step(x, u)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lead = np.shape(x)[:-1]
        return np.broadcast_to(np.eye(2), (*lead, 2, 2)).copy(), np.zeros((*lead, 2, 1))


class NaNModel(BatchedStepScalarJacobians):
    """Batched, but NaN everywhere: shapes are right, values are the controllers' business."""

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.full(np.shape(x), np.nan)

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lead = np.shape(x)[:-1]
        return np.full((*lead, 2, 2), np.nan), np.full((*lead, 2, 1), np.nan)


def test_a_scalar_only_model_is_refused_naming_the_batching_rule() -> None:
    with pytest.raises(ConvexMPCError, match=r"model\.step.*batch of 2 points.*Model protocol is batched") as info:
        check_model(ScalarPendulum())
    assert isinstance(info.value, (ConfigurationError, DimensionError))
    assert "x[..., i]" in str(info.value)


def test_the_controllers_refuse_it_at_construction_not_inside_a_step() -> None:
    for ctrl in (NLMPC, LMPC):
        with pytest.raises(ConvexMPCError, match="Model protocol is batched"):
            ctrl(ScalarPendulum(), horizon=10)


def test_a_model_as_plant_is_checked_the_same_way() -> None:
    with pytest.raises(ConvexMPCError, match="Model protocol is batched"):
        simulate(ScalarPendulum(), LMPC(double_integrator()), np.zeros(2), np.zeros(2), duration=1.0)


def test_unbatched_jacobians_are_refused_with_the_shapes() -> None:
    with pytest.raises(
        DimensionError, match=r"model\.jacobians on a batch of 2 points \(result 0\): expected shape \(2, 2, 2\), got \(2, 2\)"
    ):
        check_model(BatchedStepScalarJacobians())


def test_a_batch_with_the_right_shape_and_the_wrong_rows_is_refused() -> None:
    with pytest.raises(DimensionError, match=r"model\.step on a batch of 2 points: row 0 differs from step at that point alone"):
        check_model(TransposedBatch())


def test_the_name_is_the_callers() -> None:
    with pytest.raises(ConvexMPCError, match=r"^plant\.step on a batch of 2 points"):
        check_model(ScalarPendulum(), "plant")


@pytest.mark.parametrize(
    "model",
    [QuadrupleTank(), cstr(), double_integrator(), NaNModel()],
    ids=["quadruple-tank", "cstr-rk4", "double-integrator", "nan-values"],
)
def test_batched_models_pass(model: object) -> None:
    check_model(model)


def test_rk4_model_of_a_batched_right_hand_side_passes_and_of_a_scalar_one_is_refused() -> None:
    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.stack([x[..., 1], -np.sin(x[..., 0]) + u[..., 0]], axis=-1)

    def jac(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lead = x.shape[:-1]
        a = np.zeros((*lead, 2, 2))
        a[..., 0, 1] = 1.0
        a[..., 1, 0] = -np.cos(x[..., 0])
        b = np.zeros((*lead, 2, 1))
        b[..., 1, 0] = 1.0
        return a, b

    def scalar_jac(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.array([[0.0, 1.0], [-np.cos(x[0]), 0.0]]), np.array([[0.0], [1.0]])

    bounds = ([-3.0, -5.0], [3.0, 5.0], [-1.0], [1.0])
    check_model(RK4Model(f, jac, 2, 1, 0.1, *bounds))
    with pytest.raises(ConvexMPCError, match="Model protocol is batched"):
        check_model(RK4Model(f, scalar_jac, 2, 1, 0.1, *bounds))
