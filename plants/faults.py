"""Faults of the quadruple-tank rig, applied to a running plant at their times.

Five kinds of fault, each a small frozen dataclass active over ``[start, stop)`` seconds
(``stop`` defaults to never).  Tanks, pumps, valves and sensors are numbered from 1, as in
the paper (pump 1 gives ``qa``, valve 1 splits it between tanks 1 and 4):

- :class:`PumpFault`: pump ``pump`` receives ``gain`` times the commanded flow (a worn or
  failing pump, a drive limiting its speed; ``gain = 0``: the pump is dead).  On the
  Torricelli plant the delivered flow is exactly ``gain`` times the command; on the fine
  plant the pump curve acts on the reduced command.
- :class:`StuckValve`: valve ``valve`` stays at split ``gamma`` whatever it was set to.
- :class:`Leak`: an orifice of ``area`` at the bottom of tank ``tank`` drains
  ``area sqrt(2 g h)`` to the sump (any tank, upper ones included).
- :class:`NoiseBurst`: Gaussian noise of standard deviation ``sigma`` on the readings.
- :class:`SensorDropout`: the listed sensors read NaN.

:class:`FaultyPlant` wraps a :class:`convexmpc.model.protocol.Plant` (or a model) and applies them:
pump and sensor faults in the wrapper, valve and leak faults through the plant's
``set_faults`` (:meth:`plants.fine_tank.FinePlant.set_faults`), which keeps the plant's state.
A fault takes effect at the first sample time at or after its ``start``: the input held
over ``[t_k, t_k + dt)`` sees the faults active at ``t_k``; the reading at ``t_k`` sees
the sensor faults active at ``t_k``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import BoundsError, ConfigurationError
from convexmpc.model.protocol import ModelPlant, Plant

__all__ = ["MAX_LEAK_AREA", "Fault", "FaultyPlant", "Leak", "NoiseBurst", "PumpFault", "SensorDropout", "StuckValve"]

FloatArray = NDArray[np.float64]

#: Largest leak orifice accepted, m² (a 16 mm hole, larger than every Table 1 outlet): beyond
#: it the tank is burst rather than leaking and the plants' integration step is not meant for it.
MAX_LEAK_AREA = 2.0e-4


def _index(name: str, value: Any, upper: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= upper:
        raise ConfigurationError(f"{name}: expected an integer from 1 to {upper}, got {value!r}")
    return int(value)


def _number(name: str, value: Any, lower: float, upper: float, what: str) -> float:
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.floating)) and math.isfinite(value)
    if not ok or not lower <= value <= upper:
        raise BoundsError(f"{name}: expected {what}, got {value!r}")
    return float(value)


def _seed(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ConfigurationError(f"{name}: expected a non-negative integer, got {value!r}")
    return int(value)


def _window(start: Any, stop: Any) -> tuple[float, float]:
    start = _number("start", start, 0.0, math.inf, "a finite time >= 0 s")
    ok = not isinstance(stop, bool) and isinstance(stop, (int, float, np.floating)) and not math.isnan(stop)
    if not ok or not stop > start:
        raise BoundsError(f"stop: expected a time after start ({start} s) or inf, got {stop!r}")
    return start, float(stop)


def _span(start: float, stop: float) -> str:
    return f"from {start:g} s" if math.isinf(stop) else f"{start:g}-{stop:g} s"


class _Timed:
    """Activity window ``[start, stop)`` shared by every fault."""

    start: float
    stop: float

    def active(self, t: float) -> bool:
        """True when the fault acts at time ``t`` (seconds since the reset)."""
        return self.start <= t + 1e-9 and t + 1e-9 < self.stop


@dataclass(frozen=True)
class PumpFault(_Timed):
    """Pump ``pump`` (1 or 2) receives ``gain`` (0..1) times the commanded flow over ``[start, stop)``."""

    pump: int
    gain: float
    start: float
    stop: float = math.inf

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        object.__setattr__(self, "pump", _index("pump", self.pump, 2))
        object.__setattr__(self, "gain", _number("gain", self.gain, 0.0, 1.0, "a flow gain in [0, 1]"))
        object.__setattr__(self, "start", _window(self.start, self.stop)[0])

    def describe(self) -> str:
        """One line for tables."""
        what = "delivers nothing" if self.gain == 0 else f"at {self.gain:.0%} gain"
        return f"pump {self.pump} {what}, {_span(self.start, self.stop)}"


@dataclass(frozen=True)
class StuckValve(_Timed):
    """Valve ``valve`` (1: pump 1 to tank 1, 2: pump 2 to tank 2) stuck at split ``gamma`` (0..1)."""

    valve: int
    gamma: float
    start: float
    stop: float = math.inf

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        object.__setattr__(self, "valve", _index("valve", self.valve, 2))
        object.__setattr__(self, "gamma", _number("gamma", self.gamma, 0.0, 1.0, "a valve split in [0, 1]"))
        object.__setattr__(self, "start", _window(self.start, self.stop)[0])

    def describe(self) -> str:
        """One line for tables."""
        return f"valve {self.valve} stuck at gamma = {self.gamma:g}, {_span(self.start, self.stop)}"


@dataclass(frozen=True)
class Leak(_Timed):
    """An orifice of ``area`` m² (0 < area <= :data:`MAX_LEAK_AREA`) at the bottom of tank ``tank`` (1-4)."""

    tank: int
    area: float
    start: float
    stop: float = math.inf

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        object.__setattr__(self, "tank", _index("tank", self.tank, 4))
        area = _number("area", self.area, 0.0, MAX_LEAK_AREA, f"a leak area in (0, {MAX_LEAK_AREA:g}] m²")
        if area == 0.0:
            raise BoundsError(f"area: expected a leak area in (0, {MAX_LEAK_AREA:g}] m², got 0")
        object.__setattr__(self, "area", area)
        object.__setattr__(self, "start", _window(self.start, self.stop)[0])

    def describe(self) -> str:
        """One line for tables."""
        diameter_mm = 2e3 * math.sqrt(self.area / math.pi)
        return f"leak of {self.area:.3g} m² (a {diameter_mm:.1f} mm hole) in tank {self.tank}, {_span(self.start, self.stop)}"


@dataclass(frozen=True)
class NoiseBurst(_Timed):
    """Gaussian noise of standard deviation ``sigma`` (m, > 0) on ``sensors`` (all if empty) over ``[start, stop)``."""

    sigma: float
    start: float
    stop: float
    sensors: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        sigma = _number("sigma", self.sigma, 0.0, 1.0, "a standard deviation in (0, 1] m")
        if sigma == 0.0:
            raise BoundsError("sigma: expected a standard deviation in (0, 1] m, got 0")
        object.__setattr__(self, "sigma", sigma)
        object.__setattr__(self, "sensors", _sensors(self.sensors, allow_empty=True))
        object.__setattr__(self, "start", _window(self.start, self.stop)[0])

    def describe(self) -> str:
        """One line for tables."""
        which = "every sensor" if not self.sensors else "sensors " + ", ".join(map(str, self.sensors))
        return f"noise sigma = {self.sigma * 1e3:g} mm on {which}, {_span(self.start, self.stop)}"


@dataclass(frozen=True)
class SensorDropout(_Timed):
    """The level sensors ``sensors`` (1-based, at least one) read NaN over ``[start, stop)``."""

    sensors: tuple[int, ...]
    start: float
    stop: float

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        object.__setattr__(self, "sensors", _sensors(self.sensors, allow_empty=False))
        object.__setattr__(self, "start", _window(self.start, self.stop)[0])

    def describe(self) -> str:
        """One line for tables."""
        return f"sensor{'s' if len(self.sensors) > 1 else ''} {', '.join(map(str, self.sensors))} read NaN, " + _span(
            self.start, self.stop
        )


def _sensors(value: Any, *, allow_empty: bool) -> tuple[int, ...]:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        value = (value,)
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise ConfigurationError(f"sensors: expected a tuple of sensor numbers (1-4), got {value!r}")
    out = tuple(sorted({_index("sensors", v, 4) for v in value}))
    if not out and not allow_empty:
        raise ConfigurationError("sensors: expected at least one sensor number (1-4), got none")
    return out


#: Any of the five fault kinds.
Fault = PumpFault | StuckValve | Leak | NoiseBurst | SensorDropout
_KINDS = (PumpFault, StuckValve, Leak, NoiseBurst, SensorDropout)


class FaultyPlant:
    """A plant with faults applied at their times (see the module docstring).

    Parameters
    ----------
    plant
        A :class:`convexmpc.model.protocol.Plant` (the fine-scale tank, ...) or a model, which is
        wrapped in :class:`convexmpc.model.protocol.ModelPlant`.  Valve and leak faults need a plant
        with ``set_faults`` (:class:`plants.FinePlant`; ``FinePlant(effects=FineEffects.all_off())``
        is the Torricelli model).
    faults
        The faults; several may act at once (pump gains multiply, leak areas add, noise
        variances add, dropouts combine; of two stuck positions of one valve the later-starting wins).
    noise_seed
        Extra key of the noise bursts' generator (the reset's ``seed`` is the other).

    Raises
    ------
    ConfigurationError
        If a fault is not one of the five kinds, names a pump/sensor the plant lacks, or
        needs ``set_faults`` the plant does not have.

    Notes
    -----
    A noise-burst reading depends only on the seed and the sample index, so ``measure``
    returns the same value however often it is called between two ``advance`` calls.
    """

    def __init__(self, plant: object, faults: Sequence[Fault] = (), *, noise_seed: int = 0) -> None:
        sim: Plant = plant if hasattr(plant, "advance") else ModelPlant(plant)  # type: ignore[assignment,arg-type]
        self.plant = sim
        self.faults: tuple[Fault, ...] = tuple(faults)
        self._noise_seed = _seed("noise_seed", noise_seed)
        nx, nu = int(sim.nx), int(sim.nu)
        for i, f in enumerate(self.faults):
            if not isinstance(f, _KINDS):
                raise ConfigurationError(
                    f"faults[{i}]: expected a PumpFault, StuckValve, Leak, NoiseBurst or SensorDropout, got {f!r}"
                )
            if isinstance(f, PumpFault) and f.pump > nu:
                raise ConfigurationError(f"faults[{i}]: pump {f.pump} does not exist (the plant has {nu} inputs)")
            if isinstance(f, (NoiseBurst, SensorDropout)) and any(s > nx for s in f.sensors):
                raise ConfigurationError(f"faults[{i}]: sensors {f.sensors} do not exist (the plant has {nx} sensors)")
            if isinstance(f, (StuckValve, Leak)) and not hasattr(sim, "set_faults"):
                raise ConfigurationError(
                    f"faults[{i}]: a {type(f).__name__} needs a plant with set_faults (plants.FinePlant; "
                    f"FinePlant(effects=FineEffects.all_off()) is the Torricelli model), got {type(sim).__name__}"
                )
        self._physical = any(isinstance(f, (StuckValve, Leak)) for f in self.faults)
        self._k = 0
        self._seed = 0
        self._condition: tuple[tuple[float | None, ...], tuple[float, ...]] | None = None

    # -- the Plant protocol ---------------------------------------------------------------
    nx = property(lambda self: int(self.plant.nx), doc="Number of measured states.")
    nu = property(lambda self: int(self.plant.nu), doc="Number of inputs.")
    dt = property(lambda self: float(self.plant.dt), doc="Time advanced by advance, s.")
    x_min = property(lambda self: self.plant.x_min, doc="The inner plant's lower state bounds.")
    x_max = property(lambda self: self.plant.x_max, doc="The inner plant's upper state bounds.")
    u_min = property(lambda self: self.plant.u_min, doc="The inner plant's lower input bounds.")
    u_max = property(lambda self: self.plant.u_max, doc="The inner plant's upper input bounds.")

    @property
    def time(self) -> float:
        """Seconds since the reset."""
        return self._k * self.dt

    def steady_state(self, h1: float, h2: float, **kwargs: Any) -> tuple[FloatArray, FloatArray]:
        """The inner plant's static model (so ``paper_schedule(plant)`` works)."""
        steady = getattr(self.plant, "steady_state", None)
        if steady is None:
            raise ConfigurationError(f"plant: {type(self.plant).__name__} has no steady_state(h1, h2)")
        x, u = steady(h1, h2, **kwargs)
        return x, u

    def reset(self, x0: ArrayLike, *, seed: int | None = None) -> None:
        """Remove the plant-side faults, reset the inner plant, restart the fault clock; seed the noise."""
        if self._physical:
            self.plant.set_faults()  # type: ignore[attr-defined]
        self._condition = None
        self.plant.reset(np.asarray(x0, dtype=np.float64), seed=seed)
        self._seed = int(np.random.SeedSequence().entropy) if seed is None else _seed("seed", seed)  # type: ignore[arg-type]
        self._k = 0

    def pump_gains(self, t: float | None = None) -> FloatArray:
        """Gain of each pump at time ``t`` (default: now)."""
        t = self.time if t is None else t
        gains = np.ones(self.nu)
        for f in self.faults:
            if isinstance(f, PumpFault) and f.active(t):
                gains[f.pump - 1] *= f.gain
        return gains

    def advance(self, u: ArrayLike) -> None:
        """Hold the command ``u`` for ``dt``: the plant receives it scaled by the pump gains."""
        t = self.time
        if self._physical:
            self._apply_condition(t)
        gains = self.pump_gains(t)
        ua = np.asarray(u, dtype=np.float64)
        self.plant.advance(ua * gains if (gains != 1.0).any() else ua)
        self._k += 1

    def _apply_condition(self, t: float) -> None:
        splits: list[float | None] = [None, None]
        started = [-math.inf, -math.inf]
        leaks = [0.0, 0.0, 0.0, 0.0]
        for f in self.faults:
            if isinstance(f, StuckValve) and f.active(t) and f.start >= started[f.valve - 1]:
                splits[f.valve - 1], started[f.valve - 1] = f.gamma, f.start
            elif isinstance(f, Leak) and f.active(t):
                leaks[f.tank - 1] += f.area
        condition = (tuple(splits), tuple(leaks))
        if condition != self._condition:
            self.plant.set_faults(valve_splits=splits, leak_areas=leaks)  # type: ignore[attr-defined]
            self._condition = condition

    def true_state(self) -> FloatArray:
        """The inner plant's true levels now."""
        return np.asarray(self.plant.true_state(), dtype=np.float64)

    def measure(self) -> FloatArray:
        """The inner plant's readings with the active noise bursts added and dropped-out sensors NaN."""
        y = np.array(self.plant.measure(), dtype=np.float64)
        t = self.time
        var = np.zeros(self.nx)
        for f in self.faults:
            if isinstance(f, NoiseBurst) and f.active(t):
                idx = [s - 1 for s in f.sensors] if f.sensors else slice(None)
                var[idx] += f.sigma**2
        if var.any():
            rng = np.random.default_rng([self._seed, self._noise_seed, self._k])
            y = y + np.sqrt(var) * rng.standard_normal(self.nx)
        for f in self.faults:
            if isinstance(f, SensorDropout) and f.active(t):
                y[[s - 1 for s in f.sensors]] = np.nan
        return y
