"""Benchmark metrics (DESIGN.md, "Metrics"): steady-state tracking error and step-time statistics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError, DimensionError
from convexmpc.sim.closed_loop import Trajectory
from convexmpc.sim.schedule import Schedule

__all__ = ["TimingStats", "TrackingError", "steady_state_error", "step_time_stats"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class TrackingError:
    """Average steady-state absolute error, millimetres.

    Attributes
    ----------
    sse_mm : float
        Mean over segments of the mean ``|h_i - h_ref,i|`` over the window and all tanks.
    per_tank_mm : ndarray, shape (nx,)
        The same, per tank (mean over segments).
    per_segment_mm : ndarray, shape (S,)
        Mean over the window and all tanks, per segment.
    per_segment_tank_mm : ndarray, shape (S, nx)
        Mean over the window, per segment and tank.
    """

    sse_mm: float
    per_tank_mm: FloatArray
    per_segment_mm: FloatArray
    per_segment_tank_mm: FloatArray


@dataclass(frozen=True)
class TimingStats:
    """Statistics of ``controller.step`` wall times, milliseconds."""

    mean_ms: float
    median_ms: float
    p95_ms: float
    max_ms: float
    count: int


def steady_state_error(traj: Trajectory, schedule: Schedule, window: float = 600.0) -> TrackingError:
    """Steady-state error of a closed-loop run (the paper's Table 5 metric).

    For each segment ``[t_start, t_end)`` the states at the sample times
    ``t_end - window < t <= t_end`` (the state at ``t_end`` is the last one produced under
    that segment's reference) are compared with the segment's ``x_ref``.

    Raises
    ------
    ConfigurationError
        If the window is not positive or longer than a segment, or the trajectory does
        not cover the schedule.
    """
    if not window > 0:
        raise ConfigurationError(f"window: expected a positive number of seconds, got {window}")
    if traj.t[-1] < schedule.duration - 1e-9:
        raise ConfigurationError(f"traj: covers {traj.t[-1]} s, the schedule needs {schedule.duration} s")
    nx = traj.x.shape[1]
    if schedule.segments[0].x_ref.shape != (nx,):
        raise DimensionError(
            f"schedule: references of shape {schedule.segments[0].x_ref.shape} do not match the trajectory's {nx} states"
        )
    rows = []
    for seg in schedule.segments:
        if window > seg.t_end - seg.t_start:
            raise ConfigurationError(f"window: {window} s is longer than the segment [{seg.t_start}, {seg.t_end}) s")
        mask = (traj.t > seg.t_end - window + 1e-9) & (traj.t <= seg.t_end + 1e-9)
        err = np.abs(traj.x[mask] - seg.x_ref).mean(axis=0)
        rows.append(err)
    per_seg_tank = np.array(rows) * 1e3
    per_seg = per_seg_tank.mean(axis=1)
    return TrackingError(
        sse_mm=float(per_seg.mean()),
        per_tank_mm=per_seg_tank.mean(axis=0),
        per_segment_mm=per_seg,
        per_segment_tank_mm=per_seg_tank,
    )


def step_time_stats(traj: Trajectory) -> TimingStats:
    """Mean, median, 95th percentile and maximum of the controller step times."""
    if traj.step_time.size == 0:
        raise ConfigurationError("traj: has no steps to time")
    ms = traj.step_time * 1e3
    return TimingStats(
        mean_ms=float(ms.mean()),
        median_ms=float(np.median(ms)),
        p95_ms=float(np.percentile(ms, 95)),
        max_ms=float(ms.max()),
        count=int(ms.size),
    )
