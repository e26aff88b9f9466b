"""Closed-loop simulation: controller step, plant step, repeat.

The plant may differ from the controller's model (that is the point of the benchmark).
Only ``controller.step`` is timed, never the plant.

Missing measurements
--------------------
A reading that is NaN or infinite (a sensor dropout, :class:`plants.faults.SensorDropout`)
never reaches the controller: :func:`simulate` replaces each non-finite entry by the last
finite reading of that sensor (before the first one: the entry of ``x0``, the known initial
state), keeps running, and records which entries it replaced in
:attr:`Trajectory.dropped` (count: :attr:`Trajectory.dropouts`).  Holding the last value
is what a PLC does with a bad-quality input; the controller sees a frozen level.

A controller with an estimator that can do better says so with the class attribute
``handles_missing_measurements = True`` (:class:`~convexmpc.OffsetFreeMPC`): it is given
the reading with NaN in the missing entries (from the second sample on) and its filter
predicts those levels instead of correcting them.

Non-finite true states
----------------------
A true state (:meth:`Plant.true_state`: the plant's levels, an FMU's true-level outputs)
that holds NaN or infinity is not a dropout but a broken plant: :func:`simulate` stops
with :class:`~convexmpc.errors.NotFiniteError` naming the plant and the simulated time,
so no metric and no file is computed from it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from convexmpc.control.solution import Solution, SolveStatus
from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError
from convexmpc.model.check import check_model
from convexmpc.model.protocol import Model, ModelPlant, Plant
from convexmpc.sim.references import ReferenceSource, StepReferences
from convexmpc.sim.schedule import Schedule
from convexmpc.validation import as_vector

__all__ = ["Controller", "Trajectory", "plant_name", "simulate"]

FloatArray = NDArray[np.float64]


class Controller(Protocol):
    """What :func:`simulate` needs of a controller: ``step(x, y_ref, u_ref)`` (and ``d=``), ``reset()``.

    A controller given previews or measured disturbances also needs ``horizon`` (its
    number of prediction steps), and accepts ``d=`` (the measured disturbance).
    """

    def step(self, x: Any, y_ref: Any, u_ref: Any = None, /, *, d: Any = None) -> Solution:
        """Return the plan from the measured state ``x``."""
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
        True plant states (levels) at the sample times.
    y : ndarray, shape (K+1, nx)
        What the sensors read at the sample times (equal to ``x`` for an exact plant);
        the controller was given ``y``, its non-finite entries (``dropped``) held at the
        sensor's last finite reading.
    u : ndarray, shape (K, nu)
        Applied inputs (held over ``[t_k, t_{k+1})``).
    x_ref, u_ref : ndarray, shapes (K, ny), (K, nu)
        References given to the controller at each step (the first row of a preview; the
        tracked outputs', the states' by default).  Where no input reference was given,
        ``u_ref`` holds the controller's steady target input (NaN if it reported none).
    step_time : ndarray, shape (K,)
        Wall time of each ``controller.step`` call, seconds.
    iterations : ndarray, shape (K,)
        Solver iterations per step.
    status : tuple of SolveStatus
        Outcome of each step.
    dropped : ndarray of bool, shape (K+1, nx), or None
        Entries of ``y`` that were not finite: replaced by the sensor's last finite reading
        before the controller saw them, or passed on as NaN to a controller that handles
        missing readings (see the module docstring); None: not recorded.
    """

    t: FloatArray
    x: FloatArray
    y: FloatArray
    u: FloatArray
    x_ref: FloatArray
    u_ref: FloatArray
    step_time: FloatArray
    iterations: NDArray[np.int64]
    status: tuple[SolveStatus, ...]
    dropped: NDArray[np.bool_] | None = None

    @property
    def dt(self) -> float:
        """Sampling period, seconds."""
        return float(self.t[1] - self.t[0])

    @property
    def fallbacks(self) -> int:
        """Number of steps on which the controller fell back."""
        return sum(s is SolveStatus.FALLBACK for s in self.status)

    @property
    def unconverged(self) -> int:
        """Number of steps on which an SQP stopped unconverged (``MAX_ITER`` or ``MAX_TIME``)."""
        return sum(SolveStatus(s).unconverged for s in self.status)

    @property
    def dropouts(self) -> int:
        """Number of sensor readings (sample, sensor) that were missing and held at their last value."""
        return 0 if self.dropped is None else int(self.dropped.sum())


