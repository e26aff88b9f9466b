"""Shared fixtures of the timing suites: a realistic sequence of closed-loop states.

Every controller benchmark steps through the states, references of a recorded
closed-loop run on the paper schedule (one recorded sample per call, cyclically), so the
timed steps include transients and set-point changes, not one easy repeated state.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from convexmpc import LMPC
from convexmpc.sim.closed_loop import simulate
from convexmpc.study.benchmark import PAPER_X0, paper_schedule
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
    traj = simulate(plant, LMPC(plant), paper_schedule(plant), PAPER_X0)
    return Recorded(traj.x, traj.x_ref, traj.u_ref)


def run_cyclic(benchmark, step, recorded: Recorded, rounds: int = 2400) -> None:  # type: ignore[no-untyped-def]
    """Benchmark ``step(x, x_ref, u_ref)`` once per recorded sample, ``rounds`` samples."""
    it = recorded.cycle()

    def one() -> None:
        step(*next(it))

    benchmark.pedantic(one, rounds=rounds, iterations=1, warmup_rounds=20)


def run_paired(  # type: ignore[no-untyped-def]
    benchmark, step, peer, recorded: Recorded, rounds: int, warmup_rounds: int = 20, peer_recorded: Recorded | None = None
) -> None:
    """Benchmark ``step`` on each recorded sample and time ``peer`` on the same sample just before it.

    ``peer`` runs in pytest-benchmark's untimed ``setup`` of every round, timed by
    ``time.perf_counter`` (pytest-benchmark's own timer), so the two alternate step by step
    and a change of machine speed during the run affects both alike.  With ``peer_recorded``
    the peer steps through those samples instead, one per round (a reference loop whose work
    is the same beside every benchmark).  The peer's median, 95th percentile and mean go to
    ``extra_info`` (``peer_median_s``, ``peer_p95_s``, ``peer_mean_s``), where
    ``summarize.py`` reads them.
    """
    it = recorded.cycle()
    peer_it = None if peer_recorded is None else peer_recorded.cycle()
    times: list[float] = []

    def setup() -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], dict[str, object]]:
        sample = next(it)
        peer_sample = sample if peer_it is None else next(peer_it)
        t0 = time.perf_counter()
        peer(*peer_sample)
        times.append(time.perf_counter() - t0)
        return sample, {}

    benchmark.pedantic(step, setup=setup, rounds=rounds, iterations=1, warmup_rounds=warmup_rounds)
    t = np.asarray(times[warmup_rounds:])
    if t.size == 0:  # --benchmark-disable: one call, nothing timed
        return
    benchmark.extra_info.update(
        peer_median_s=float(np.median(t)),
        peer_p95_s=float(np.percentile(t, 95)),
        peer_mean_s=float(t.mean()),
        peer_rounds=int(t.size),
    )
