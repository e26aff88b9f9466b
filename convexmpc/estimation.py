r"""State and disturbance estimation for offset-free MPC.

The prediction model is augmented with an integrating disturbance on every state:

.. math::

    x_{k+1} = f(x_k, u_k) + d_k, \qquad d_{k+1} = d_k + w^d_k, \qquad y_k = x_k + v_k

with ``f`` the controller's own model (the affine model of LMPC, the Torricelli RK4 of
NLMPC, the network of NN-MPC).  With the levels measured (``y = x``) the augmented pair is
observable — the disturbance is ``y_{k+1} - f(y_k, u_k)`` up to noise — and with as many
disturbances as measurements the steady state is offset free (Pannocchia & Rawlings 2003;
Muske & Badgwell 2002).  :class:`DisturbanceEKF` estimates ``(x, d)`` by an extended Kalman
filter on the augmented model (a Kalman filter when ``f`` is affine).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.validation import as_vector
from plants.protocol import step_and_jacobians

__all__ = ["DisturbanceEKF", "EstimatorSettings"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class EstimatorSettings:
    """Noise covariances of the augmented model (diagonal, per state).

    Attributes
    ----------
    state_noise : float
        Variance of the process noise on each state per step, m² (model error that is not
        a constant offset).
    disturbance_noise : float
        Variance of the disturbance's random walk per step, m²: how fast ``d`` may drift.
        Larger: faster offset removal, noisier estimates.
    measurement_noise : float
        Variance of the level-sensor noise, m² (the fine plant's sensors: 1e-6; a small
        value when the sensors are exact).
    initial_disturbance : float
        Prior variance of ``d``, m².
    """

    state_noise: float = 1e-8
    disturbance_noise: float = 1e-7
    measurement_noise: float = 1e-6
    initial_disturbance: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("state_noise", "disturbance_noise", "measurement_noise", "initial_disturbance"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and np.isfinite(val) and val > 0):
                raise ConfigurationError(f"{name}: expected a positive variance, got {val!r}")


class DisturbanceEKF:
    """Extended Kalman filter on ``z = (x, d)`` for the model ``x+ = f(x, u) + d``, ``y = x``.

    Parameters
    ----------
    model
        The prediction model (``step``, ``jacobians``); the controller's own.
    settings
        Noise covariances.

    Notes
    -----
    The cycle of one control step is :meth:`correct` (with the measurement), then the
    controller's step on :attr:`x_hat` and :attr:`d_hat`, then :meth:`predict` (with the
    applied input).
    """

    def __init__(self, model: object, settings: EstimatorSettings | None = None) -> None:
        if settings is not None and not isinstance(settings, EstimatorSettings):
            raise ConfigurationError(f"settings: expected EstimatorSettings or None, got {type(settings).__name__}")
        self.model = model
        self.settings = settings or EstimatorSettings()
        nx = int(model.nx)  # type: ignore[attr-defined]
        self.nx = nx
        s = self.settings
        self._Qw = np.diag(np.r_[np.full(nx, s.state_noise), np.full(nx, s.disturbance_noise)])
        self._R = np.eye(nx) * s.measurement_noise
        self._z: FloatArray | None = None
        self._P = np.zeros((2 * nx, 2 * nx))

    @property
    def initialised(self) -> bool:
        """True after the first measurement."""
        return self._z is not None

    @property
    def x_hat(self) -> FloatArray:
        """Estimated state (a copy)."""
        return self._require()[: self.nx].copy()

    @property
    def d_hat(self) -> FloatArray:
        """Estimated disturbance (a copy)."""
        return self._require()[self.nx :].copy()

    @property
    def covariance(self) -> FloatArray:
        """Covariance of ``(x, d)`` (a copy)."""
        return self._P.copy()

    def _require(self) -> FloatArray:
        if self._z is None:
            raise ConfigurationError("estimator: no measurement yet; call correct(y) first")
        return self._z

    def reset(self) -> None:
        """Forget the estimate; the next :meth:`correct` starts from its measurement."""
        self._z = None

    def correct(self, y: ArrayLike) -> None:
        """Measurement update with the levels ``y``; the first call initialises ``x = y``, ``d = 0``."""
        nx = self.nx
        yv = as_vector("y", y, nx)
        if self._z is None:
            self._z = np.r_[yv, np.zeros(nx)]
            self._P = np.diag(np.r_[np.full(nx, self.settings.measurement_noise), np.full(nx, self.settings.initial_disturbance)])
            return
        P = self._P
        S = P[:nx, :nx] + self._R  # C = [I 0]
        K = np.linalg.solve(S, P[:nx, :]).T  # P C' S^-1
        self._z = self._z + K @ (yv - self._z[:nx])
        P = P - K @ P[:nx, :]
        self._P = 0.5 * (P + P.T)

    def predict(self, u: ArrayLike) -> None:
        """Time update through ``x+ = f(x, u) + d``, ``d+ = d`` with the applied input ``u``."""
        z = self._require()
        nx = self.nx
        x, d = z[:nx], z[nx:]
        f, A, _ = step_and_jacobians(self.model, x, np.asarray(u, dtype=np.float64))  # type: ignore[arg-type]
        F = np.eye(2 * nx)
        F[:nx, :nx] = A
        F[:nx, nx:] = np.eye(nx)
        self._z = np.r_[f + d, d]
        P = F @ self._P @ F.T + self._Qw
        self._P = 0.5 * (P + P.T)
