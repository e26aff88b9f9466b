"""Closed-loop simulation: controller step, plant step, repeat.

The plant may differ from the controller's model (that is the point of the benchmark).
Only ``controller.step`` is timed, never the plant.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, DimensionError
from convexmpc.schedule import Schedule
from convexmpc.solution import Solution, SolveStatus
from convexmpc.validation import as_vector, check_model

__all__ = ["Controller", "Trajectory", "simulate", "PAPER_X0"]

FloatArray = NDArray[np.float64]

#: Initial levels of the benchmark, metres.
PAPER_X0: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 0.6)


class Controller(Protocol):
    """What :func:`simulate` needs of a controller."""

    def step(self, x: FloatArray, x_ref: FloatArray, u_ref: FloatArray) -> Solution:
        """Return the plan from state ``x``."""
        ...

    def reset(self) -> None:
        """Forget internal state (warm starts)."""
        ...


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Result of :func:`simulate`.

    Attributes
    ----------
    t : ndarray, shape (K+1,)
        Sample times, seconds.
    x : ndarray, shape (K+1, nx)
        True plant states at the sample times.
    u : ndarray, shape (K, nu)
        Applied inputs (held over ``[t_k, t_{k+1})``).
    x_ref, u_ref : ndarray, shapes (K, nx), (K, nu)
        References given to the controller at each step.
    step_time : ndarray, shape (K,)
        Wall time of each ``controller.step`` call, seconds.
    iterations : ndarray, shape (K,)
        Solver iterations per step.
    status : tuple of SolveStatus
        Outcome of each step.
    """

    t: FloatArray
    x: FloatArray
    u: FloatArray
    x_ref: FloatArray
    u_ref: FloatArray
    step_time: FloatArray
    iterations: NDArray[np.int64]
    status: tuple[SolveStatus, ...]

    @property
    def dt(self) -> float:
        """Sampling period, seconds."""
        return float(self.t[1] - self.t[0])

    @property
    def fallbacks(self) -> int:
        """Number of steps on which the controller fell back."""
        return sum(s is SolveStatus.FALLBACK for s in self.status)


def simulate(
    plant: object,
    controller: Controller,
    schedule: Schedule | None = None,
    x0: ArrayLike | None = None,
    *,
    duration: float | None = None,
    progress: bool = False,
) -> Trajectory:
    """Run the closed loop ``u_k = controller.step(x_k, ...)``, ``x_{k+1} = plant.step(x_k, u_k)``.

    Parameters
    ----------
    plant
        A :class:`plants.protocol.Model` that is simulated (it need not be the
        controller's model).
    controller
        Anything with ``step(x, x_ref, u_ref) -> Solution`` and ``reset()``.
    schedule
        References over time; default: the paper's Table 3 schedule for ``plant``.
    x0
        Initial state; default: the paper's (0.6, 0.6, 0.6, 0.6) m for a four-state plant.
    duration
        Simulated time in seconds; default: the schedule's duration.
    progress
        Show a progress bar (tqdm).

    Returns
    -------
    Trajectory
    """
    check_model(plant, "plant")
    nx, nu, dt = int(plant.nx), int(plant.nu), float(plant.dt)  # type: ignore[attr-defined]
    if schedule is None:
        schedule = Schedule.paper(plant)
    if x0 is None:
        if nx != len(PAPER_X0):
            raise ConfigurationError(f"x0: required for a plant with nx={nx} (the default is for the 4-tank benchmark)")
        x0 = PAPER_X0
    x = as_vector("x0", x0, nx)
    t_end = schedule.duration if duration is None else float(duration)
    if not (np.isfinite(t_end) and t_end >= dt):
        raise ConfigurationError(f"duration: expected at least one sampling period ({dt} s), got {t_end}")
    steps = int(round(t_end / dt))
    seg0 = schedule.segments[0]
    if seg0.x_ref.shape != (nx,) or seg0.u_ref.shape != (nu,):
        raise DimensionError(f"schedule: expected references of shapes ({nx},) and ({nu},), got {seg0.x_ref.shape} and {seg0.u_ref.shape}")

    xs = np.empty((steps + 1, nx))
    us = np.empty((steps, nu))
    xr = np.empty((steps, nx))
    ur = np.empty((steps, nu))
    times = np.empty(steps)
    iters = np.empty(steps, dtype=np.int64)
    status: list[SolveStatus] = []
    xs[0] = x
    controller.reset()
    rng = range(steps)
    if progress:
        from tqdm import tqdm

        rng = tqdm(rng, desc=type(controller).__name__, unit="step", leave=False)
    for k in rng:
        x_ref, u_ref = schedule.at(k * dt)
        t0 = time.perf_counter()
        sol = controller.step(x, x_ref, u_ref)
        times[k] = time.perf_counter() - t0
        x = plant.step(x, sol.u)  # type: ignore[attr-defined]
        xs[k + 1] = x
        us[k] = sol.u
        xr[k] = x_ref
        ur[k] = u_ref
        iters[k] = sol.iterations
        status.append(sol.status)
    return Trajectory(
        t=np.arange(steps + 1) * dt,
        x=xs,
        u=us,
        x_ref=xr,
        u_ref=ur,
        step_time=times,
        iterations=iters,
        status=tuple(status),
    )
