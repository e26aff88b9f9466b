r"""State and disturbance estimation for offset-free MPC.

The prediction model is augmented with an integrating disturbance on every state:

.. math::

    x_{k+1} = f(x_k, u_k) + d_k, \qquad d_{k+1} = d_k + w^d_k, \qquad y_k = x_k + v_k

with ``f`` the controller's own model (the affine model of LMPC, the Torricelli RK4 of
NLMPC, the network of NN-MPC).  With the levels measured (``y = x``) the augmented pair is
observable — the disturbance is ``y_{k+1} - f(y_k, u_k)`` up to noise — and with as many
disturbances as measurements the steady state is offset free (Pannocchia & Rawlings 2003;
Muske & Badgwell 2002).  :class:`DisturbanceEKF` estimates ``(x, d)`` by an extended Kalman
filter on the augmented model; when ``f`` is affine (a model with ``affine = True``, such
as LMPC's :class:`~convexmpc.model.derived.AffineStepModel`) the covariance recursion does
not depend on the data, and the filter uses its limit: the steady-state Kalman filter,
whose gain comes from the discrete algebraic Riccati equation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, NotFiniteError
from convexmpc.model.protocol import Model, is_affine, step_and_jacobians
from convexmpc.validation import as_vector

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

    def __init__(self, model: Model, settings: EstimatorSettings | None = None) -> None:
        if settings is not None and not isinstance(settings, EstimatorSettings):
            raise ConfigurationError(f"settings: expected EstimatorSettings or None, got {type(settings).__name__}")
        self.model = model
        self.settings = settings or EstimatorSettings()
        nx = int(model.nx)
        self.nx = nx
        s = self.settings
        self._Qw = np.diag(np.r_[np.full(nx, s.state_noise), np.full(nx, s.disturbance_noise)])
        self._R = np.eye(nx) * s.measurement_noise
        self._z: FloatArray | None = None
        self._P = np.zeros((2 * nx, 2 * nx))
        self._K: FloatArray | None = None  # steady-state gain (affine models)
        self._tv = False  # steady-state filter temporarily time-varying (after a missing reading)
        if is_affine(model):
            self._steady_state_gain()

    def _steady_state_gain(self) -> None:
        """Constant gain and covariances of the Kalman filter on the affine model's augmented pair."""
        nx = self.nx
        x0 = np.zeros(nx)
        _, A, _ = step_and_jacobians(self.model, x0, np.zeros(int(self.model.nu)))
        F = self._augmented(A)
        C = np.hstack([np.eye(nx), np.zeros((nx, nx))])
        try:
            Pp = scipy.linalg.solve_discrete_are(F.T, C.T, self._Qw, self._R)  # predicted covariance
        except (np.linalg.LinAlgError, ValueError):
            return  # keep the time-varying filter
        S = C @ Pp @ C.T + self._R
        K = np.linalg.solve(S, C @ Pp).T
        self._K = K
        self._P_pred = Pp
        self._P_corr = Pp - K @ C @ Pp

    @property
    def steady_state(self) -> bool:
        """True when the filter runs with the constant steady-state gain (affine model)."""
        return self._K is not None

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
        """Covariance of ``(x, d)`` after the last update (corrected or predicted; a copy)."""
        return self._P.copy()

    def _require(self) -> FloatArray:
        if self._z is None:
            raise ConfigurationError("estimator: no measurement yet; call correct(y) first")
        return self._z

    def reset(self) -> None:
        """Forget the estimate; the next :meth:`correct` starts from its measurement."""
        self._z = None
        self._tv = False

    def correct(self, y: ArrayLike) -> None:
        """Measurement update with the levels ``y``; the first call initialises ``x = y``, ``d = 0``.

        NaN entries are missing readings (a sensor dropout): the update uses only the
        rows that are there, and with none it leaves the prediction as it is.  The
        first measurement must be complete.
        """
        nx = self.nx
        yv = as_vector("y", y, nx, finite=False)
        seen = np.isfinite(yv)
        complete = bool(seen.all())
        if not complete and np.isinf(yv).any():
            raise NotFiniteError(f"y: expected finite readings or NaN for a missing one, got {yv}")
        if self._z is None:
            if not complete:
                raise NotFiniteError(f"y: the first measurement initialises the estimate and must be complete, got {yv}")
            self._z = np.concatenate([yv, np.zeros(nx)])
            P0 = np.r_[np.full(nx, self.settings.measurement_noise), np.full(nx, self.settings.initial_disturbance)]
            self._P = np.diag(P0)
            # the prior matters at start-up: time-varying updates until the gain reaches its limit
            self._tv = self._K is not None
            return
        if self._K is not None and not self._tv:
            if complete:
                self._z = self._z + self._K @ (yv - self._z[:nx])
                self._P = self._P_corr
                return
            self._tv = True  # a missing reading: exact time-varying updates until the gain settles again
        P = self._P
        if complete:  # C = [I 0]
            PC = P[:nx]
            S = PC[:, :nx] + self._R
            innovation = yv - self._z[:nx]
        else:
            rows = np.flatnonzero(seen)
            if rows.size == 0:
                return
            PC = P[rows]
            S = PC[:, rows] + self._R[np.ix_(rows, rows)]
            innovation = yv[rows] - self._z[rows]
        K = np.linalg.solve(S, PC).T
        self._z = self._z + K @ innovation
        P = P - K @ PC
        self._P = 0.5 * (P + P.T)
        if self._tv and complete and np.abs(P - self._P_corr).max() <= 1e-6 * np.abs(self._P_corr).max():
            self._tv = False  # back at the steady state: constant gain again

    def _augmented(self, A: FloatArray) -> FloatArray:
        """Jacobian of the augmented model ``(x, d) -> (f(x, u) + d, d)``: ``[[A, I], [0, I]]``."""
        nx = self.nx
        F = np.eye(2 * nx)
        F[:nx, :nx] = A
        F[:nx, nx:] = np.eye(nx)
        return F

    def predict_linear(self, f: FloatArray, A: FloatArray) -> None:
        """Time update with a prediction ``f = f(x_hat, u)`` and its Jacobian ``A`` computed elsewhere.

        For a controller that has just linearised its model at the estimate (LTV-MPC), so
        the filter need not evaluate the model again; otherwise as :meth:`predict`.
        """
        z = self._require()
        nx = self.nx
        d = z[nx:]
        self._z = np.concatenate([np.asarray(f, dtype=np.float64) + d, d])
        F = self._augmented(A)
        P = F @ self._P @ F.T + self._Qw
        self._P = 0.5 * (P + P.T)

    def predict(self, u: ArrayLike) -> None:
        """Time update through ``x+ = f(x, u) + d``, ``d+ = d`` with the applied input ``u``."""
        z = self._require()
        nx = self.nx
        x, d = z[:nx], z[nx:]
        if self._K is not None and not self._tv:
            self._z = np.concatenate([np.asarray(self.model.step(x, np.asarray(u, dtype=np.float64))) + d, d])
            self._P = self._P_pred
            return
        f, A, _ = step_and_jacobians(self.model, x, np.asarray(u, dtype=np.float64))
        self.predict_linear(f, A)
