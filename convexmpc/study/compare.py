"""The four-MPC comparison (paper Table 5): run controllers on a plant, collect the metrics."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

from convexmpc.errors import ConfigurationError, ConvexMPCError
from convexmpc.model.protocol import Model, Plant
from convexmpc.processes import process_pool
from convexmpc.sim.closed_loop import Trajectory, simulate
from convexmpc.sim.metrics import TimingStats, TrackingError, steady_state_error, step_time_stats
from convexmpc.sim.schedule import Schedule
from convexmpc.study.benchmark import PAPER_TABLE5, PAPER_X0, paper_schedule
from convexmpc.study.registry import (
    CONTROLLERS,
    DEFAULT_PLANT,
    NETWORK_CONTROLLERS,
    make_plant,
    network_note,
    prediction_model,
)

__all__ = ["ControllerResult", "format_table", "result_to_json", "run_comparison", "run_controller"]


@dataclass(frozen=True, eq=False)
class ControllerResult:
    """Closed-loop result of one controller."""

    name: str
    trajectory: Trajectory
    error: TrackingError
    timing: TimingStats
    note: str | None = None  # NN-MPC: which network it predicted with


def run_comparison(
    controllers: Sequence[str],
    plant_key: str = DEFAULT_PLANT,
    *,
    horizon: int = 5,
    noise: bool = False,
    seed: int | None = 0,
    progress: bool = False,
    schedule: Schedule | None = None,
    network: str | None = None,
    workers: int = 1,
) -> tuple[object, Schedule, list[ControllerResult]]:
    """Run each controller on the paper's schedule (or ``schedule``) and collect its metrics.

    The references come from the Torricelli static model (paper Table 3) whatever the
    plant; the controllers' prediction models are the Torricelli model (LMPC, LTV-MPC,
    NLMPC) and a network (NN-MPC: the one identified on ``plant_key`` when one ships, else
    the rig's, or the stem ``network``; see :func:`~convexmpc.study.registry.prediction_model`);
    the simulated plant is ``plant_key``.

    With ``workers`` > 1 the closed loops run side by side in that many local processes
    that die with this one (:func:`convexmpc.processes.process_pool`), each on its own
    copy of the plant: the trajectories and errors are those of the serial run, bit for
    bit, but the step times are measured while the other loops share the machine, so they
    are not comparable with a serial run's.  The processes are started with ``spawn``:
    a script that calls this with ``workers`` > 1 needs the ``if __name__ == "__main__":``
    guard.  ``progress`` then prints a line per finished controller instead of a bar.

    Raises
    ------
    ConfigurationError
        For an unknown or no controller, or ``workers`` not an integer >= 1.
    ConvexMPCError
        If a worker process dies before its loop finishes (killed, out of memory).
    """
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        raise ConfigurationError(f"controllers: unknown {unknown}; expected some of {sorted(CONTROLLERS)}")
    if not controllers:
        raise ConfigurationError("controllers: expected at least one controller")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigurationError(f"workers: expected an integer >= 1, got {workers!r}")
    plant = make_plant(plant_key, noise=noise)
    if schedule is None:
        schedule = paper_schedule(prediction_model())
    note = network_note(controllers, plant_key, network=network)
    tasks = [
        _Task(key, plant_key, noise, schedule, horizon, seed, network, note if key in NETWORK_CONTROLLERS else None)
        for key in controllers
    ]
    if workers == 1 or len(tasks) == 1:
        results = [_run_task(t, plant, progress) for t in tasks]
    else:
        results = _run_parallel(tasks, min(workers, len(tasks)), progress)
    return plant, schedule, results


@dataclass(frozen=True)
class _Task:
    """One closed loop of :func:`run_comparison`, as a worker process receives it."""

    key: str
    plant_key: str
    noise: bool
    schedule: Schedule
    horizon: int
    seed: int | None
    network: str | None
    note: str | None


def _run_task(task: _Task, plant: Plant | None = None, progress: bool = False) -> ControllerResult:
    """Run ``task`` on ``plant`` (None: a new one from the task's plant key)."""
    if plant is None:
        plant = make_plant(task.plant_key, noise=task.noise)
    model = prediction_model(task.key, task.plant_key, network=task.network)
    return run_controller(
        task.key, plant, model, task.schedule, horizon=task.horizon, seed=task.seed, progress=progress, note=task.note
    )


def _run_parallel(tasks: Sequence[_Task], workers: int, progress: bool) -> list[ControllerResult]:
    """The tasks' results in their order, computed by ``workers`` local processes."""
    with process_pool(workers) as pool:
        # the costliest loops first, so that the last one to start is a short one (the order of the results is kept)
        order = sorted(range(len(tasks)), key=lambda i: _expected_cost(tasks[i].key), reverse=True)
        futures = {pool.submit(_run_task, tasks[i]): i for i in order}
        results: list[ControllerResult | None] = [None] * len(tasks)
        try:
            for done, future in enumerate(as_completed(futures), start=1):
                i = futures[future]
                results[i] = future.result()
                if progress:
                    print(f"{tasks[i].key}: done ({done}/{len(tasks)})", file=sys.stderr, flush=True)
        except BrokenProcessPool as exc:
            raise ConvexMPCError(
                "workers: a worker process died before its controller finished (out of memory, or killed); "
                "run again with workers=1 to see where"
            ) from exc
        finally:
            for future in futures:  # an error in one loop: the loops not yet started are not started
                future.cancel()
    return [r for r in results if r is not None]


def _expected_cost(key: str) -> int:
    """Rank of a controller's closed-loop time: a network's SQP, the model's SQP, LTV-MPC, LMPC (measured on the tank)."""
    if key in NETWORK_CONTROLLERS:
        return 3
    return 2 if key.startswith("nlmpc") else (1 if key.startswith("ltv") else 0)


def run_controller(
    key: str,
    plant: Plant,
    model: Model,
    schedule: Schedule,
    *,
    horizon: int = 5,
    seed: int | None = 0,
    progress: bool = False,
    note: str | None = None,
) -> ControllerResult:
    """One closed loop of controller ``key`` predicting with ``model`` on ``plant`` from the paper's x0.

    Parameters
    ----------
    key
        Registry key (:data:`~convexmpc.study.registry.CONTROLLERS`).
    plant, model
        The simulated plant and the controller's prediction model
        (:func:`~convexmpc.study.registry.prediction_model`).
    schedule
        The references.
    horizon, seed, progress
        As :func:`run_comparison`.
    note
        Kept in the result (which network NN-MPC used).

    Raises
    ------
    ConfigurationError
        For an unknown ``key``.
    """
    if key not in CONTROLLERS:
        raise ConfigurationError(f"key: unknown controller {key!r}; expected one of {sorted(CONTROLLERS)}")
    name, factory = CONTROLLERS[key]
    traj = simulate(plant, factory(model, horizon), schedule, PAPER_X0, seed=seed, progress=progress)
    return ControllerResult(name, traj, steady_state_error(traj, schedule), step_time_stats(traj), note)


def format_table(results: Sequence[ControllerResult]) -> str:
    """Plain-text table: our sse_mm and step times beside the paper's Table 5 (errors in mm, 3 decimals).

    ``fallbacks`` counts the steps whose QP failed, ``unconverged`` those on which an SQP
    stopped unconverged (``MAX_ITER``, ``MAX_TIME``).
    """
    width = max([10, *(len(r.name) for r in results)])
    head = (
        f"{'controller':<{width}} {'sse_mm':>8} {'h1':>8} {'h2':>8} {'h3':>8} {'h4':>8} "
        f"{'mean ms':>8} {'median ms':>9} {'p95 ms':>7} {'fallbacks':>9} {'unconverged':>11} {'paper sse_mm':>12} {'paper s':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        paper = PAPER_TABLE5.get(r.name)
        tanks = " ".join(f"{v:8.3f}" for v in r.error.per_tank_mm)
        lines.append(
            f"{r.name:<{width}} {r.error.sse_mm:8.3f} {tanks} {r.timing.mean_ms:8.3f} {r.timing.median_ms:9.3f} "
            f"{r.timing.p95_ms:7.3f} {r.trajectory.fallbacks:9d} {r.trajectory.unconverged:11d} "
            f"{(f'{paper.sse_mm:.3f}' if paper else '-'):>12} {(f'{paper.step_s:.3f}' if paper else '-'):>8}"
        )
    return "\n".join(lines)


def result_to_json(r: ControllerResult) -> dict[str, object]:
    """The DESIGN.md keys (``sse_mm``, ``step_ms_mean``, ``step_ms_median``) and more."""
    paper = PAPER_TABLE5.get(r.name)
    return {
        "sse_mm": r.error.sse_mm,
        "sse_mm_per_tank": r.error.per_tank_mm.tolist(),
        "sse_mm_per_segment": r.error.per_segment_mm.tolist(),
        "step_ms_mean": r.timing.mean_ms,
        "step_ms_median": r.timing.median_ms,
        "step_ms_p95": r.timing.p95_ms,
        "step_ms_max": r.timing.max_ms,
        "steps": r.timing.count,
        "fallbacks": r.trajectory.fallbacks,
        "unconverged": r.trajectory.unconverged,
        "paper_sse_mm": paper.sse_mm if paper else None,
        "paper_step_s": paper.step_s if paper else None,
        **({"network": r.note} if r.note else {}),
    }
