"""Prediction accuracy on held-out data: one-step MSE and open-loop multi-step errors.

The data set's rows are ``(run, time)`` pairs stored time-major (row ``t * runs + b``),
so each run's sequence can be re-assembled and a model rolled out open loop from a
measured state over the MPC horizon.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError

__all__ = ["PredictionErrors", "prediction_errors"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PredictionErrors:
    """Open-loop prediction errors of a model against measured levels (m²).

    Attributes
    ----------
    mse_by_step : tuple of float
        Mean squared error ``|x_hat_{t+k} - y_{t+k}|²`` (per level) after ``k = 1..horizon`` steps.
    starts : int
        Number of starting points averaged over.
    """

    mse_by_step: tuple[float, ...]
    starts: int

    @property
    def one_step(self) -> float:
        """One-step MSE, m²."""
        return self.mse_by_step[0]

    @property
    def horizon_mse(self) -> float:
        """MSE after the last step of the horizon, m²."""
        return self.mse_by_step[-1]

    @property
    def mean_mse(self) -> float:
        """MSE averaged over the horizon's steps, m²."""
        return float(np.mean(self.mse_by_step))


def prediction_errors(model: Any, dataset: Any, *, horizon: int = 5, starts: int = 20000, seed: int = 0) -> PredictionErrors:
    """Roll ``model.step`` out ``horizon`` steps from measured states of ``dataset`` and compare.

    Parameters
    ----------
    model
        Any :class:`convexmpc.model.protocol.Model` (the network, the Torricelli model, ...).
    dataset
        A :class:`nn.dataset.DataSet` (its card gives ``runs`` and ``steps_per_run``).
    horizon
        Steps of the open-loop prediction (the MPC horizon: 5).
    starts
        Random starting points (run, time) averaged over.
    seed
        Seeds the choice of starting points.
    """
    runs = int(dataset.card["runs"])
    steps = int(dataset.card["steps_per_run"])
    if steps <= horizon:
        raise ConfigurationError(f"horizon: the data set's runs have {steps} steps, fewer than horizon + 1")
    rng = np.random.default_rng(seed)
    b = rng.integers(0, runs, size=starts)
    t = rng.integers(0, steps - horizon, size=starts)
    inputs = dataset.inputs
    rows0 = t * runs + b
    x = np.asarray(inputs[np.sort(rows0)][np.argsort(np.argsort(rows0))][:, 2:], dtype=np.float64)
    mse = []
    for k in range(horizon):
        rows = (t + k) * runs + b
        order = np.argsort(rows)
        block = np.empty((starts, inputs.shape[1]), dtype=np.float64)
        block[order] = inputs[rows[order]]
        x = np.asarray(model.step(x, block[:, :2]), dtype=np.float64)
        rows_next = (t + k + 1) * runs + b
        o2 = np.argsort(rows_next)
        y = np.empty((starts, 4), dtype=np.float64)
        y[o2] = np.asarray(inputs[rows_next[o2]][:, 2:], dtype=np.float64)
        mse.append(float(((x - y) ** 2).mean()))
    return PredictionErrors(mse_by_step=tuple(mse), starts=starts)
