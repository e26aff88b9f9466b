"""Property tests: every controller returns a finite input within its bounds, whatever the state."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from convexmpc import LMPC, LTVMPC, NLMPC, NNMPC, OffsetFreeMPC, SolveStatus
from convexmpc.study.identify import load_shipped_model
from plants import QuadrupleTank

MODEL = QuadrupleTank()
NETWORK = load_shipped_model()
CONTROLLERS = {
    "LMPC": LMPC(MODEL),
    "LTV-MPC": LTVMPC(MODEL),
    "NLMPC": NLMPC(MODEL),
    "NN-MPC": NNMPC(NETWORK),
}

levels = st.floats(min_value=0.0, max_value=1.6, allow_nan=False)  # includes outside the 0.2..1.36 m bounds
setpoints = st.tuples(st.floats(0.25, 1.0), st.floats(0.25, 1.0))


@pytest.mark.parametrize("name", list(CONTROLLERS))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=st.tuples(levels, levels, levels, levels), sp=setpoints, warm=st.booleans())
def test_input_is_finite_and_in_bounds(name: str, x: tuple[float, ...], sp: tuple[float, float], warm: bool) -> None:
    ctrl = CONTROLLERS[name]
    if not warm:
        ctrl.reset()
    try:
        x_ref, u_ref = MODEL.steady_state(*sp)
    except ValueError:  # set-points the pumps cannot hold
        return
    sol = ctrl.step(np.array(x), x_ref, u_ref)
    assert np.isfinite(sol.u).all() and np.isfinite(sol.X).all() and np.isfinite(sol.U).all()
    assert (sol.u >= MODEL.u_min).all() and (sol.u <= MODEL.u_max).all()
    assert (sol.U >= MODEL.u_min).all() and (sol.U <= MODEL.u_max).all()
    assert isinstance(sol.status, SolveStatus)
    assert np.isfinite(sol.objective)


@settings(max_examples=40, deadline=None)
@given(
    q=st.lists(st.floats(0.0, 100.0), min_size=4, max_size=4),
    r=st.lists(st.floats(1e-4, 10.0), min_size=2, max_size=2),
    x=st.tuples(levels, levels, levels, levels),
)
def test_random_weights_keep_inputs_in_bounds(q: list[float], r: list[float], x: tuple[float, ...]) -> None:
    x_ref, u_ref = MODEL.steady_state(0.5, 0.75)
    for make in (LMPC, NLMPC):
        sol = make(MODEL, Q=np.diag(q), R=np.diag(r)).step(np.array(x), x_ref, u_ref)
        assert np.isfinite(sol.u).all()
        assert (sol.u >= MODEL.u_min).all() and (sol.u <= MODEL.u_max).all()


OFFSET_FREE = {
    "LMPC+OF": lambda: OffsetFreeMPC(LMPC(MODEL), controlled=(0, 1)),
    "LTV-MPC+OF": lambda: OffsetFreeMPC(LTVMPC(MODEL), controlled=(0, 1)),
    "NLMPC+OF4": lambda: OffsetFreeMPC(NLMPC(MODEL), target="references"),
    "LMPC+OF-L1": lambda: OffsetFreeMPC(LMPC(MODEL), target="references-l1"),
    "LTV-MPC+OF-L1": lambda: OffsetFreeMPC(LTVMPC(MODEL), target="references-l1"),
    "NLMPC+OF-L1": lambda: OffsetFreeMPC(NLMPC(MODEL), target="references-l1"),
}
reading = st.one_of(levels, st.just(float("nan")))  # a level, or a missing reading


@pytest.mark.parametrize("name", list(OFFSET_FREE))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    ys=st.lists(st.tuples(levels, levels, levels, levels), min_size=1, max_size=1).flatmap(
        lambda first: st.lists(st.tuples(reading, reading, reading, reading), min_size=0, max_size=6).map(
            lambda rest: first + rest
        )
    ),
    sp=setpoints,
)
def test_offset_free_input_is_finite_and_in_bounds(name: str, ys: list[tuple[float, ...]], sp: tuple[float, float]) -> None:
    """Random measurement sequences (jumps, levels outside the bounds, missing readings after the first)."""
    try:
        x_ref, u_ref = MODEL.steady_state(*sp)
    except ValueError:
        return
    ctrl = OFFSET_FREE[name]()
    for y in ys:
        sol = ctrl.step(np.array(y), x_ref, u_ref)
        assert np.isfinite(sol.u).all() and np.isfinite(sol.U).all() and np.isfinite(sol.X).all()
        assert (sol.U >= MODEL.u_min).all() and (sol.U <= MODEL.u_max).all()
        assert np.isfinite(ctrl.x_hat).all() and np.isfinite(ctrl.d_hat).all()
        xs, us = ctrl.target  # type: ignore[misc]
        assert (us >= MODEL.u_min).all() and (us <= MODEL.u_max).all()  # every target mode stays in the input box
        assert np.isfinite(xs).all()
