"""Shared fixtures of the timing suites: a realistic sequence of closed-loop states.

Every controller benchmark steps through the states, references of a recorded
closed-loop run on the paper schedule (one recorded sample per call, cyclically), so the
timed steps include transients and set-point changes, not one easy repeated state.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from convexmpc import LMPC
from convexmpc.schedule import Schedule
from convexmpc.simulation import simulate
from plants import QuadrupleTank


@dataclass(frozen=True)
class Recorded:
    x: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray

    def cycle(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        return itertools.cycle(zip(self.x[:-1], self.x_ref, self.u_ref, strict=True))


@pytest.fixture(scope="session", autouse=True)
def _one_blas_thread() -> Iterator[None]:
    """Time the controllers with one BLAS thread, as simulate() runs them (tiny matrices)."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="session")
def plant() -> QuadrupleTank:
    return QuadrupleTank()


@pytest.fixture(scope="session")
def recorded(plant: QuadrupleTank) -> Recorded:
    """States of an LMPC closed loop over the paper's 12,000 s schedule (2,400 steps)."""
    traj = simulate(plant, LMPC(plant), Schedule.paper(plant))
    return Recorded(traj.x, traj.x_ref, traj.u_ref)


def run_cyclic(benchmark, step, recorded: Recorded, rounds: int = 2400) -> None:  # type: ignore[no-untyped-def]
    """Benchmark ``step(x, x_ref, u_ref)`` once per recorded sample, ``rounds`` samples."""
    it = recorded.cycle()

    def one() -> None:
        step(*next(it))

    benchmark.pedantic(one, rounds=rounds, iterations=1, warmup_rounds=20)
