"""Fault scenarios: the closed loop under pump, valve, leak and sensor faults (``convexmpc faults``).

Each named scenario of :data:`FAULT_SCENARIOS` puts faults (:mod:`plants.faults`) on the
simulated plant over the paper's 12,000 s schedule; :func:`run_faults` runs every
controller through every scenario and reports, per pair, the tracking error, the time the
true levels spent outside the state bounds, the fallbacks taken, the SQP steps that stopped
unconverged, the readings that were missing, and the checks that no input left its bounds
or was not finite.  With ``workers`` the runs go to local processes that die with this one
(:func:`convexmpc.processes.process_pool`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from convexmpc.errors import ConfigurationError
from convexmpc.io import atomic_write_text
from convexmpc.processes import process_pool
from convexmpc.sim.closed_loop import Trajectory, simulate
from convexmpc.sim.metrics import steady_state_error, step_time_stats
from convexmpc.sim.schedule import Schedule
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
from convexmpc.study.registry import CONTROLLERS, DEFAULT_CONTROLLERS, prediction_model
from plants.faults import Fault, FaultyPlant, Leak, NoiseBurst, PumpFault, SensorDropout, StuckValve
from plants.registry import PLANT_NAMES, make_plant

__all__ = [
    "BOUND_TOLERANCE",
    "FAULT_PLANTS",
    "FAULT_SCENARIOS",
    "MARKERS",
    "FaultResult",
    "FaultScenario",
    "check_markdown",
    "format_table",
    "make_fault_plant",
    "render_markdown",
    "results_to_json",
    "run_faults",
    "write_markdown",
]

#: A true level counts as outside its bounds when it is more than this beyond them, m.
BOUND_TOLERANCE = 1e-6

#: Plants the fault suite knows (valve and leak faults need a plant with ``set_faults``).
FAULT_PLANTS: tuple[str, ...] = PLANT_NAMES

#: The generated block of a markdown file lies between these lines (see :func:`write_markdown`).
MARKERS: tuple[str, str] = ("<!-- faults-table:start -->", "<!-- faults-table:end -->")


@dataclass(frozen=True)
class FaultScenario:
    """A named set of faults and why they are plausible on a laboratory quadruple tank."""

    name: str
    faults: tuple[Fault, ...]
    rationale: str

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        if not isinstance(self.name, str) or not re.fullmatch(r"[a-z][a-z0-9_]*", self.name):
            raise ConfigurationError(f"name: expected a lower-case identifier, got {self.name!r}")
        object.__setattr__(self, "faults", tuple(self.faults))

    def describe(self) -> str:
        """The faults in words ("no fault" when there is none)."""
        return "; ".join(f.describe() for f in self.faults) or "no fault"


#: The named scenarios of ``convexmpc faults`` (times on the paper's schedule: set-points
#: (0.65, 0.65) m to 3000 s, (0.30, 0.30) to 6000 s, (0.50, 0.75) to 9000 s, (0.90, 0.75) to 12,000 s).
FAULT_SCENARIOS: Mapping[str, FaultScenario] = MappingProxyType(
    {
        s.name: s
        for s in (
            FaultScenario("none", (), "The reference run: the plant as in `convexmpc compare`."),
            FaultScenario(
                "pump_degraded",
                (PumpFault(pump=1, gain=0.6, start=4000.0),),
                "A worn impeller, a partly clogged suction strainer or a drive limiting its speed: the pump gives "
                "less than commanded. At 60 % pump 1 can deliver 1.96 m³/h, less than the 2.20 m³/h the "
                "(0.50, 0.75) m set-point needs (Table 3), so that segment cannot be tracked.",
            ),
            FaultScenario(
                "pump_failure",
                (PumpFault(pump=2, gain=0.0, start=7000.0),),
                "A tripped motor protection or a failed drive: pump 2 stops for good. Tank 3 (fed only by "
                "pump 2) drains, so its lower bound cannot be held.",
            ),
            FaultScenario(
                "stuck_valve",
                (StuckValve(valve=1, gamma=0.25, start=5000.0),),
                "The three-way valve of pump 1 slips from its set split (0.306 with the valve error) to 0.25 "
                "and stays there: less of pump 1 goes to tank 1, more to tank 4. Chosen so that the later "
                "set-points keep a steady state inside the bounds (a controllable fault).",
            ),
            FaultScenario(
                "noise_burst",
                (NoiseBurst(sigma=0.005, start=8000.0, stop=9000.0),),
                "Electrical interference (a drive or welding set nearby) or a disturbed water surface: five times "
                "the transmitters' 1 mm noise for 1000 s, covering the steady-state window of the third segment.",
            ),
            FaultScenario(
                "sensor_dropout",
                (SensorDropout(sensors=(1,), start=3000.0, stop=3600.0),),
                "A loose cable or a transmitter restarting: the level of tank 1 is missing for 10 minutes from "
                "the set-point change at 3000 s. The loop holds the last reading (convexmpc.sim.closed_loop).",
            ),
            FaultScenario(
                "leak",
                (Leak(tank=4, area=2.0e-5, start=2000.0),),
                "A cracked fitting at the bottom of tank 4: a 5 mm hole (23 % of the tank's outlet area) "
                "draining to the sump. Tank 4 feeds tank 2, so pump 1 has to make up the loss.",
            ),
        )
    }
)


def make_fault_plant(key: str, faults: Sequence[Fault] = ()) -> FaultyPlant:
    """The simulated plant of the registry (:func:`plants.registry.make_plant`, noise-free) with ``faults``."""
    if key not in FAULT_PLANTS:
        raise ConfigurationError(f"plant: unknown {key!r} for the fault suite; expected one of {list(FAULT_PLANTS)}")
    return FaultyPlant(make_plant(key), faults)


@dataclass(frozen=True, eq=False)
class FaultResult:
    """Closed-loop result of one controller under one scenario.

    Attributes
    ----------
    scenario, controller : str
        Scenario key and the controller's display name.
    faults : tuple of Fault
        The scenario's faults.
    sse_mm : float
        The paper's steady-state error on the true levels, mm (see :mod:`convexmpc.sim.metrics`).
    mean_error_mm : float
        Mean ``|h - h_ref|`` over the whole run (every sample after the first, all tanks), mm:
        unlike ``sse_mm`` it sees the transients (a dropout during a set-point change).
    outside_s : float
        Seconds during which a true level was beyond the model's ``x_min``/``x_max`` by more
        than :data:`BOUND_TOLERANCE` (samples after the first, ``dt`` each).
    fallbacks : int
        Steps on which the controller fell back (``SolveStatus.FALLBACK``).
    unconverged : int
        Steps on which an SQP stopped unconverged (``MAX_ITER``, ``MAX_TIME``).
    dropouts : int
        Missing readings (sample, sensor) held at their last value by the loop.
    max_u_violation : float
        Largest excess of a commanded input over its bounds, m³/h (must be 0).
    nonfinite_inputs : int
        Commanded input entries that were NaN or infinite (must be 0).
    step_ms_median, step_ms_max : float
        Median and largest wall time of ``controller.step``, ms (a fault that leaves the QP
        without a feasible point shows in the largest).
    trajectory : Trajectory
        The run.
    """

    scenario: str
    controller: str
    faults: tuple[Fault, ...]
    sse_mm: float
    mean_error_mm: float
    outside_s: float
    fallbacks: int
    unconverged: int
    dropouts: int
    max_u_violation: float
    nonfinite_inputs: int
    step_ms_median: float
    step_ms_max: float
    trajectory: Trajectory


def _resolve(scenarios: Sequence[str | FaultScenario]) -> list[FaultScenario]:
    out = []
    for s in scenarios:
        if isinstance(s, FaultScenario):
            out.append(s)
        elif isinstance(s, str) and s in FAULT_SCENARIOS:
            out.append(FAULT_SCENARIOS[s])
        else:
            raise ConfigurationError(f"scenarios: unknown {s!r}; expected some of {list(FAULT_SCENARIOS)} or FaultScenario")
    if not out:
        raise ConfigurationError("scenarios: expected at least one scenario")
    return out


def _run_one(
    scenario: FaultScenario, key: str, plant_key: str, horizon: int, schedule: Schedule | None, seed: int | None, progress: bool
) -> FaultResult:
    """One closed loop (module-level so that a process pool can run it)."""
    model = prediction_model()
    sched = paper_schedule(model) if schedule is None else schedule
    name, factory = CONTROLLERS[key]
    ctrl = factory(prediction_model(key, plant_key), horizon)
    traj = simulate(make_fault_plant(plant_key, scenario.faults), ctrl, sched, PAPER_X0, seed=seed, progress=progress)
    lo, hi = model.x_min, model.x_max
    outside = ((traj.x[1:] < lo - BOUND_TOLERANCE) | (traj.x[1:] > hi + BOUND_TOLERANCE)).any(axis=1)
    u = traj.u
    finite = np.isfinite(u)
    excess = np.maximum(np.maximum(model.u_min - u, u - model.u_max), 0.0)
    timing = step_time_stats(traj)
    return FaultResult(
        scenario=scenario.name,
        controller=name,
        faults=scenario.faults,
        sse_mm=steady_state_error(traj, sched).sse_mm,
        mean_error_mm=float(np.abs(traj.x[1:] - traj.x_ref).mean()) * 1e3,
        outside_s=float(outside.sum()) * traj.dt,
        fallbacks=traj.fallbacks,
        unconverged=traj.unconverged,
        dropouts=traj.dropouts,
        max_u_violation=float(excess[finite].max(initial=0.0)),
        nonfinite_inputs=int((~finite).sum()),
        step_ms_median=timing.median_ms,
        step_ms_max=timing.max_ms,
        trajectory=traj,
    )


def run_faults(
    controllers: Sequence[str] = DEFAULT_CONTROLLERS,
    scenarios: Sequence[str | FaultScenario] = tuple(FAULT_SCENARIOS),
    plant_key: str = "fine",
    *,
    horizon: int = 5,
    schedule: Schedule | None = None,
    seed: int | None = 0,
    progress: bool = False,
    executor: Executor | None = None,
    workers: int = 1,
) -> list[FaultResult]:
    """Run every controller through every scenario; one :class:`FaultResult` per pair, scenario by scenario.

    Parameters
    ----------
    controllers
        Keys of :data:`convexmpc.study.registry.CONTROLLERS` (LMPC, LTV-MPC and NLMPC predict with the
        Torricelli model, NN-MPC with the shipped network).
    scenarios
        Keys of :data:`FAULT_SCENARIOS` or :class:`FaultScenario` objects.
    plant_key
        ``"fine"`` (the noise-free fine plant) or ``"torricelli"``; see :func:`make_fault_plant`.
    horizon
        Prediction horizon, samples.
    schedule
        References (default: the paper's Table 3 schedule); each segment must last at least 600 s.
    seed
        Seed of the plant's and the noise bursts' noise.
    progress
        Progress bar per run (serial runs only).
    executor
        Runs the pairs in parallel (a process pool, a Dask client's executor); None: as
        ``workers`` says.  Parallel runs share the cores, so their step times are not comparable.
    workers
        Without ``executor``: 1 runs the pairs one after another here; more start that many
        local processes that die with this one (:func:`convexmpc.processes.process_pool`).

    Raises
    ------
    ConfigurationError
        For an unknown controller, scenario or plant, or ``workers`` < 1.
    """
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown or not controllers:
        raise ConfigurationError(f"controllers: unknown {unknown or 'none given'}; expected some of {sorted(CONTROLLERS)}")
    if plant_key not in FAULT_PLANTS:
        raise ConfigurationError(f"plant: unknown {plant_key!r} for the fault suite; expected one of {list(FAULT_PLANTS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigurationError(f"workers: expected an integer >= 1, got {workers!r}")
    tasks: list[_Task] = [(s, c, plant_key, horizon, schedule, seed) for s in _resolve(scenarios) for c in controllers]
    if executor is None and workers == 1:
        return [_run_one(*t, progress) for t in tasks]
    if executor is not None:
        return _run_on(executor, tasks)
    with process_pool(min(workers, len(tasks))) as pool:
        return _run_on(pool, tasks)


_Task = tuple[FaultScenario, str, str, int, Schedule | None, int | None]


def _run_on(executor: Executor, tasks: Sequence[_Task]) -> list[FaultResult]:
    futures = [executor.submit(_run_one, *t, False) for t in tasks]
    try:
        return [f.result() for f in futures]
    finally:
        for f in futures:  # an error in one run: the others that have not started are not started
            f.cancel()


_COLUMNS = (
    "scenario",
    "controller",
    "sse_mm",
    "mean err mm",
    "outside bounds s",
    "fallbacks",
    "unconverged",
    "dropouts",
    "max u violation",
    "non-finite u",
    "median step ms",
    "max step ms",
)


def format_table(results: Sequence[FaultResult]) -> str:
    """A markdown table (readable as plain text) with one row per (scenario, controller)."""
    rows = [
        (
            r.scenario,
            r.controller,
            f"{r.sse_mm:.2f}",
            f"{r.mean_error_mm:.2f}",
            f"{r.outside_s:.0f}",
            str(r.fallbacks),
            str(r.unconverged),
            str(r.dropouts),
            f"{r.max_u_violation:.3g}",
            str(r.nonfinite_inputs),
            f"{r.step_ms_median:.3f}",
            f"{r.step_ms_max:.1f}",
        )
        for r in results
    ]
    widths = [max(len(c), *(len(row[i]) for row in rows)) if rows else len(c) for i, c in enumerate(_COLUMNS)]

    def line(cells: Sequence[str]) -> str:
        cols = (c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True)))
        return "| " + " | ".join(cols) + " |"

    sep = "|" + "|".join(("-" * (w + 2)) if i < 2 else ("-" * (w + 1) + ":") for i, w in enumerate(widths)) + "|"
    return "\n".join([line(_COLUMNS), sep, *(line(r) for r in rows)])


def results_to_json(results: Sequence[FaultResult]) -> list[dict[str, object]]:
    """The rows as JSON-ready dictionaries (no trajectories)."""
    return [
        {
            "scenario": r.scenario,
            "controller": r.controller,
            "faults": "; ".join(f.describe() for f in r.faults) or "no fault",
            "sse_mm": r.sse_mm,
            "mean_error_mm": r.mean_error_mm,
            "outside_bounds_s": r.outside_s,
            "fallbacks": r.fallbacks,
            "unconverged": r.unconverged,
            "dropouts": r.dropouts,
            "max_u_violation": r.max_u_violation,
            "nonfinite_inputs": r.nonfinite_inputs,
            "step_ms_median": r.step_ms_median,
            "step_ms_max": r.step_ms_max,
        }
        for r in results
    ]


def render_markdown(results: Sequence[FaultResult], *, command: str, plant_key: str, horizon: int) -> str:
    """The generated block: the command, the scenarios run (faults in words, why plausible) and the results table."""
    items = []
    for name, faults in dict((r.scenario, r.faults) for r in results).items():
        text = "; ".join(f.describe() for f in faults) or "no fault"
        known = FAULT_SCENARIOS.get(name)
        why = f" {known.rationale}" if known is not None and known.faults == faults else ""
        items.append(f"- **{name}**: {text}.{why}")
    lines = [
        MARKERS[0],
        f"Generated by `{command}` (plant: {plant_key}, N = {horizon}); do not edit between the markers.",
        "",
        *items,
        "",
        format_table(results),
        MARKERS[1],
    ]
    return "\n".join(lines) + "\n"


def check_markdown(path: str | Path, *, overwrite: bool = False, option: str = "path") -> None:
    """Refuse, before any run, a markdown target :func:`write_markdown` would not write.

    Raises
    ------
    ConfigurationError
        If ``path`` exists and ``overwrite`` is false, cannot be read as UTF-8 text, or holds
        the :data:`MARKERS` unpaired (one without the other, the end before the start, or
        either twice): the generated block's place is ambiguous, and replacing the whole file
        would lose its hand-written text.  The message names ``option`` and the file.
    """
    target = Path(path)
    if not target.exists():
        return
    if not overwrite:
        raise ConfigurationError(f"{option}: {target} exists; pass overwrite=True (--force on the command line) to replace it")
    _markers(target, option)


def _markers(target: Path, option: str) -> tuple[str, int, int] | None:
    """The text of ``target`` and the positions of its two markers; None if it holds neither."""
    try:
        old = target.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"{option}: {target} cannot be read as UTF-8 text ({exc})") from exc
    counts = [old.count(m) for m in MARKERS]
    if counts == [0, 0]:
        return None
    start, end = old.find(MARKERS[0]), old.find(MARKERS[1])
    if counts != [1, 1] or not start < end:
        raise ConfigurationError(
            f"{option}: {target} holds {counts[0]} '{MARKERS[0]}' and {counts[1]} '{MARKERS[1]}'"
            f"{' (the end first)' if counts == [1, 1] else ''}; expected one of each, start first, around the "
            "generated table: fix the markers (or remove them to have the whole file replaced); the file is unchanged"
        )
    return old, start, end


def write_markdown(path: str | Path, block: str, *, overwrite: bool = False) -> Path:
    """Write the generated ``block`` to ``path``, atomically.

    A new file is the block alone.  An existing file is replaced only with ``overwrite``;
    when it holds the two :data:`MARKERS`, only the text from the first to the second is
    replaced, so hand-written text around the table survives a refresh.  A file holding
    them unpaired is refused and left as it is (see :func:`check_markdown`).
    """
    target = Path(path)
    check_markdown(target, overwrite=overwrite)
    if target.exists():
        found = _markers(target, "path")
        if found is not None:
            old, start, end = found
            tail = old[end + len(MARKERS[1]) :]
            block = old[:start] + block.rstrip("\n") + (tail if tail.startswith("\n") else "\n" + tail)
    return atomic_write_text(target, block, overwrite=True)
