"""The LMPC QP through qpsolvers' backends (each call sets the solver up from scratch).

Same QP as the LMPC fast path (the controller's own layout, measured state written into
the equality rows), solved with each backend qpsolvers finds installed; the fast path
(``test_lmpc_step_osqp`` in test_bench_lmpc.py) keeps OSQP set up and warm-started.
"""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp
from conftest import Recorded, run_cyclic

from convexmpc import LMPC
from plants import QuadrupleTank

# qpsolvers calls osqp's solve() without raise_error, which osqp 1.x warns about
pytestmark = pytest.mark.filterwarnings("ignore:The default value of raise_error:PendingDeprecationWarning")

BACKENDS = [s for s in ("osqp", "daqp", "proxqp", "clarabel") if s in qpsolvers.available_solvers]


def _qp(ctrl: LMPC) -> tuple[sp.csc_matrix, sp.csc_matrix, int]:
    lay = ctrl.qp.layout
    data = ctrl.qp.data()
    P = (data.P + sp.triu(data.P, 1).T).tocsc()
    A = data.A
    neq = lay.nx * (lay.horizon + 1)
    return P, A.tocsr()[:neq].tocsc(), neq


@pytest.mark.parametrize("solver", BACKENDS)
@pytest.mark.benchmark(group="lmpc-qp-backends")
def test_lmpc_qp_qpsolvers(benchmark, solver: str, plant: QuadrupleTank, recorded: Recorded) -> None:
    ctrl = LMPC(plant, soft=None)  # box form (lb, ub on z): hard state bounds; compare with test_lmpc_step_osqp_hard
    P, Aeq, neq = _qp(ctrl)
    dense = solver in ("daqp",)
    Pm = P.toarray() if dense else P
    Am = Aeq.toarray() if dense else Aeq
    nx = plant.nx

    def step(x, x_ref, u_ref):  # type: ignore[no-untyped-def]
        ctrl._read_inputs(x, x_ref, u_ref)  # references -> q (the controller's own bookkeeping)
        ctrl.qp.set_state(x)
        ctrl.qp.flush()
        data = ctrl.qp.data()
        b = data.l[:neq]
        lb, ub = data.l[neq:], data.u[neq:]
        z = qpsolvers.solve_qp(Pm, data.q, A=Am, b=b, lb=lb, ub=ub, solver=solver)
        if z is None or not np.isfinite(z[nx]):
            raise RuntimeError(f"{solver} failed")
        return z

    run_cyclic(benchmark, step, recorded, rounds=600)
