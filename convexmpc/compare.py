"""The four-MPC comparison (paper Table 5): run controllers on a plant, collect the metrics."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

from convexmpc.errors import ConfigurationError
from convexmpc.lmpc import LMPC
from convexmpc.ltvmpc import LTVMPC
from convexmpc.metrics import TimingStats, TrackingError, steady_state_error, step_time_stats
from convexmpc.nnmpc import NNMPC
from convexmpc.schedule import Schedule
from convexmpc.simulation import Controller, Trajectory, simulate
from convexmpc.sqp_controller import NLMPC

__all__ = [
    "CONTROLLERS",
    "DEFAULT_CONTROLLERS",
    "PAPER_TABLE5",
    "PLANTS",
    "ControllerResult",
    "format_table",
    "make_plant",
    "result_to_json",
    "run_comparison",
]


@dataclass(frozen=True)
class PaperRow:
    """One column of the paper's Table 5."""

    sse_mm: float
    step_s: float


#: The paper's Table 5 (Julia/JuMP/Ipopt on a Modelica plant), for comparison only.
PAPER_TABLE5: Mapping[str, PaperRow] = MappingProxyType(
    {
        "LMPC": PaperRow(22.189, 1.169),
        "LTV-MPC": PaperRow(17.911, 1.175),
        "NLMPC": PaperRow(2.720, 3.018),
        "NN-MPC": PaperRow(0.836, 2.482),
    }
)


def _lmpc(model: object, horizon: int) -> Controller:
    return LMPC(model, horizon=horizon)


def _ltvmpc(model: object, horizon: int) -> Controller:
    return LTVMPC(model, horizon=horizon)


def _nlmpc(model: object, horizon: int) -> Controller:
    return NLMPC(model, horizon=horizon)


def _nnmpc(model: object, horizon: int) -> Controller:
    from nn.identify import load_shipped_model

    return NNMPC(load_shipped_model(), horizon=horizon)


def _offset_free(factory: Callable[[object, int], Controller], target: str = "setpoints") -> Callable[[object, int], Controller]:
    def make(model: object, horizon: int) -> Controller:
        from convexmpc.offset_free import OffsetFreeMPC

        return OffsetFreeMPC(factory(model, horizon), target=target)

    return make


#: Controllers the comparison knows: command-line key -> (display name, factory(Torricelli model, horizon)).
#: LMPC, LTV-MPC and NLMPC predict with the Torricelli model; NN-MPC with the shipped network.
CONTROLLERS: Mapping[str, tuple[str, Callable[[object, int], Controller]]] = MappingProxyType(
    {
        "lmpc": ("LMPC", _lmpc),
        "ltv": ("LTV-MPC", _ltvmpc),
        "nlmpc": ("NLMPC", _nlmpc),
        "nnmpc": ("NN-MPC", _nnmpc),
        "lmpc+of": ("LMPC+OF", _offset_free(_lmpc)),
        "ltv+of": ("LTV-MPC+OF", _offset_free(_ltvmpc)),
        "nlmpc+of": ("NLMPC+OF", _offset_free(_nlmpc)),
        "nnmpc+of": ("NN-MPC+OF", _offset_free(_nnmpc)),
        # offset-free with the steady state closest to all four references (two pumps, four levels)
        "lmpc+of4": ("LMPC+OF4", _offset_free(_lmpc, "references")),
        "ltv+of4": ("LTV-MPC+OF4", _offset_free(_ltvmpc, "references")),
        "nlmpc+of4": ("NLMPC+OF4", _offset_free(_nlmpc, "references")),
        "nnmpc+of4": ("NN-MPC+OF4", _offset_free(_nnmpc, "references")),
        # ... closest in the mean absolute error (the paper's metric), not in least squares
        "lmpc+ofl1": ("LMPC+OF-L1", _offset_free(_lmpc, "references-l1")),
        "ltv+ofl1": ("LTV-MPC+OF-L1", _offset_free(_ltvmpc, "references-l1")),
        "nlmpc+ofl1": ("NLMPC+OF-L1", _offset_free(_nlmpc, "references-l1")),
        "nnmpc+ofl1": ("NN-MPC+OF-L1", _offset_free(_nnmpc, "references-l1")),
    }
)

