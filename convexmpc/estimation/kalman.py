r"""State and disturbance estimation for offset-free MPC.

The prediction model is augmented with an integrating disturbance ``d``:

.. math::

    x_{k+1} = f(x_k, u_k) + B_d d_k, \qquad d_{k+1} = d_k + w^d_k, \qquad y_k = C_m x_k + C_d d_k + v_k

with ``f`` the controller's own model (the affine model of LMPC, the Torricelli RK4 of
NLMPC, the network of NN-MPC) and ``C_m`` the measured outputs.  Two disturbance models
(:class:`DisturbanceModel`):

- ``"state"`` (``B_d = I``, ``C_d = 0``, one disturbance per state): for every state measured
  (``C_m = I``); the disturbance is ``y_{k+1} - f(y_k, u_k)`` up to noise;
- ``"input"`` (``B_d = B``, the input matrix of the model at its operating point,
  ``C_d = 0``, one disturbance per input): for fewer measurements than states, where a state
  disturbance would not be observable; it models actuator errors (a pump that delivers less
  than commanded), the usual mismatch of a process whose inputs are flows;
- ``"output"`` (``B_d = 0``, ``C_d = I``, one disturbance per measured output): the other
  classic choice for partial measurement.  It moves the model's steady state by the whole
  output offset, so with a large mismatch the target can meet a state bound before the
  offset is removed; ``"input"`` does not (``n_d`` must not exceed ``n_y`` in both).

With as many disturbances as measurements the steady state is offset free on the measured
outputs (Pannocchia & Rawlings 2003; Muske & Badgwell 2002) when the augmented pair is
observable: ``(A, C_m)`` observable and ``[[I - A, -B_d], [C_m, C_d]]`` of full column rank,
checked by :meth:`DisturbanceModel.check_observable`.  :class:`DisturbanceEKF` estimates
``(x, d)`` by an extended Kalman filter on the augmented model; when ``f`` is affine (a model
with ``affine = True``, such as LMPC's :class:`~convexmpc.model.derived.AffineStepModel`) the
covariance recursion does not depend on the data, and the filter uses its limit: the
steady-state Kalman filter, whose gain comes from the discrete algebraic Riccati equation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from convexmpc.control.constraints import bound_scale
from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError
from convexmpc.linalg import solve
from convexmpc.model.protocol import Model, is_affine, step_and_jacobians
from convexmpc.targets.steady import Controlled
from convexmpc.validation import as_vector, is_finite

__all__ = ["DisturbanceEKF", "DisturbanceModel", "EstimatorSettings"]

FloatArray = NDArray[np.float64]


def _variances(name: str, value: float | ArrayLike) -> float | FloatArray:
    arr = np.asarray(value, dtype=np.float64) if not isinstance(value, bool) else np.asarray(np.nan)
    if arr.ndim > 1 or not np.isfinite(arr).all() or (arr <= 0).any():
        raise ConfigurationError(f"{name}: expected a positive variance (a number or one per row), got {value!r}")
    if arr.ndim == 0:
        return float(arr)
    out = arr.copy()
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class EstimatorSettings:
    """Noise covariances of the augmented model (diagonal: a number for all rows, or one per row).

    Attributes
    ----------
    state_noise : float or ndarray
        Variance of the process noise on each state per step (model error that is not a
        constant offset); one per state.
    disturbance_noise : float or ndarray
        Variance of the disturbance's random walk per step: how fast ``d`` may drift (one per
        disturbance).  Larger: faster offset removal, noisier estimates.
    measurement_noise : float or ndarray
        Variance of the sensor noise, one per measured output (a small value when the sensors
        are exact).
    initial_disturbance : float or ndarray
        Prior variance of ``d``.
    initial_state : float or ndarray
        Prior variance of the states no sensor measures (partial measurement).
    relative : bool
        The variances are per squared *bound scale* of each row (True: unit-free; the scale of
        a state is the width of its bounds, :func:`~convexmpc.control.constraints.bound_scale`;
        of a disturbance or an output, that of the states it acts on) or absolute (False, in
        the model's units squared).  The defaults are the quadruple tank's in m² for a 1 m
        scale (sensors of 1 mm).
    """

    state_noise: float | FloatArray = 1e-8
    disturbance_noise: float | FloatArray = 1e-7
    measurement_noise: float | FloatArray = 1e-6
    initial_disturbance: float | FloatArray = 1e-4
    initial_state: float | FloatArray = 1e-2
    relative: bool = True

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        for name in ("state_noise", "disturbance_noise", "measurement_noise", "initial_disturbance", "initial_state"):
            object.__setattr__(self, name, _variances(name, getattr(self, name)))
        if not isinstance(self.relative, bool):
            raise ConfigurationError(f"relative: expected True or False, got {self.relative!r}")

    def vector(self, name: str, size: int, scale: FloatArray) -> FloatArray:
        """The variances ``name`` as a vector of ``size`` (absolute: times ``scale**2`` when relative)."""
        v = np.asarray(getattr(self, name), dtype=np.float64)
        if v.ndim == 1 and v.size != size:
            raise DimensionError(f"{name}: expected a number or shape ({size},), got shape {v.shape}")
        out = np.broadcast_to(v, (size,)).astype(np.float64)
        return out * scale**2 if self.relative else out


@dataclass(frozen=True, eq=False)
class DisturbanceModel:
    """The measured outputs and where the disturbance enters: ``x+ = f + B_d d``, ``y = C_m x + C_d d``.

    Build it with :meth:`of`.

    Attributes
    ----------
    kind : str
        ``"state"`` or ``"output"`` (see the module docstring).
    C_m : ndarray
        Measured outputs ``(ny, nx)``.
    B_d, C_d : ndarray
        ``(nx, nd)`` and ``(ny, nd)``.
    """

    kind: str
    C_m: FloatArray
    B_d: FloatArray
    C_d: FloatArray
    full_state: bool = field(default=False)

    @property
    def nd(self) -> int:
        """Number of disturbances."""
        return int(self.B_d.shape[1])

    @property
    def ny(self) -> int:
        """Number of measured outputs."""
        return int(self.C_m.shape[0])

    @classmethod
    def of(
        cls, nx: int, measured: ArrayLike | Sequence[int] | None = None, kind: str | None = None, B: FloatArray | None = None
    ) -> DisturbanceModel:
        """The model for measured outputs ``measured`` (state indices or a matrix; None: every state).

        ``kind`` defaults to ``"state"`` when every state is measured, else ``"input"`` (with
        ``B``, the model's input matrix, when there are no more inputs than measurements) or
        ``"output"``.

        Raises
        ------
        ConfigurationError
            For ``"state"`` with fewer measurements than states, or more disturbances than
            measurements (not observable).
        """
        Cm = Controlled.of(measured, nx, "measured")
        full = Cm.size == nx and Cm.indices is not None and bool(np.array_equal(Cm.indices, np.arange(nx)))
        ny = Cm.size
        if kind is None:
            kind = "state" if full else ("input" if B is not None and B.shape[1] <= ny else "output")
        if kind == "input":
            if B is None:
                raise ConfigurationError("disturbance: the input disturbance model needs the model's input matrix B")
            if B.shape[1] > ny:
                raise ConfigurationError(
                    f"disturbance: {B.shape[1]} input disturbances are not observable from {ny} measured outputs; "
                    "use disturbance='output'"
                )
            return cls("input", Cm.matrix, np.array(B, dtype=np.float64), np.zeros((ny, B.shape[1])), full)
        if kind == "state":
            if ny < nx:
                raise ConfigurationError(
                    f"disturbance: a state disturbance ({nx} of them) is not observable from {ny} measured outputs; "
                    "use the output disturbance model (disturbance='output')"
                )
            return cls("state", Cm.matrix, np.eye(nx), np.zeros((ny, nx)), full)
        if kind == "output":
            return cls("output", Cm.matrix, np.zeros((nx, ny)), np.eye(ny), full)
        raise ConfigurationError(f"disturbance: expected 'state', 'input' or 'output', got {kind!r}")

    def check_observable(self, A: FloatArray) -> None:
        """Raise :class:`ConfigurationError` unless the augmented pair is observable at the Jacobian ``A``.

        Checks the rank of the observability matrix of ``([[A, B_d], [0, I]], [C_m, C_d])``.
        """
        nx, nd = self.B_d.shape
        F = np.block([[A, self.B_d], [np.zeros((nd, nx)), np.eye(nd)]])
        H = np.hstack([self.C_m, self.C_d])
        n = nx + nd
        O = np.vstack([H @ np.linalg.matrix_power(F, k) for k in range(n)])
        rank = int(np.linalg.matrix_rank(O, tol=1e-9 * max(1.0, float(np.abs(O).max()))))
        if rank < n:
            raise ConfigurationError(
                f"measured: the {self.kind} disturbance model is not observable from these measurements "
                f"(rank {rank} of {n}); measure more states, or fewer disturbances"
            )


class DisturbanceEKF:
    """Extended Kalman filter on ``z = (x, d)`` for ``x+ = f(x, u) + B_d d``, ``y = C_m x + C_d d``.

    Parameters
    ----------
    model
        The prediction model (``step``, ``jacobians``); the controller's own.
    settings
        Noise covariances.
    disturbance
        Measured outputs and disturbance model (default: every state measured, a state
        disturbance).
    x_guess
        Where the states no sensor measures start (default: the model's ``nominal_state``, else
        the middle of the bounds).

    Notes
    -----
    The cycle of one control step is :meth:`correct` (with the measurement), then the
    controller's step on :attr:`x_hat` and :attr:`d_hat`, then :meth:`predict` (with the
    applied input).
    """

    def __init__(
        self,
        model: Model,
        settings: EstimatorSettings | None = None,
        disturbance: DisturbanceModel | None = None,
        x_guess: ArrayLike | None = None,
    ) -> None:
        if settings is not None and not isinstance(settings, EstimatorSettings):
            raise ConfigurationError(f"settings: expected EstimatorSettings or None, got {type(settings).__name__}")
        self.model = model
        self.settings = s = settings or EstimatorSettings()
        nx = int(model.nx)
        self.nx = nx
        self.dist = dm = disturbance or DisturbanceModel.of(nx)
        self.nd, self.ny = dm.nd, dm.ny
        xs = bound_scale(np.asarray(model.x_min, dtype=np.float64), np.asarray(model.x_max, dtype=np.float64))
        ys = np.abs(dm.C_m) @ xs
        us = bound_scale(np.asarray(model.u_min, dtype=np.float64), np.asarray(model.u_max, dtype=np.float64))
        ds = {"state": xs, "output": ys, "input": us}[dm.kind]
        self._x_scale = xs
        self._Qw = np.diag(np.r_[s.vector("state_noise", nx, xs), s.vector("disturbance_noise", self.nd, ds)])
        self._R = np.diag(s.vector("measurement_noise", self.ny, ys))
        self._P0_d = s.vector("initial_disturbance", self.nd, ds)
        self._P0_x = s.vector("initial_state", nx, xs)
        self._H = np.hstack([dm.C_m, dm.C_d])
        F = np.eye(nx + self.nd)  # the augmented Jacobian's constant part; A is written into copies
        F[:nx, nx:] = dm.B_d
        self._F_template = F
        self._simple = dm.full_state and dm.kind == "state"  # H = [I 0]: the quadruple tank's case
        lo, hi = np.asarray(model.x_min, dtype=np.float64), np.asarray(model.x_max, dtype=np.float64)
        mid = 0.5 * (np.where(np.isfinite(lo), lo, 0.0) + np.where(np.isfinite(hi), hi, 0.0))
        guess = getattr(model, "nominal_state", mid) if x_guess is None else x_guess
        self._x_guess = as_vector("x_guess", guess, nx)
        self._z: FloatArray | None = None
        self._P = np.zeros((nx + self.nd, nx + self.nd))
        self._K: FloatArray | None = None  # steady-state gain (affine models)
        self._tv = False  # steady-state filter temporarily time-varying (after a missing reading)
        if is_affine(model):
            self._steady_state_gain()

    def _steady_state_gain(self) -> None:
        """Constant gain and covariances of the Kalman filter on the affine model's augmented pair."""
        nx = self.nx
        _, A, _ = step_and_jacobians(self.model, np.zeros(nx), np.zeros(int(self.model.nu)))
        F = self._augmented(A)
        H = self._H
        try:
            Pp = scipy.linalg.solve_discrete_are(F.T, H.T, self._Qw, self._R)  # predicted covariance
        except (np.linalg.LinAlgError, ValueError):
            return  # keep the time-varying filter
        S = H @ Pp @ H.T + self._R
        K = np.linalg.solve(S, H @ Pp).T
        self._K = K
        self._P_pred = Pp
        self._P_corr = Pp - K @ H @ Pp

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

    def _initialise(self, yv: FloatArray) -> None:
        """The first estimate: the measured states from ``y``, the others from the guess; ``d = 0``."""
        nx, nd = self.nx, self.nd
        if self._simple:
            self._z = np.concatenate([yv, np.zeros(nd)])
            P0 = np.r_[np.asarray(self._R.diagonal()), self._P0_d]
        else:
            Cm = self.dist.C_m
            pinv = np.linalg.pinv(Cm)
            x0 = pinv @ yv + (np.eye(nx) - pinv @ Cm) @ self._x_guess
            self._z = np.concatenate([x0, np.zeros(nd)])
            measured = np.abs(Cm).sum(axis=0) > 0
            P0 = np.r_[np.where(measured, self._P0_x * 1e-4, self._P0_x), self._P0_d]
        self._P = np.diag(P0)
        # the prior matters at start-up: time-varying updates until the gain reaches its limit
        self._tv = self._K is not None

    def correct(self, y: ArrayLike) -> None:
        """Measurement update with the readings ``y`` (``(ny,)``); the first call initialises the estimate.

        NaN entries are missing readings (a sensor dropout): the update uses only the
        rows that are there, and with none it leaves the prediction as it is.  The
        first measurement must be complete.
        """
        nx, ny = self.nx, self.ny
        yv = as_vector("y", y, ny, finite=False)
        complete = is_finite(yv)
        if not complete and np.isinf(yv).any():
            raise NotFiniteError(f"y: expected finite readings or NaN for a missing one, got {yv}")
        if self._z is None:
            if not complete:
                raise NotFiniteError(f"y: the first measurement initialises the estimate and must be complete, got {yv}")
            self._initialise(yv)
            return
        if self._K is not None and not self._tv:
            if complete:
                predicted = self._z[:nx] if self._simple else self._H @ self._z
                self._z = self._z + self._K @ (yv - predicted)
                self._P = self._P_corr
                return
            self._tv = True  # a missing reading: exact time-varying updates until the gain settles again
        P = self._P
        if self._simple:
            if complete:  # H = [I 0]
                PC = P[:nx]
                S = PC[:, :nx] + self._R
                innovation = yv - self._z[:nx]
            else:
                rows = np.flatnonzero(np.isfinite(yv))
                if rows.size == 0:
                    return
                PC = P[rows]
                S = PC[:, rows] + self._R[np.ix_(rows, rows)]
                innovation = yv[rows] - self._z[rows]
        else:
            rows = np.flatnonzero(np.isfinite(yv))
            if rows.size == 0:
                return
            H = self._H[rows]
            PC = H @ P
            S = PC @ H.T + self._R[np.ix_(rows, rows)]
            innovation = yv[rows] - H @ self._z
        K = solve(S, PC).T
        self._z = self._z + K @ innovation
        P = P - K @ PC
        self._P = 0.5 * (P + P.T)
        if self._tv and complete and np.abs(P - self._P_corr).max() <= 1e-6 * np.abs(self._P_corr).max():
            self._tv = False  # back at the steady state: constant gain again

    def _augmented(self, A: FloatArray) -> FloatArray:
        """Jacobian of the augmented model ``(x, d) -> (f(x, u) + B_d d, d)``: ``[[A, B_d], [0, I]]``."""
        F = self._F_template.copy()
        F[: self.nx, : self.nx] = A
        return F

    def predict_linear(self, f: FloatArray, A: FloatArray) -> None:
        """Time update with a prediction ``f = f(x_hat, u)`` and its Jacobian ``A`` computed elsewhere.

        For a controller that has just linearised its model at the estimate (LTV-MPC), so
        the filter need not evaluate the model again; otherwise as :meth:`predict`.
        """
        z = self._require()
        nx = self.nx
        d = z[nx:]
        self._z = np.concatenate([np.asarray(f, dtype=np.float64) + self.dist.B_d @ d, d])
        F = self._augmented(A)
        P = F @ self._P @ F.T + self._Qw
        self._P = 0.5 * (P + P.T)

    def predict(self, u: ArrayLike, evaluated: tuple[FloatArray, FloatArray] | None = None) -> None:
        """Time update through ``x+ = f(x, u) + B_d d``, ``d+ = d`` with the applied input ``u``.

        ``evaluated``: ``(f(x_hat, u), d f/dx (x_hat, u))`` where the caller has them already
        (the controller's model at the estimate and the applied input, equal to this filter's
        own evaluation to rounding), else None: the model is evaluated here.
        """
        z = self._require()
        nx = self.nx
        x, d = z[:nx], z[nx:]
        if self._K is not None and not self._tv:
            f = evaluated[0] if evaluated is not None else self.model.step(x, np.asarray(u, dtype=np.float64))
            self._z = np.concatenate([np.asarray(f) + self.dist.B_d @ d, d])
            self._P = self._P_pred
            return
        if evaluated is None:
            f, A, _ = step_and_jacobians(self.model, x, np.asarray(u, dtype=np.float64))
        else:
            f, A = evaluated
        self.predict_linear(f, A)
