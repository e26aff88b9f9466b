"""Metrics (DESIGN.md, "Metrics") on hand-built trajectories, and the reference schedule (Table 3)."""

from __future__ import annotations

import numpy as np
import pytest

from convexmpc.control.solution import SolveStatus
from convexmpc.errors import ConfigurationError, ConvexMPCError, DimensionError
from convexmpc.sim.closed_loop import Trajectory
from convexmpc.sim.metrics import steady_state_error, step_time_stats
from convexmpc.sim.schedule import Schedule, Segment
from convexmpc.study.benchmark import PAPER_LEVELS, paper_schedule
from plants import QuadrupleTank

DT = 5.0
T_END = 12000.0
K = int(T_END / DT)  # 2400 steps, 2401 states

# Constant offsets (mm) per segment (rows) and tank (columns).
OFFSETS_MM = np.array(
    [
        [1.0, -2.0, 3.0, 0.0],
        [2.0, 2.0, 2.0, 2.0],
        [-5.0, 0.0, 0.0, 1.0],
        [0.5, -0.5, 4.0, -4.0],
    ]
)
# By hand: mean |offset| per segment: (1+2+3+0)/4, (2+2+2+2)/4, (5+0+0+1)/4, (0.5+0.5+4+4)/4
SEG_MM = np.array([1.5, 2.0, 1.5, 2.25])
SSE_MM = 7.25 / 4  # = 1.8125
# per tank: (1+2+5+0.5)/4, (2+2+0+0.5)/4, (3+2+0+4)/4, (0+2+1+4)/4
TANK_MM = np.array([2.125, 1.125, 2.25, 1.75])


@pytest.fixture(scope="module")
def plant() -> QuadrupleTank:
    return QuadrupleTank()


@pytest.fixture(scope="module")
def schedule(plant: QuadrupleTank) -> Schedule:
    return paper_schedule(plant)


def make_traj(x: np.ndarray, step_time: np.ndarray | None = None, t: np.ndarray | None = None) -> Trajectory:
    k = x.shape[0] - 1
    nx = x.shape[1]
    return Trajectory(
        t=np.arange(k + 1) * DT if t is None else t,
        x=x,
        y=x,
        u=np.zeros((k, 2)),
        x_ref=np.zeros((k, nx)),
        u_ref=np.zeros((k, 2)),
        step_time=np.full(k, 1e-3) if step_time is None else step_time,
        iterations=np.zeros(k, dtype=np.int64),
        status=(SolveStatus.SOLVED,) * k,
    )


def idx(t: float) -> int:
    """Sample index of time t."""
    return round(t / DT)


def offset_states(schedule: Schedule, offsets_mm: np.ndarray) -> np.ndarray:
    """States = segment reference + offset, the sample at t belonging to the segment with t_start < t <= t_end."""
    x = np.empty((K + 1, 4))
    for i in range(K + 1):
        t = i * DT
        s = 0 if t == 0 else next(j for j, seg in enumerate(schedule.segments) if seg.t_start < t <= seg.t_end)
        x[i] = schedule.segments[s].x_ref + offsets_mm[s] * 1e-3
    return x


# ---- steady_state_error ----------------------------------------------------------------------


def test_zero_error_on_exact_references(schedule: Schedule) -> None:
    err = steady_state_error(make_traj(offset_states(schedule, np.zeros((4, 4)))), schedule)
    assert err.sse_mm == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(err.per_segment_tank_mm, 0.0, atol=1e-12)


def test_constant_offsets(schedule: Schedule) -> None:
    err = steady_state_error(make_traj(offset_states(schedule, OFFSETS_MM)), schedule)
    assert err.sse_mm == pytest.approx(SSE_MM, rel=1e-9)
    np.testing.assert_allclose(err.per_tank_mm, TANK_MM, rtol=1e-9)
    np.testing.assert_allclose(err.per_segment_mm, SEG_MM, rtol=1e-9)
    np.testing.assert_allclose(err.per_segment_tank_mm, np.abs(OFFSETS_MM), rtol=1e-9, atol=1e-12)
    assert err.per_tank_mm.shape == (4,)
    assert err.per_segment_mm.shape == (4,)
    assert err.per_segment_tank_mm.shape == (4, 4)
    assert isinstance(err.sse_mm, float)


def test_sign_of_offset_does_not_matter(schedule: Schedule) -> None:
    a = steady_state_error(make_traj(offset_states(schedule, OFFSETS_MM)), schedule)
    b = steady_state_error(make_traj(offset_states(schedule, -OFFSETS_MM)), schedule)
    assert a.sse_mm == pytest.approx(b.sse_mm, rel=1e-12)