def simulate(
    plant: Plant | Model,
    controller: Controller,
    references: Schedule | ReferenceSource | Callable[[float], ArrayLike],
    x0: ArrayLike,
    *,
    duration: float | None = None,
    seed: int | None = None,
    progress: bool = False,
    blas_threads: int | None = 1,
) -> Trajectory:
    """Run the closed loop: measure, ``controller.step``, ``plant.advance``; repeat.

    The three lines of every step::

        sol = controller.step(plant.measure(), y_ref, u_ref)
        plant.advance(sol.u)
        # record plant.true_state()

    A non-finite reading is replaced by that sensor's last finite one before the controller
    sees it (see the module docstring); no NaN is passed to ``controller.step`` unless the
    controller declares ``handles_missing_measurements = True``.

    Parameters
    ----------
    plant
        A stateful :class:`convexmpc.model.Plant` (the fine-scale tank, an FMU), or a
        :class:`convexmpc.model.Model`, which is wrapped in :class:`convexmpc.model.ModelPlant`.
        It need not be the controller's model.
    controller
        Anything with ``step(x, y_ref, u_ref) -> Solution`` and ``reset()`` (see
        :class:`Controller`).
    references
        References over time: a :class:`~convexmpc.sim.schedule.Schedule` (piecewise
        constant, no preview), a :class:`~convexmpc.sim.references.ReferenceTrajectory` (or any
        :class:`~convexmpc.sim.references.ReferenceSource`: previews, input references, measured
        disturbances), or a function ``t -> y_ref`` (previewed over the controller's horizon;
        the controller computes its steady target).
    x0
        Initial state of the plant, shape ``(nx,)``.
    duration
        Simulated time in seconds; default: the references' duration.
    seed
        Seed of the plant's measurement noise (passed to ``plant.reset``).
    progress
        Show a progress bar (tqdm).
    blas_threads
        BLAS threads during the loop (None: leave as is).  The matrices of an MPC step are
        tiny; OpenBLAS's thread pool only adds overhead, and with another busy process on
        the machine it can make a step 20x slower, so the default is one thread.

    Returns
    -------
    Trajectory

    Raises
    ------
    NotFiniteError
        If the plant's true state is NaN or infinite after :meth:`Plant.reset` or an
        :meth:`Plant.advance`; the message names the plant and the simulated time.
    """
    sim: Plant
    if isinstance(plant, Plant):
        sim = plant
    else:
        check_model(plant, "plant")
        sim = ModelPlant(plant)
    nx, nu, dt = int(sim.nx), int(sim.nu), float(sim.dt)
    source = _as_source(references)
    x = as_vector("x0", x0, nx)
    last = x.copy()  # last finite reading of each sensor (x0 before the first)
    t_end = source.duration if duration is None else float(duration)
    if t_end is None:
        raise ConfigurationError("duration: required for references without an end time (a function of time)")
    if not (np.isfinite(t_end) and t_end >= dt):
        raise ConfigurationError(f"duration: expected at least one sampling period ({dt} s), got {t_end}")
    steps = round(t_end / dt)
    horizon = int(getattr(controller, "horizon", 0) or 0)
    first = source.references(0.0, dt, horizon)
    if isinstance(source, Schedule) and (first.y.shape != (nx,) or first.u is None or first.u.shape != (nu,)):
        raise DimensionError(
            f"schedule: expected references of shapes ({nx},) and ({nu},), got {first.y.shape} and "
            f"{None if first.u is None else first.u.shape}"
        )
    ny = first.y.shape[-1]

    xs = np.empty((steps + 1, nx))
    ys = np.empty((steps + 1, nx))
    us = np.empty((steps, nu))
    xr = np.empty((steps, ny))
    ur = np.full((steps, nu), np.nan)
    times = np.empty(steps)
    iters = np.empty(steps, dtype=np.int64)
    status: list[SolveStatus] = []
    dropped = np.zeros((steps + 1, nx), dtype=bool)
    sim.reset(x, seed=seed)
    xs[0] = _checked_true_state(sim, 0.0)
    ys[0] = sim.measure()
    y_k = _hold_last(ys[0], last, dropped[0])
    pass_missing = bool(getattr(controller, "handles_missing_measurements", False))
    controller.reset()
    rng = range(steps)
    if progress:
        from tqdm import tqdm

        rng = tqdm(rng, desc=type(controller).__name__, unit="step", leave=False)
    limiter = threadpool_limits(limits=blas_threads, user_api="blas") if blas_threads is not None else nullcontext()
    with limiter:
        for k in rng:
            r = source.references(k * dt, dt, horizon)
            t0 = time.perf_counter()
            sol = controller.step(y_k, r.y, r.u) if r.d is None else controller.step(y_k, r.y, r.u, d=r.d)
            times[k] = time.perf_counter() - t0
            sim.advance(sol.u)
            xs[k + 1] = _checked_true_state(sim, (k + 1) * dt)
            ys[k + 1] = sim.measure()
            y_k = _hold_last(ys[k + 1], last, dropped[k + 1])
            if pass_missing and dropped[k + 1].any():
                y_k = np.where(dropped[k + 1], np.nan, y_k)
            us[k] = sol.u
            xr[k] = r.y if r.y.ndim == 1 else r.y[0]
            if r.u is not None:
                ur[k] = r.u if r.u.ndim == 1 else r.u[0]
            elif sol.u_target is not None:
                ur[k] = sol.u_target
            iters[k] = sol.iterations
            status.append(sol.status)
    return Trajectory(
        t=np.arange(steps + 1, dtype=np.float64) * dt,
        x=xs,
        y=ys,
        u=us,
        x_ref=xr,
        u_ref=ur,
        step_time=times,
        iterations=iters,
        status=tuple(status),
        dropped=dropped,
    )


