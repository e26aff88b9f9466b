"""References over time for the closed loop: what each control step is given.

A *reference source* answers, at time ``t``, the references of one step
(:class:`StepReferences`): the output reference (the states' by default), optionally an input
reference and a measured disturbance, each either one vector (held over the horizon) or a
preview over the horizon.  Two sources are provided:

- :class:`~convexmpc.sim.schedule.Schedule`: piecewise-constant references, no preview (the
  paper's set-point changes come as a surprise to the controller);
- :class:`ReferenceTrajectory`: references as functions of time or sampled on a time grid,
  previewed over the horizon by default (``y(t + k dt)`` for ``k = 0..N``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError

__all__ = ["ReferenceSource", "ReferenceTrajectory", "StepReferences"]

FloatArray = NDArray[np.float64]

#: A reference given as a function of time ``t`` (s), or as samples on a time grid.
Signal = Callable[[float], ArrayLike] | ArrayLike


@dataclass(frozen=True, eq=False)
class StepReferences:
    """The references of one control step.

    Attributes
    ----------
    y : ndarray
        Output reference, ``(ny,)`` or a preview ``(N+1, ny)``.
    u : ndarray or None
        Input reference, ``(nu,)`` or ``(N, nu)``; None: the controller computes its steady target.
    d : ndarray or None
        Measured disturbance of the prediction, ``(nx,)`` or ``(N, nx)``; None: none.
    """

    y: FloatArray
    u: FloatArray | None = None
    d: FloatArray | None = None


@runtime_checkable
class ReferenceSource(Protocol):
    """What :func:`~convexmpc.simulate` asks of references over time."""

    @property
    def duration(self) -> float | None:
        """End time of the references in seconds (None: unbounded; ``simulate`` then needs ``duration``)."""
        ...

    def references(self, t: float, dt: float, horizon: int) -> StepReferences:
        """The references of the step at time ``t`` for a controller with sampling period ``dt`` and ``horizon``."""
        ...


class _Sampled:
    """One signal: a function of time, or samples on a grid held (``"previous"``) or interpolated (``"linear"``)."""

    def __init__(self, name: str, signal: Signal, times: FloatArray | None, hold: str) -> None:
        self.name = name
        if callable(signal):
            self.fn: Callable[[float], ArrayLike] | None = signal
            self.values = None
            probe = np.asarray(signal(0.0), dtype=np.float64)
            if probe.ndim != 1 or not np.isfinite(probe).all():
                raise DimensionError(f"{name}: the function must return a finite vector, got {probe!r} at t = 0")
            self.size = probe.size
            return
        self.fn = None
        try:
            values = np.array(signal, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DimensionError(f"{name}: expected a function of time or an array (K, n), got {signal!r}") from exc
        if values.ndim != 2 or values.shape[0] < 1:
            raise DimensionError(f"{name}: expected samples of shape (K, n), got {values.shape}")
        if not np.isfinite(values).all():
            raise NotFiniteError(f"{name}: expected finite samples")
        if times is None:
            raise ConfigurationError(f"{name}: samples need times= (the time of each row, seconds)")
        if times.shape != (values.shape[0],):
            raise DimensionError(f"times: expected shape ({values.shape[0]},) for {name}, got {times.shape}")
        self.values = values
        self.times = times
        self.size = values.shape[1]
        self.hold = hold

    def at(self, ts: FloatArray) -> FloatArray:
        """The signal at the times ``ts``, shape ``(len(ts), n)``."""
        if self.fn is not None:
            out = np.array([np.asarray(self.fn(float(t)), dtype=np.float64) for t in ts])
            if out.shape != (ts.size, self.size) or not np.isfinite(out).all():
                raise NotFiniteError(f"{self.name}: the function returned a non-finite value or a wrong shape near t = {ts[0]} s")
            return out
        assert self.values is not None
        if self.hold == "previous":
            idx = np.clip(np.searchsorted(self.times, ts, side="right") - 1, 0, self.values.shape[0] - 1)
            return self.values[idx]
        return np.column_stack([np.interp(ts, self.times, self.values[:, j]) for j in range(self.size)])


class ReferenceTrajectory:
    """References that vary over time, previewed over the horizon.

    Parameters
    ----------
    y
        Output reference (the states' by default): a function ``t -> (ny,)`` or samples
        ``(K, ny)`` at ``times``.
    u
        Input reference, the same way (``(nu,)`` per time); None: the controller computes its
        steady target from ``y``.
    d
        Measured disturbance of the prediction (``(nx,)`` per time); None: none.
    times
        Sample times (s), increasing, for sampled signals.
    duration
        End time (s); default the last sample time for sampled signals, None for functions.
    preview
        Give each step the references over its horizon (``y`` at ``t + k dt``, ``k = 0..N``;
        ``u`` and ``d`` at ``k = 0..N-1``); False: the values at ``t`` only.
    hold
        ``"previous"`` (zero-order hold of the samples, default) or ``"linear"``.
    """

    def __init__(
        self,
        y: Signal,
        *,
        u: Signal | None = None,
        d: Signal | None = None,
        times: ArrayLike | None = None,
        duration: float | None = None,
        preview: bool = True,
        hold: str = "previous",
    ) -> None:
        if hold not in ("previous", "linear"):
            raise ConfigurationError(f"hold: expected 'previous' or 'linear', got {hold!r}")
        t = None if times is None else np.asarray(times, dtype=np.float64)
        if t is not None and (t.ndim != 1 or not np.isfinite(t).all() or (np.diff(t) <= 0).any()):
            raise ConfigurationError("times: expected increasing finite sample times (s)")
        self._y = _Sampled("y", y, t, hold)
        self._u = None if u is None else _Sampled("u", u, t, hold)
        self._d = None if d is None else _Sampled("d", d, t, hold)
        if duration is None and t is not None:
            duration = float(t[-1])
        if duration is not None and not (np.isfinite(duration) and duration > 0):
            raise ConfigurationError(f"duration: expected a positive number of seconds, got {duration!r}")
        self._duration = None if duration is None else float(duration)
        self.preview = bool(preview)

    @property
    def duration(self) -> float | None:
        """End time (s), or None."""
        return self._duration

    def references(self, t: float, dt: float, horizon: int) -> StepReferences:
        """The references of the step at ``t`` (previews over ``horizon`` samples of ``dt``)."""
        if not self.preview:
            ts = np.array([t], dtype=np.float64)
            y = self._y.at(ts)[0]
            u = None if self._u is None else self._u.at(ts)[0]
            d = None if self._d is None else self._d.at(ts)[0]
            return StepReferences(y, u, d)
        ts = np.asarray(t + dt * np.arange(horizon + 1), dtype=np.float64)
        y = self._y.at(ts)
        u = None if self._u is None else self._u.at(ts[:-1])
        d = None if self._d is None else self._d.at(ts[:-1])
        return StepReferences(y, u, d)
