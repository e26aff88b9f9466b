"""The paper's benchmark: its set-point schedule (Table 3), initial levels and Table 5.

The references of a quadruple-tank set-point ``(h1, h2)`` come from the Torricelli static
model (``model.steady_state(h1, h2)``: all four levels and both pump flows), as in the paper.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.sim.schedule import Schedule, Segment

__all__ = [
    "PAPER_LEVELS",
    "PAPER_TABLE5",
    "PAPER_X0",
    "SCHEDULES",
    "TABLE3_SETPOINTS",
    "WIDE_LEVELS",
    "PaperRow",
    "SteadyStateModel",
    "paper_schedule",
    "schedule_from_levels",
    "wide_schedule",
]

FloatArray = NDArray[np.float64]

#: The paper's (h1, h2) set-points and their end times in seconds (Table 3).
PAPER_LEVELS: tuple[tuple[float, float, float], ...] = (
    (3000.0, 0.65, 0.65),
    (6000.0, 0.30, 0.30),
    (9000.0, 0.50, 0.75),
    (12000.0, 0.90, 0.75),
)

#: The (h1, h2) set-points of Table 3, in order.
TABLE3_SETPOINTS: tuple[tuple[float, float], ...] = tuple((h1, h2) for _, h1, h2 in PAPER_LEVELS)

#: Initial levels of the benchmark, metres.
PAPER_X0: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 0.6)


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


class SteadyStateModel(Protocol):
    """A quadruple-tank model with its static model: ``steady_state(h1, h2) -> (x_ref, u_ref)``."""

    def steady_state(self, h1: float, h2: float) -> tuple[FloatArray, FloatArray]:
        """All four levels and both pump flows at rest with ``h1, h2``."""
        ...


def schedule_from_levels(model: object, levels: Sequence[tuple[float, float, float]]) -> Schedule:
    """A schedule from ``(t_end, h1, h2)`` rows; the other references come from ``model.steady_state``.

    Raises
    ------
    ConfigurationError
        If ``model`` has no ``steady_state(h1, h2)``.
    """
    steady = getattr(model, "steady_state", None)
    if steady is None:
        raise ConfigurationError(f"model: expected a quadruple-tank model with steady_state(h1, h2), got {type(model).__name__}")
    segs = []
    t0 = 0.0
    for t_end, h1, h2 in levels:
        x_ref, u_ref = steady(h1, h2)
        segs.append(Segment(t0, float(t_end), x_ref, u_ref))
        t0 = float(t_end)
    return Schedule(tuple(segs))


def paper_schedule(model: object) -> Schedule:
    """The paper's benchmark schedule (Table 3): 12,000 s, four set-points, references from ``model``."""
    return schedule_from_levels(model, PAPER_LEVELS)


#: A wider schedule than Table 3 (set-points 0.22-1.20 m against 0.30-0.90 m), for the paper's
#: closing claim ("this advantage would be even more marked if the process were more highly
#: non-linear"): the same 3000 s segments, from the same start, with the lowest and highest
#: levels the Torricelli static model keeps inside the bounds (h4 = 1.226 m at (1.2, 1.2),
#: h3 = 1.254 m at (0.9, 0.6), h3 = 0.206 m at (0.25, 0.3)).
WIDE_LEVELS: tuple[tuple[float, float, float], ...] = (
    (3000.0, 0.65, 0.65),
    (6000.0, 0.22, 0.22),
    (9000.0, 1.20, 1.20),
    (12000.0, 0.40, 0.60),
    (15000.0, 0.90, 0.60),
    (18000.0, 0.25, 0.30),
)


def wide_schedule(model: object) -> Schedule:
    """The wide-range schedule (:data:`WIDE_LEVELS`): 18,000 s, six set-points, references from ``model``."""
    return schedule_from_levels(model, WIDE_LEVELS)


#: Schedules by command-line name: (description, builder from a steady-state model).
SCHEDULES: Mapping[str, tuple[str, Callable[[object], Schedule]]] = MappingProxyType(
    {
        "paper": ("paper Table 3", paper_schedule),
        "wide": ("wide range (set-points 0.22-1.20 m)", wide_schedule),
    }
)