class _Function:
    """``t -> y_ref`` as a reference source: previewed over the horizon, no input reference."""

    def __init__(self, fn: Callable[[float], ArrayLike]) -> None:
        self.fn = fn

    @property
    def duration(self) -> float | None:
        return None

    def references(self, t: float, dt: float, horizon: int) -> StepReferences:
        y = np.array([np.asarray(self.fn(t + k * dt), dtype=np.float64) for k in range(horizon + 1)])
        if y.ndim != 2 or not np.isfinite(y).all():
            raise NotFiniteError(f"references: the function must return a finite vector, got {y!r} near t = {t} s")
        return StepReferences(y if horizon else y[0])


def _as_source(references: object) -> ReferenceSource:
    if isinstance(references, ReferenceSource):
        return references
    if callable(references):
        return _Function(references)
    raise ConfigurationError(
        f"references: expected a Schedule, a ReferenceTrajectory or a function of time, got {type(references).__name__}"
    )


def plant_name(plant: object) -> str:
    """How errors name a plant: its ``name`` attribute when it has one (an FMU's file), else its class."""
    name = getattr(plant, "name", None)
    if isinstance(name, str) and name:
        return name
    if isinstance(plant, ModelPlant):
        return f"{type(plant.model).__name__} (a model as plant)"
    return type(plant).__name__


def _checked_true_state(sim: Plant, t: float) -> FloatArray:
    """``sim.true_state()``; :class:`NotFiniteError` naming the plant and ``t`` if it is not finite."""
    x = np.asarray(sim.true_state(), dtype=np.float64)
    if not np.isfinite(x).all():
        raise NotFiniteError(
            f"plant: {plant_name(sim)} produced a non-finite true state at t = {t:g} s "
            f"(x = {np.array2string(x, precision=4, separator=', ')}); the simulation stops there"
        )
    return x


def _hold_last(y: FloatArray, last: FloatArray, dropped: NDArray[np.bool_]) -> FloatArray:
    """``y`` with non-finite entries replaced by ``last`` (marked in ``dropped``); ``last`` updated in place."""
    bad = ~np.isfinite(y)
    if bad.any():
        dropped[:] = bad
        y = np.where(bad, last, y)
    last[:] = y
    return y
