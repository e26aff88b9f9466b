"""Reference schedules: piecewise-constant references over time."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, DimensionError
from convexmpc.sim.references import StepReferences

__all__ = ["Schedule", "Segment"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Segment:
    """A constant reference ``(x_ref, u_ref)`` held over ``[t_start, t_end)`` seconds."""

    t_start: float
    t_end: float
    x_ref: FloatArray
    u_ref: FloatArray

    def __post_init__(self) -> None:
        if not (np.isfinite(self.t_start) and np.isfinite(self.t_end) and self.t_end > self.t_start >= 0):
            raise ConfigurationError(f"t_start/t_end: expected 0 <= t_start < t_end, got {self.t_start}, {self.t_end}")
        for name in ("x_ref", "u_ref"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.ndim != 1 or not np.isfinite(arr).all():
                raise DimensionError(f"{name}: expected a finite vector, got shape {arr.shape}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)


@dataclass(frozen=True, eq=False)
class Schedule:
    """Consecutive :class:`Segment` objects starting at 0 s, without gaps."""

    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        if not segs:
            raise ConfigurationError("segments: expected at least one segment")
        if segs[0].t_start != 0.0:
            raise ConfigurationError(f"segments: the first segment must start at 0 s, got {segs[0].t_start}")
        for a, b in itertools.pairwise(segs):
            if b.t_start != a.t_end:
                raise ConfigurationError(f"segments: gap or overlap between {a.t_end} s and {b.t_start} s")
            if b.x_ref.shape != a.x_ref.shape or b.u_ref.shape != a.u_ref.shape:
                raise DimensionError("segments: every segment must have references of the same shapes")
        object.__setattr__(self, "segments", segs)

    @property
    def duration(self) -> float:
        """End time of the last segment, seconds."""
        return self.segments[-1].t_end

    def index_at(self, t: float) -> int:
        """Index of the segment active at time ``t`` (the last one from its end on)."""
        for i, seg in enumerate(self.segments):
            if t < seg.t_end:
                return i
        return len(self.segments) - 1

    def at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """References ``(x_ref, u_ref)`` active at time ``t``."""
        seg = self.segments[self.index_at(t)]
        return seg.x_ref, seg.u_ref

    def references(self, t: float, dt: float, horizon: int) -> StepReferences:
        """The references of the step at ``t``: the active segment's, held over the horizon (no preview)."""
        seg = self.segments[self.index_at(t)]
        return StepReferences(seg.x_ref, seg.u_ref)

    @classmethod
    def constant(cls, x_ref: ArrayLike, u_ref: ArrayLike, duration: float) -> Schedule:
        """One constant reference for ``duration`` seconds."""
        return cls((Segment(0.0, float(duration), np.asarray(x_ref), np.asarray(u_ref)),))
