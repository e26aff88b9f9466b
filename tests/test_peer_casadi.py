"""Closed-loop equality of NLMPC and the CasADi + Ipopt peer (benchmarks/peers/casadi_nmpc.py)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("casadi")

_BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"
if str(_BENCHMARKS) not in sys.path:
    sys.path.insert(0, str(_BENCHMARKS))

from peers.casadi_nmpc import CasadiNMPC  # noqa: E402

from convexmpc import NLMPC, SolveStatus, simulate  # noqa: E402
from convexmpc.study.benchmark import PAPER_X0, paper_schedule  # noqa: E402
from plants import QuadrupleTank  # noqa: E402


def test_nlmpc_matches_casadi_ipopt_closed_loop() -> None:
    """Whole paper schedule (2,400 steps) on the Torricelli plant: same levels to 0.1 mm."""
    plant = QuadrupleTank()
    ours = simulate(plant, NLMPC(plant), paper_schedule(plant), PAPER_X0)
    t0 = time.perf_counter()
    peer = simulate(plant, CasadiNMPC(plant), paper_schedule(plant), PAPER_X0)
    t_peer = time.perf_counter() - t0
    assert ours.x.shape == peer.x.shape == (2401, 4)
    assert all(s is SolveStatus.SOLVED for s in peer.status), "Ipopt did not solve every step"
    dh = float(np.abs(ours.x - peer.x).max())
    du = float(np.abs(ours.u - peer.u).max())
    msg = f"max |dh| = {dh:.3e} m, max |du| = {du:.3e} m3/h over {len(ours.u)} steps (CasADi run {t_peer:.1f} s)"
    assert dh <= 1e-4, msg
    print(msg)