def test_transient_outside_window_does_not_count(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    for seg in schedule.segments:
        # huge errors everywhere in the segment up to and including t_end - 600 (the open end of the window)
        x[idx(seg.t_start) + 1 : idx(seg.t_end - 600.0) + 1] += 0.5
    x[0] += 0.5
    err = steady_state_error(make_traj(x), schedule)
    assert err.sse_mm == pytest.approx(SSE_MM, rel=1e-9)
    np.testing.assert_allclose(err.per_segment_tank_mm, np.abs(OFFSETS_MM), rtol=1e-9, atol=1e-12)


def test_window_has_120_samples_and_its_first_one_counts(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    seg0 = schedule.segments[0]
    # first sample inside the window of segment 0: t = 3000 - 600 + 5 = 2405 s
    x[idx(seg0.t_end - 600.0 + DT), 0] += 0.119  # tank 1: |1 mm + 119 mm| = 120 mm on 1 of 120 samples
    err = steady_state_error(make_traj(x), schedule)
    # tank 1, segment 0: (119 * 1 + 120) / 120 = 239/120 mm
    expected = np.abs(OFFSETS_MM).copy()
    expected[0, 0] = 239.0 / 120.0
    np.testing.assert_allclose(err.per_segment_tank_mm, expected, rtol=1e-9, atol=1e-12)
    assert err.per_segment_mm[0] == pytest.approx((239.0 / 120.0 + 2.0 + 3.0 + 0.0) / 4, rel=1e-9)
    assert err.sse_mm == pytest.approx(expected.mean(), rel=1e-9)


def test_state_at_segment_end_counts_for_that_segment(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    # the state at t = 3000 s is the last one produced under segment 0's reference
    x[idx(3000.0)] = schedule.segments[0].x_ref + np.array([0.121, 0.0, 0.0, 0.0])
    err = steady_state_error(make_traj(x), schedule)
    expected = np.abs(OFFSETS_MM).copy()
    # segment 0 tank 1: (119 * 1 + 121) / 120 = 2 mm; tanks 2-4 at t = 3000 now have zero error
    expected[0] = [2.0, 2.0 * 119 / 120, 3.0 * 119 / 120, 0.0]
    np.testing.assert_allclose(err.per_segment_tank_mm, expected, rtol=1e-9, atol=1e-12)
    # segment 1's window (3405 .. 6000 s) is unaffected
    np.testing.assert_allclose(err.per_segment_tank_mm[1:], np.abs(OFFSETS_MM[1:]), rtol=1e-9, atol=1e-12)


def test_state_just_after_window_end_belongs_to_next_segment(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    x[idx(3005.0)] += 1.0  # first state under segment 1: a transient, outside every window
    x[idx(6000.0 - 600.0)] += 1.0  # open end of segment 1's window
    err = steady_state_error(make_traj(x), schedule)
    np.testing.assert_allclose(err.per_segment_tank_mm, np.abs(OFFSETS_MM), rtol=1e-9, atol=1e-12)


def test_last_state_of_run_counts(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    x[-1, 3] = schedule.segments[3].x_ref[3] - 0.116  # tank 4 at t = 12000 s: -116 mm instead of -4 mm
    # tank 4, segment 3: 119 samples at -4 mm, the last at -116 mm -> (119 * 4 + 116) / 120 = 592 / 120
    err = steady_state_error(make_traj(x), schedule)
    assert err.per_segment_tank_mm[3, 3] == pytest.approx(592.0 / 120.0, rel=1e-9)


def test_trajectory_longer_than_schedule(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    extra = np.vstack([x, np.full((10, 4), 5.0)])  # 50 s beyond the end with big errors
    err = steady_state_error(make_traj(extra), schedule)
    assert err.sse_mm == pytest.approx(SSE_MM, rel=1e-9)


def test_custom_window(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    # error of 10 mm on tank 1 from t_end - 1200 (excluded) to t_end - 600 (included) of every segment
    for seg in schedule.segments:
        x[idx(seg.t_end - 1200.0) + 1 : idx(seg.t_end - 600.0) + 1, 0] = seg.x_ref[0] + 0.010
    short = steady_state_error(make_traj(x), schedule, window=600.0)
    assert short.sse_mm == pytest.approx(SSE_MM, rel=1e-9)
    long = steady_state_error(make_traj(x), schedule, window=1200.0)
    # tank 1: half the window at 10 mm, half at the segment's offset
    expected_t1 = (10.0 + np.abs(OFFSETS_MM[:, 0])) / 2
    np.testing.assert_allclose(long.per_segment_tank_mm[:, 0], expected_t1, rtol=1e-9)
    np.testing.assert_allclose(long.per_segment_tank_mm[:, 1:], np.abs(OFFSETS_MM[:, 1:]), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("window", [3000.0 + 1e-6, 3005.0, 1e5])
def test_window_longer_than_segment(schedule: Schedule, window: float) -> None:
    traj = make_traj(offset_states(schedule, OFFSETS_MM))
    with pytest.raises(ConfigurationError) as ei:
        steady_state_error(traj, schedule, window=window)
    assert isinstance(ei.value, ValueError)
    assert "window" in str(ei.value)


def test_window_equal_to_segment_is_allowed(schedule: Schedule) -> None:
    x = offset_states(schedule, OFFSETS_MM)
    err = steady_state_error(make_traj(x), schedule, window=3000.0)
    # t = 0 is excluded (0 > 0 is false): 600 samples of the constant offset per segment
    np.testing.assert_allclose(err.per_segment_tank_mm, np.abs(OFFSETS_MM), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("window", [0.0, -600.0, np.nan])
def test_window_not_positive(schedule: Schedule, window: float) -> None:
    traj = make_traj(offset_states(schedule, OFFSETS_MM))
    with pytest.raises(ConfigurationError) as ei:
        steady_state_error(traj, schedule, window=window)
    assert "window" in str(ei.value)


@pytest.mark.parametrize("n_states", [K, K - 120, 2])
def test_trajectory_too_short(schedule: Schedule, n_states: int) -> None:
    x = offset_states(schedule, OFFSETS_MM)[:n_states]
    with pytest.raises(ConfigurationError) as ei:
        steady_state_error(make_traj(x), schedule)
    assert isinstance(ei.value, ValueError)
    assert "traj" in str(ei.value)
    assert "12000" in str(ei.value)


def test_trajectory_state_size_mismatch(schedule: Schedule) -> None:
    # three states against four-state references: a hierarchy error naming the trajectory, not a numpy broadcast error
    x = offset_states(schedule, OFFSETS_MM)[:, :3]
    with pytest.raises(ConvexMPCError) as ei:
        steady_state_error(make_traj(x), schedule)
    assert isinstance(ei.value, DimensionError), f"got {type(ei.value).__name__}: {ei.value}"


# ---- step_time_stats --------------------------------------------------------------------------


def test_step_time_stats_small() -> None:
    ms = np.array([3.0, 1.0, 10.0, 2.0, 4.0])  # sorted: 1 2 3 4 10
    traj = make_traj(np.zeros((6, 4)), step_time=ms * 1e-3)
    st = step_time_stats(traj)
    assert st.mean_ms == pytest.approx(4.0, rel=1e-12)
    assert st.median_ms == pytest.approx(3.0, rel=1e-12)
    # linear interpolation: position 0.95 * 4 = 3.8 between 4 and 10 -> 4 + 0.8 * 6
    assert st.p95_ms == pytest.approx(8.8, rel=1e-12)
    assert st.max_ms == pytest.approx(10.0, rel=1e-12)
    assert st.count == 5


def test_step_time_stats_one_to_hundred() -> None:
    ms = np.arange(100, 0, -1, dtype=float)  # 100 .. 1 ms, reversed on purpose
    st = step_time_stats(make_traj(np.zeros((101, 4)), step_time=ms * 1e-3))
    assert st.mean_ms == pytest.approx(50.5, rel=1e-12)
    assert st.median_ms == pytest.approx(50.5, rel=1e-12)
    assert st.p95_ms == pytest.approx(95.05, rel=1e-12)  # position 0.95 * 99 = 94.05
    assert st.max_ms == pytest.approx(100.0, rel=1e-12)
    assert st.count == 100


def test_step_time_stats_outlier_moves_mean_not_median() -> None:
    ms = np.full(40, 2.0)
    ms[7] = 1000.0
    st = step_time_stats(make_traj(np.zeros((41, 4)), step_time=ms * 1e-3))
    assert st.median_ms == pytest.approx(2.0)
    assert st.mean_ms == pytest.approx((39 * 2.0 + 1000.0) / 40)
    assert st.max_ms == pytest.approx(1000.0)
    assert st.p95_ms == pytest.approx(2.0)  # 1 outlier in 40 is above the 95th percentile


# ---- Schedule --------------------------------------------------------------------------------


def test_paper_schedule_segments(plant: QuadrupleTank, schedule: Schedule) -> None:
    segs = schedule.segments
    assert len(segs) == 4
    assert [(s.t_start, s.t_end) for s in segs] == [(0.0, 3000.0), (3000.0, 6000.0), (6000.0, 9000.0), (9000.0, 12000.0)]
    assert schedule.duration == 12000.0
    levels = [(0.65, 0.65), (0.30, 0.30), (0.50, 0.75), (0.90, 0.75)]
    assert [(h1, h2) for _, h1, h2 in PAPER_LEVELS] == levels
    for seg, (h1, h2) in zip(segs, levels, strict=True):
        x_ss, u_ss = plant.steady_state(h1, h2)
        np.testing.assert_array_equal(seg.x_ref, x_ss)
        np.testing.assert_array_equal(seg.u_ref, u_ss)
        assert seg.x_ref[:2].tolist() == [h1, h2]
        assert seg.x_ref.shape == (4,) and seg.u_ref.shape == (2,)


def test_paper_schedule_table3_row(schedule: Schedule) -> None:
    seg = schedule.segments[2]  # (0.50, 0.75): Table 3 gives x3 = 0.305, x4 = 1.200, u = (2.201, 1.361)
    np.testing.assert_allclose(seg.x_ref[2:], [0.305, 1.200], atol=5e-4)
    np.testing.assert_allclose(seg.u_ref, [2.201, 1.361], atol=5e-4)


def test_schedule_references_are_read_only(schedule: Schedule) -> None:
    with pytest.raises(ValueError):
        schedule.segments[0].x_ref[0] = 1.0


@pytest.mark.parametrize(
    ("t", "index"),
    [
        (0.0, 0),
        (-1.0, 0),
        (2999.9, 0),
        (3000.0, 1),
        (3000.1, 1),
        (5999.999, 1),
        (6000.0, 2),
        (9000.0, 3),
        (11999.0, 3),
        (12000.0, 3),
        (12005.0, 3),
        (1e9, 3),
    ],
)
def test_schedule_at(schedule: Schedule, t: float, index: int) -> None:
    assert schedule.index_at(t) == index
    x_ref, u_ref = schedule.at(t)
    np.testing.assert_array_equal(x_ref, schedule.segments[index].x_ref)
    np.testing.assert_array_equal(u_ref, schedule.segments[index].u_ref)


def _seg(t0: float, t1: float, nx: int = 4) -> Segment:
    return Segment(t0, t1, np.full(nx, 0.5), np.ones(2))


@pytest.mark.parametrize(
    "segments",
    [
        (_seg(0, 3000), _seg(3100, 6000)),  # gap
        (_seg(0, 3000), _seg(2900, 6000)),  # overlap
        (_seg(0, 3000), _seg(3000, 6000), _seg(5000, 9000)),  # overlap later
        (_seg(100, 3000),),  # does not start at 0
        (),  # empty
    ],
    ids=["gap", "overlap", "overlap_later", "late_start", "empty"],
)
def test_schedule_rejects_bad_segments(segments: tuple[Segment, ...]) -> None:
    with pytest.raises(ConfigurationError) as ei:
        Schedule(segments)
    assert isinstance(ei.value, ValueError)
    assert "segment" in str(ei.value)


def test_schedule_rejects_mixed_reference_shapes() -> None:
    with pytest.raises(DimensionError):
        Schedule((_seg(0, 3000), _seg(3000, 6000, nx=3)))


@pytest.mark.parametrize(("t0", "t1"), [(10.0, 10.0), (10.0, 5.0), (-5.0, 10.0), (0.0, np.inf), (np.nan, 10.0)])
def test_segment_rejects_bad_times(t0: float, t1: float) -> None:
    with pytest.raises(ConfigurationError) as ei:
        _seg(t0, t1)
    assert "t_start" in str(ei.value)


def test_segment_rejects_non_finite_reference() -> None:
    with pytest.raises(DimensionError) as ei:
        Segment(0.0, 10.0, np.array([0.5, np.nan, 0.5, 0.5]), np.ones(2))
    assert "x_ref" in str(ei.value)


def test_constant_schedule() -> None:
    s = Schedule.constant(np.full(4, 0.5), np.ones(2), 600.0)
    assert len(s.segments) == 1 and s.duration == 600.0
    assert s.index_at(599.0) == 0 and s.index_at(600.0) == 0
