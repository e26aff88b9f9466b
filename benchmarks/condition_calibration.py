"""Where DAQP's condensed plans stop being trustworthy: the data behind ``MAX_CONDITION``.

Two families of unstable linear systems, LMPC with the default weights and soft bounds
(inputs in [-1, 1], states in [-10, 10]), stepped 4 times in closed loop from the same start
with ``backend="daqp"`` (condensed) and ``backend="osqp"`` (sparse, polished; its plans are
the reference).  Printed per system, sorted by the condensed Hessian's condition estimate
(``ctrl.qp.condition``): the largest difference of the first inputs and the status DAQP's
plans are reported with.

``jordan``
    ``A = [[rho, 1], [0, rho]]``, ``B = (0, 1)``, rho in {1.05, 1.1}, N from 20 to 100.
``random``
    40 random systems with nx = 4, nu = 2 (seed 0): ``A`` a Gaussian matrix scaled to a spectral
    radius in {1.02, 1.05, 1.1, 1.2, 1.3}, ``B`` Gaussian, N in {20, 40, 60, 80, 100}.

Usage::

    python benchmarks/condition_calibration.py            # both families, about a minute
"""

from __future__ import annotations

import warnings

import numpy as np
from scaling_study import LinearSystem

from convexmpc import LMPC, ConditioningWarning


def _compare(model: LinearSystem, N: int, x0: np.ndarray, steps: int = 4) -> tuple[float, float, str]:
    """(condition estimate, largest first-input difference, DAQP's last reported status)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        daqp = LMPC(model, N, backend="daqp", x_lin=np.zeros(model.nx))
    osqp = LMPC(model, N, backend="osqp", x_lin=np.zeros(model.nx))
    x, worst, status = x0.copy(), 0.0, ""
    zx, zu = np.zeros(model.nx), np.zeros(model.nu)
    for _ in range(steps):
        a, b = daqp.step(x, zx, zu), osqp.step(x, zx, zu)
        worst = max(worst, float(np.abs(a.u - b.u).max()))
        status = a.status.value
        x = model.step(x, b.u)
    return daqp.qp.condition, worst, status


def main() -> int:
    rows = []
    for rho in (1.05, 1.1):
        for N in (20, 40, 50, 60, 80, 100):
            model = LinearSystem(np.array([[rho, 1.0], [0.0, rho]]), np.array([[0.0], [1.0]]))
            rows.append(("jordan", rho, N, *_compare(model, N, np.array([3.0, -0.5]))))
    rng = np.random.default_rng(0)
    for _ in range(40):
        M = rng.standard_normal((4, 4))
        rho = float(rng.choice([1.02, 1.05, 1.1, 1.2, 1.3]))
        A = M / np.abs(np.linalg.eigvals(M)).max() * rho
        B = rng.standard_normal((4, 2))
        N = int(rng.choice([20, 40, 60, 80, 100]))
        rows.append(("random", rho, N, *_compare(LinearSystem(A, B), N, rng.uniform(-1.0, 1.0, 4))))
    rows.sort(key=lambda r: r[3])
    for family, rho, N, cond, err, status in rows:
        print(f"{family:6s} rho {rho:.2f} N {N:3d}  condition {cond:9.2e}  max |du0| {err:8.1e}  daqp {status}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
