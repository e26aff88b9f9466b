r"""The fine-scale multi-physics quadruple tank (stands in for the paper's Modelica model).

Levels ``h`` (m), outlet flows ``Q`` (m³/s), pump flows ``q`` and commands ``u`` (m³/h).
Parameters, their sources and the effect switches: :mod:`plants.fine_params`.

Model (each item is one switch of :class:`~plants.fine_params.FineEffects`)
--------------------------------------------------------------------------
- Pumps.  The drive sets the speed ``r`` from the command with ``(Qf r)² = u² + c H_c``
  (``c = Qf²/H0``), so that at the calibration head ``H_c`` the pump delivers ``u``.
  ``pump_curve``: quadratic centrifugal curve ``H = H0 r² - H0 (q/Qf)²`` (affinity laws,
  a check valve: no back-flow), so the static flow is ``q* = sqrt(max(u² + c (H_c - H), 0))``
  with ``H`` the flow-weighted mean head of the two destinations (bottom inlets),
  ``H_a = ga (z_lo + h1) + (1 - ga)(z_up + h4)``: the pump's hydraulic power
  ``rho g q H`` is what the two branches receive, the valve dissipating the rest.  Without
  it ``q* = u``.  ``pump_dead_zone``: the drive is off (``q* = 0``) below a small command
  (otherwise for ``u <= 0``).  ``pump_lag``: rotor and water inertia,
  ``tau dq/dt = q* - q``; otherwise ``q = q*``.
- ``valve_error``: ``ga, gb`` multiplied by ``1 + valve_error`` (fixed per plant).
- Outlets.  A horizontal pipe (length ``L``, area ``A``) ends in the outlet orifice; head
  balance ``h = r1 Q + r3 Q|Q| / C(h)²``.  ``discharge_losses``: laminar
  (Hagen-Poiseuille) friction ``r1`` (otherwise 0); the quadratic ``r3`` (orifice,
  entrance, bends, turbulent friction) is calibrated so that the outlet passes the
  Torricelli flow at the calibration level (``r3 = 1/(2 g a²)`` when ``r1 = 0``).
  ``low_level_discharge``: ``C(h) = 1 - d exp(-|h|/h_v)`` (vortex, air entrainment; else 1;
  ``d = 1`` except on the mismatch dial, :mod:`plants.mismatch`).
  ``outlet_inertia``: the water column makes ``Q`` a state,
  ``(L/(g A)) dQ/dt = h - r1 Q - r3 Q|Q|/C²``; otherwise ``Q = Q*(h)`` solves the balance:
  ``2h/(r1 + sqrt(r1² + 4 r3 |h|/C²))``, or ``C k phi(h)`` with ``phi`` the regularised root
  of :class:`~plants.quadruple_tank.QuadrupleTank` when ``r1 = 0``.
- ``overflow``: a weir at the crest ``h_max`` (Table 1) drains ``Cw b max(h - h_max, 0)^1.5``
  back to the sump (the spill leaves the tanks); the level stays below the rim.
- ``S dh/dt`` = valve-split pump flows + upper outlets (3 -> 1, 4 -> 2) - own outlet -
  overflow.
- Sensors (measurement only): ``sensor_noise`` adds Gaussian noise from a counter-based
  generator (SplitMix64 of seed, run, sample, sensor; Box-Muller): a reading depends only
  on those four numbers, so it is reproducible, equal in single and batched runs and the
  same however often ``measure`` is called.  ``quantisation`` rounds to the resolution.

Integration
-----------
The input is held over each ``dt``, split into ``substeps`` intervals of length ``d``
(default 4: ``d = 1.25 s``).  State: ``h``; ``q`` with ``pump_lag``; with
``outlet_inertia`` the deviation ``e = Q - sigma(h) Q*(h)`` of the outlet flows from their
quasi-steady value, ``sigma(h) = 1 - exp(-|h|/0.01 m)``.  The scheme is the fourth-order
exponential Runge-Kutta method ETDRK4 of Cox & Matthews (J. Comput. Phys. 176, 2002) with a
diagonal linear part ``L``: 0 for ``h`` (its weights are then exactly classical RK4),
``-1/tau`` for ``q`` (the lag, ``tau`` = 2 s, is integrated exactly: no step-size limit)
and ``-lam`` for ``e``, ``lam = (gA/L)(r1 + 2 r3 |Q|/C²)`` the water column's relaxation
rate (~20 /s: time constants 0.05-0.1 s), refreshed every substep, taken as the larger of
its values now and at the level predicted for the end of the substep (a tank filling from
empty raises it from ~0 to a few 1/s within a substep) and floored at ``0.1/d`` (closed-form
weights).  The stiff relaxation is integrated exactly through ``exp(L d)``; what is left
is non-stiff (level time constants >= ~1 s even for overflow and near-empty tanks), so no
0.1 s step is needed.  Why ``e`` and not ``Q``: ETD stages of a fast variable slaved to a
slow one carry an O(d) error (stiff order reduction: with ``Q`` as the state the error was
2e-4 m at 4 substeps); with ``e`` the slaved part ``Q*(h)`` is evaluated exactly at each
stage and ``e`` (the inertia effect itself, ~1e-8 m³/s) is small and smooth.  The change
of variables is exact; ``sigma`` fades it out within ~1 cm of empty, where ``dQ*/dh`` is
large and the tank-pipe pair is a slow oscillator rather than a stiff mode.

Without ``pump_lag`` and ``outlet_inertia`` the scheme is classical RK4; with every effect
off the right-hand side is, operation for operation, that of
:class:`~plants.quadruple_tank.QuadrupleTank`, so the plant equals
``QuadrupleTank(substeps=substeps)`` to rounding (tested to 1e-9 m; 2e-16 m measured).
Accuracy against ``scipy.integrate.solve_ivp`` (Radau, rtol 1e-10, atol 1e-12) of the same
ODE in the original variables over 12,000 s, 4 substeps: 6e-7 m with closed-loop-like
inputs; 1.4e-5 m with data-generation inputs (PRBS 0/max, tanks emptying and overflowing),
where the non-smooth weir onset and near-empty discharge limit the order.

One simulator serves everything: :class:`BatchSimulator` advances ``B`` runs as arrays;
:func:`simulate_batch` wraps it; :class:`FinePlant` is a ``B = 1`` simulator behind the
:class:`convexmpc.model.protocol.Plant` protocol.  A single run takes the same step on
Python floats (:mod:`plants.fine_one`: the array code's expressions and branches, its
coefficients read from the array core), 2.7x faster than the array step on four levels
(0.29 against 0.77 ms per ``dt`` with every effect on, 2026-12-22) and equal to it to
rounding (1e-12 m over long runs, tested for every effect and the faults).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, ConfigurationError, DimensionError, NotFiniteError
from plants.fine_core import _Core, _stream_keys
from plants.fine_one import OneRun
from plants.fine_params import FineEffects, FineParameters, fingerprint_material
from plants.quadruple_tank import QuadrupleTank

__all__ = ["BatchSimulator", "FinePlant", "FineState", "simulate_batch"]

FloatArray = NDArray[np.float64]
U64 = NDArray[np.uint64]


@dataclass(frozen=True, eq=False)
class FineState:
    """Full internal state of a fine-plant simulator (leading axis: runs, unless single).

    Attributes
    ----------
    levels : ndarray
        Tank levels, m.
    outlet_flows : ndarray
        Outlet flows, m³/s (quasi-steady values when ``outlet_inertia`` is off).
    pump_flows : ndarray
        Flows the pumps deliver now, m³/h.
    time : float
        Simulated time since the reset, s.
    sample : int
        Number of ``dt`` steps since the reset.
    """

    levels: FloatArray
    outlet_flows: FloatArray
    pump_flows: FloatArray
    time: float
    sample: int


def _as_batch(name: str, value: ArrayLike, width: int, unit: str, batch: int | None = None) -> FloatArray:
    """``value`` as a finite float array of shape (B, width) (a single row is promoted)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric array of {unit}, got {type(value).__name__}") from exc
    if arr.ndim == 1 and batch in (None, 1):
        arr = arr[None, :]
    want = f"({'B' if batch is None else batch}, {width})"
    if arr.ndim != 2 or arr.shape[1] != width or (batch is not None and arr.shape[0] != batch) or arr.shape[0] == 0:
        raise DimensionError(f"{name}: expected shape {want} of {unit}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise NotFiniteError(f"{name}: expected finite {unit}, got NaN or inf")
    return arr


def _as_vector(name: str, value: ArrayLike, width: int, unit: str) -> FloatArray:
    """``value`` as a float vector of shape (width,) (finiteness is checked downstream)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DimensionError(f"{name}: expected a numeric array of {unit}, got {type(value).__name__}") from exc
    if arr.shape != (width,):
        raise DimensionError(f"{name}: expected shape ({width},) of {unit}, got {arr.shape}")
    return arr


class BatchSimulator:
    """``B`` independent runs of the fine plant, advanced together as arrays (no loop over runs).

    Parameters
    ----------
    params
        Physical parameters (defaults: :class:`~plants.fine_params.FineParameters`).
    effects
        Effect switches (default: :meth:`FineEffects.noise_free`).
    dt
        Sampling period, s (paper: 5 s).
    substeps
        Integration sub-intervals per ``dt`` (see the module docstring).

    Examples
    --------
    >>> sim = BatchSimulator()
    >>> sim.reset(np.full((3, 4), 0.6), seed=1)
    >>> true, measured = sim.run(np.full((10, 3, 2), 1.6))
    >>> true.shape
    (10, 3, 4)
    """

    def __init__(
        self, params: FineParameters | None = None, effects: FineEffects | None = None, *, dt: float = 5.0, substeps: int = 4
    ) -> None:
        params = FineParameters() if params is None else params
        effects = FineEffects.noise_free() if effects is None else effects
        if not isinstance(params, FineParameters):
            raise ConfigurationError(f"params: expected FineParameters, got {type(params).__name__}")
        if not isinstance(effects, FineEffects):
            raise ConfigurationError(f"effects: expected FineEffects, got {type(effects).__name__}")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
            raise ConfigurationError(f"dt: expected a finite positive number of seconds, got {dt!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise ConfigurationError(f"substeps: expected an integer >= 1, got {substeps!r}")
        self._core = _Core(params, effects, float(dt), int(substeps))
        self._nominal = self._core  # the plant as built; set_faults derives the faulty cores from it
        self._leaks: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self._h: FloatArray | None = None
        self._q: FloatArray | None = None  # delivered pump flows (pump_lag)
        self._e: FloatArray | None = None  # outlet-flow deviations from quasi-steady (outlet_inertia)
        self._u = np.zeros((0, 2))
        self._base = np.zeros((0, 4), dtype=np.uint64)
        self._k = 0
        self.seed: int | list[int] | None = None
        self._one: tuple[_Core, OneRun] | None = None  # the float step of a single run, for the core it was built from

    params = property(lambda self: self._core.params, doc="Physical parameters.")
    effects = property(lambda self: self._core.effects, doc="Effect switches.")
    dt = property(lambda self: self._core.dt, doc="Sampling period, s.")
    substeps = property(lambda self: self._core.substeps, doc="Integration sub-intervals per dt.")

    @property
    def batch(self) -> int:
        """Number of runs (0 before :meth:`reset`)."""
        return 0 if self._h is None else int(self._h.shape[0])

    @property
    def sample(self) -> int:
        """Steps taken since the reset."""
        return self._k

    @property
    def valve_splits(self) -> tuple[float, float]:
        """Actual valve splits ``(gamma_a, gamma_b)`` now (the valve error applied; a stuck valve's position)."""
        ga, gb = self._core.gamma
        return (float(ga), float(gb))

    @property
    def leak_areas(self) -> tuple[float, float, float, float]:
        """Areas of the leak orifices at the bottoms of tanks 1-4 now, m² (zeros: no leak)."""
        return self._leaks

    def set_faults(
        self, *, valve_splits: Sequence[float | None] | None = None, leak_areas: Sequence[float] | None = None
    ) -> None:
        """Change the plant's physical condition mid-run; levels, flows and the noise counter carry over.

        Each call sets the whole condition relative to the plant as built (``set_faults()``
        removes every fault); it applies to every run and survives :meth:`reset`.
        ``valve_splits``: ``(gamma_a, gamma_b)``, the valves' actual splits in [0, 1], None
        for a valve's built value (the pumps' head follows the split; the drives' command map
        stays as calibrated).  ``leak_areas``: four areas >= 0 (m²) of orifices at the bottoms
        of tanks 1-4 draining ``a_leak sqrt(2 g h)`` to the sump.  Raises
        :class:`DimensionError` (wrong count) or :class:`BoundsError` (out of range).
        """
        built = self._nominal.gamma
        vals = [None, None] if valve_splits is None else list(valve_splits)
        if len(vals) != 2:
            raise DimensionError(f"valve_splits: expected 2 entries (gamma_a, gamma_b or None), got {len(vals)}")
        for i, v in enumerate(vals):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0):
                raise BoundsError(f"valve_splits: entry {i} expected a split in [0, 1] or None, got {v!r}")
        gamma = tuple(b if v is None else float(v) for b, v in zip(built, vals, strict=True))
        arr = np.zeros(4) if leak_areas is None else _as_vector("leak_areas", leak_areas, 4, "leak areas in m²")
        if not (np.isfinite(arr).all() and (arr >= 0.0).all()):
            raise BoundsError(f"leak_areas: expected 4 finite areas >= 0 m², got {arr.tolist()}")
        self._leaks = (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))
        nominal = gamma == tuple(built) and not arr.any()
        self._core = self._nominal if nominal else self._nominal.with_faults((gamma[0], gamma[1]), self._leaks)

    def fingerprint(self) -> str:
        """Short stable hash (16 hex digits) of all parameters, effects and numerical settings.

        It describes the plant as built; run-time faults (:meth:`set_faults`) do not change it.
        """
        material = fingerprint_material(self.params, self.effects, dt=self.dt, substeps=self.substeps)
        return hashlib.sha256(json.dumps(material, sort_keys=True).encode()).hexdigest()[:16]

    def reset(self, x0: ArrayLike, *, seed: int | Sequence[int] | None = None) -> None:
        """Start every run from levels ``x0`` (B, 4) m, internal states at their steady values.

        Pipe flows start at their steady values for ``x0``; pump flows at their steady values for
        the Torricelli steady-input guess (least squares, clipped to the bounds).  ``seed``
        keys the sensor noise: an int gives runs ``0..B-1`` of that seed (run 0 equals a
        :class:`FinePlant` with the same seed), a sequence gives one seed per run; None
        draws one (kept in :attr:`seed`).
        """
        h = _as_batch("x0", x0, 4, "levels in m").copy()
        top = np.array(self.params.tank_height)
        if (h < 0.0).any() or (h > top).any():
            raise BoundsError(
                f"x0: expected levels in [0, {top.tolist()}] m (empty to the rim), got {h.min():.4g} to {h.max():.4g}"
            )
        self._base, self.seed = _stream_keys(seed, h.shape[0])
        self._h = h
        self._q, self._e, self._u = self._core.initial(h)
        self._k = 0

    def _levels(self) -> FloatArray:
        if self._h is None:
            raise ConfigurationError("reset: call reset(x0) before advancing or reading the plant")
        return self._h

    def advance(self, u: ArrayLike) -> None:
        """Hold the commands ``u`` (B, 2) m³/h for ``dt``; the drives saturate them to the Table 1 range."""
        h = self._levels()
        ua = np.minimum(np.maximum(_as_batch("u", u, 2, "pump commands in m³/h", h.shape[0]), self._core.u_lo), self._core.u_hi)
        self._h, self._q, self._e = self._step(h, self._q, self._e, ua)
        self._u = ua
        self._k += 1

    def _step(
        self, h: FloatArray, q: FloatArray | None, dev: FloatArray | None, u: FloatArray
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        """One ``dt`` of every run: the array step, or for a single run the same step on floats (:mod:`plants.fine_one`)."""
        core = self._core
        if h.shape[0] != 1:
            return core.advance(h, q, dev, u)
        one = self._one
        if one is None or one[0] is not core:  # built, or faults changed the core
            one = self._one = (core, OneRun(core))
        return one[1].advance(h, q, dev, u)

    def run(self, inputs: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Advance through ``inputs`` (T, B, 2); return true and measured levels after each step, (T, B, 4) each.

        Call repeatedly to generate long records in chunks (the state and the noise
        counter carry over).
        """
        h = self._levels()
        b = h.shape[0]
        arr = np.asarray(inputs, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[1:] != (b, 2) or arr.shape[0] == 0:
            raise DimensionError(f"inputs: expected shape (T, {b}, 2) of pump commands in m³/h, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise NotFiniteError("inputs: expected finite pump commands, got NaN or inf")
        arr = np.clip(arr, self._core.u_lo, self._core.u_hi)
        out = np.empty((arr.shape[0], b, 4))
        core, q, dev = self._core, self._q, self._e
        for t in range(arr.shape[0]):
            h, q, dev = self._step(h, q, dev, arr[t])
            out[t] = h
        self._h, self._q, self._e, self._u = h, q, dev, arr[-1]
        samples = np.arange(self._k + 1, self._k + 1 + arr.shape[0], dtype=np.uint64)
        self._k += arr.shape[0]
        return out, core.readings(out, self._base, samples)

    def true_state(self) -> FloatArray:
        """True levels now (B, 4), m (a copy)."""
        return self._levels().copy()

    def measure(self) -> FloatArray:
        """Sensor readings now (B, 4), m; the same value however often it is called."""
        h = self._levels()
        return self._core.readings(h[None], self._base, np.array([self._k], dtype=np.uint64))[0]

    def full_state(self) -> FineState:
        """Levels, outlet flows and pump flows now (leading axis: runs)."""
        h = self._levels()
        outlet, pump = self._core.flows(h, self._q, self._e, self._u)
        return FineState(levels=h.copy(), outlet_flows=outlet, pump_flows=pump, time=self._k * self.dt, sample=self._k)

    def derivatives(
        self, levels: ArrayLike, outlet_flows: ArrayLike | None, pump_flows: ArrayLike | None, u: ArrayLike
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        """Continuous-time ``(dh/dt, dQ/dt, dq/dt)`` of the same ODE in its original variables.

        For reference integrators.  ``outlet_flows`` (m³/s) is given exactly when
        ``outlet_inertia`` is on, ``pump_flows`` (m³/h) exactly when ``pump_lag`` is on; the
        matching derivative is None otherwise.
        """
        h = _as_batch("levels", levels, 4, "levels in m")
        b = h.shape[0]
        ua = np.clip(_as_batch("u", u, 2, "pump commands in m³/h", b), self._core.u_lo, self._core.u_hi)
        if (outlet_flows is None) == self.effects.outlet_inertia:
            raise ConfigurationError("outlet_flows: give them exactly when outlet_inertia is on")
        if (pump_flows is None) == self.effects.pump_lag:
            raise ConfigurationError("pump_flows: give them exactly when pump_lag is on")
        qo = None if outlet_flows is None else _as_batch("outlet_flows", outlet_flows, 4, "outlet flows in m³/s", b)
        qp = None if pump_flows is None else _as_batch("pump_flows", pump_flows, 2, "pump flows in m³/h", b)
        return self._core.derivatives(h, qo, qp, ua)


def simulate_batch(
    params: FineParameters | None,
    effects: FineEffects | None,
    x0: ArrayLike,
    inputs: ArrayLike,
    seed: int | Sequence[int] | None = None,
    *,
    dt: float = 5.0,
    substeps: int = 4,
) -> tuple[FloatArray, FloatArray]:
    """Simulate ``B`` runs from ``x0`` (B, 4) under ``inputs`` (T, B, 2).

    Returns
    -------
    true_levels, measured : ndarray, shape (T+1, B, 4)
        Levels at the sample times (row 0: ``x0``) and what the sensors read.  For records
        too long to hold, use :class:`BatchSimulator` and :meth:`BatchSimulator.run` in chunks.
    """
    sim = BatchSimulator(params, effects, dt=dt, substeps=substeps)
    sim.reset(x0, seed=seed)
    first_true, first_meas = sim.true_state(), sim.measure()
    true, meas = sim.run(inputs)
    return np.concatenate([first_true[None], true]), np.concatenate([first_meas[None], meas])


class FinePlant:
    """The fine-scale quadruple tank as a :class:`convexmpc.model.protocol.Plant` (a ``B = 1`` :class:`BatchSimulator`).

    Parameters
    ----------
    params, effects, dt, substeps
        As for :class:`BatchSimulator` (default effects: everything physical on, exact
        sensors, as the paper's simulated plant).

    Examples
    --------
    >>> plant = FinePlant()
    >>> plant.reset(np.array([0.6, 0.6, 0.6, 0.6]), seed=0)
    >>> plant.advance(np.array([1.6, 2.0]))
    >>> plant.true_state().shape
    (4,)
    """

    nx = 4
    nu = 2

    def __init__(
        self, params: FineParameters | None = None, effects: FineEffects | None = None, *, dt: float = 5.0, substeps: int = 4
    ) -> None:
        self._sim = BatchSimulator(params, effects, dt=dt, substeps=substeps)
        self.torricelli = QuadrupleTank(self._sim.params.tank, dt=self._sim.dt, substeps=self._sim.substeps)

    params = property(lambda self: self._sim.params, doc="Physical parameters.")
    effects = property(lambda self: self._sim.effects, doc="Effect switches.")
    dt = property(lambda self: self._sim.dt, doc="Sampling period, s.")
    substeps = property(lambda self: self._sim.substeps, doc="Integration sub-intervals per dt.")
    seed = property(lambda self: self._sim.seed, doc="Noise seed of the last reset.")
    x_min = property(lambda self: self.torricelli.x_min, doc="Lower level bounds (m), Table 1.")
    x_max = property(lambda self: self.torricelli.x_max, doc="Upper level bounds (m), Table 1.")
    u_min = property(lambda self: self.torricelli.u_min, doc="Lower command bounds (m³/h), Table 1.")
    u_max = property(lambda self: self.torricelli.u_max, doc="Upper command bounds (m³/h), Table 1.")
    nominal_state = property(lambda self: self.torricelli.nominal_state, doc="The paper's nominal point h0, m.")

    def steady_state(self, h1: float, h2: float, *, check_bounds: bool = True) -> tuple[FloatArray, FloatArray]:
        """Torricelli static model (paper Table 3), so ``paper_schedule(plant)`` works."""
        return self.torricelli.steady_state(h1, h2, check_bounds=check_bounds)

    def fingerprint(self) -> str:
        """Short stable hash of all parameters, effects and numerical settings (faults excluded)."""
        return self._sim.fingerprint()

    valve_splits = property(lambda self: self._sim.valve_splits, doc="Actual valve splits (gamma_a, gamma_b) now.")
    leak_areas = property(lambda self: self._sim.leak_areas, doc="Leak orifice areas of tanks 1-4 now, m².")

    def set_faults(
        self, *, valve_splits: Sequence[float | None] | None = None, leak_areas: Sequence[float] | None = None
    ) -> None:
        """Change the physical condition mid-run, keeping the state (see :meth:`BatchSimulator.set_faults`)."""
        self._sim.set_faults(valve_splits=valve_splits, leak_areas=leak_areas)

    def reset(self, x0: ArrayLike, *, seed: int | None = None) -> None:
        """Start from levels ``x0`` (4,) m with pipe and pump states steady; seed the sensor noise."""
        x = _as_vector("x0", x0, 4, "levels in m")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ConfigurationError(f"seed: expected a non-negative integer or None, got {seed!r}")
        self._sim.reset(x[None, :], seed=seed)

    def advance(self, u: ArrayLike) -> None:
        """Hold the commands ``u`` (2,) m³/h for ``dt`` seconds (saturated to the Table 1 range)."""
        self._sim.advance(_as_vector("u", u, 2, "pump commands in m³/h")[None, :])

    def true_state(self) -> FloatArray:
        """True levels now (4,), m."""
        return self._sim.true_state()[0]

    def measure(self) -> FloatArray:
        """Sensor readings now (4,), m."""
        return self._sim.measure()[0]

    def full_state(self) -> FineState:
        """Levels, outlet flows and pump flows now (single-run arrays)."""
        s = self._sim.full_state()
        return FineState(s.levels[0], s.outlet_flows[0], s.pump_flows[0], s.time, s.sample)