#: What ``convexmpc compare`` runs without ``--controllers``: the paper's four.
DEFAULT_CONTROLLERS: tuple[str, ...] = ("lmpc", "ltv", "nlmpc", "nnmpc")


def _torricelli(noise: bool) -> object:
    from plants import QuadrupleTank

    return QuadrupleTank()


def _fine(noise: bool) -> object:
    from plants.fine_params import FineEffects
    from plants.fine_tank import FinePlant

    return FinePlant(effects=FineEffects.all_on() if noise else FineEffects.noise_free())


#: Plants the comparison knows: key -> factory(noise); ``fmu:PATH`` is handled by :func:`make_plant`.
PLANTS: Mapping[str, Callable[[bool], object]] = MappingProxyType({"fine": _fine, "torricelli": _torricelli})


def make_plant(key: str, *, noise: bool = False) -> object:
    """The simulated plant: ``"fine"`` (default), ``"torricelli"``, or ``"fmu:PATH"`` (an FMU of the fine plant).

    ``noise`` switches the fine plant's level-sensor noise and quantisation on (off by
    default, like the paper's simulated plant); the Torricelli plant is exact.
    """
    if key.startswith("fmu:"):
        from plants.fmu.plant import FMUPlant

        return FMUPlant(key[4:], parameters={"plant": "fine", "noise": noise})
    if key not in PLANTS:
        raise ConfigurationError(f"plant: unknown {key!r}; expected one of {sorted(PLANTS)} or fmu:PATH")
    return PLANTS[key](noise)


@dataclass(frozen=True, eq=False)
class ControllerResult:
    """Closed-loop result of one controller."""

    name: str
    trajectory: Trajectory
    error: TrackingError
    timing: TimingStats


def run_comparison(
    controllers: Sequence[str],
    plant_key: str = "fine",
    *,
    horizon: int = 5,
    noise: bool = False,
    seed: int | None = 0,
    progress: bool = False,
) -> tuple[object, Schedule, list[ControllerResult]]:
    """Run each controller on the paper's schedule and collect its metrics.

    The references come from the Torricelli static model (paper Table 3) whatever the
    plant; the controllers' prediction models are the Torricelli model (LMPC, LTV-MPC,
    NLMPC) and the shipped network (NN-MPC); the simulated plant is ``plant_key``.
    """
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        raise ConfigurationError(f"controllers: unknown {unknown}; expected some of {sorted(CONTROLLERS)}")
    if not controllers:
        raise ConfigurationError("controllers: expected at least one controller")
    plant = make_plant(plant_key, noise=noise)
    model = _torricelli(False)
    schedule = Schedule.paper(model)
    results = []
    for key in controllers:
        name, factory = CONTROLLERS[key]
        ctrl = factory(model, horizon)
        traj = simulate(plant, ctrl, schedule, seed=seed, progress=progress)
        results.append(ControllerResult(name, traj, steady_state_error(traj, schedule), step_time_stats(traj)))
    return plant, schedule, results


def format_table(results: Sequence[ControllerResult]) -> str:
    """Plain-text table: our sse_mm and step times beside the paper's Table 5 (errors in mm, 3 decimals)."""
    width = max([10, *(len(r.name) for r in results)])
    head = (
        f"{'controller':<{width}} {'sse_mm':>8} {'h1':>8} {'h2':>8} {'h3':>8} {'h4':>8} "
        f"{'mean ms':>8} {'median ms':>9} {'p95 ms':>7} {'fallbacks':>9} {'paper sse_mm':>12} {'paper s':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        paper = PAPER_TABLE5.get(r.name)
        tanks = " ".join(f"{v:8.3f}" for v in r.error.per_tank_mm)
        lines.append(
            f"{r.name:<{width}} {r.error.sse_mm:8.3f} {tanks} {r.timing.mean_ms:8.3f} {r.timing.median_ms:9.3f} "
            f"{r.timing.p95_ms:7.3f} {r.trajectory.fallbacks:9d} "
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
        "paper_sse_mm": paper.sse_mm if paper else None,
        "paper_step_s": paper.step_s if paper else None,
    }
