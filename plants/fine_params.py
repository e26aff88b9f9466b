"""Parameters and effect switches of the fine-scale quadruple tank (:mod:`plants.fine_tank`).

:class:`FineEffects` switches each departure from the Torricelli model on or off;
:class:`FineParameters` holds the physical values, built on
:class:`plants.quadruple_tank.TankParameters` (paper Table 1) for the Torricelli part.
Both are frozen dataclasses; :func:`fingerprint_material` turns them into a canonical,
JSON-serialisable dictionary for :meth:`plants.fine_tank.FinePlant.fingerprint`.

Calibration convention
----------------------
The Table 1 numbers are what an identification of the rig at mid levels gives.  The fine
plant is therefore *calibrated* at ``calibration_levels`` (the paper's nominal point
h0 = (0.65, 0.66, 0.65, 0.66) m): there, each pump delivers the commanded flow and each
outlet passes the Torricelli flow ``a_i sqrt(2 g h_i)``.  Away from that point the
head-dependent pump curve, the laminar part of the outlet losses and the low-level
discharge make the plant depart from the Torricelli model, as a real rig departs from the
model identified on it.  The calibration is a modelling convention, not a fit to the
paper's results.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from convexmpc.errors import BoundsError, ConfigurationError
from plants.quadruple_tank import NOMINAL_LEVELS, TankParameters, _tuple

__all__ = ["FineEffects", "FineParameters", "fingerprint_material"]


@dataclass(frozen=True)
class FineEffects:
    """Which departures from the Torricelli model are switched on.

    ``FineEffects()`` and :meth:`all_on` switch everything on; :meth:`all_off` gives the
    Torricelli model exactly; :meth:`noise_free` is everything physical with exact
    measurements (the default plant of the comparison, like the paper's simulated plant).

    Attributes
    ----------
    pump_lag : bool
        Rotor and water inertia: the delivered flow follows its steady value with a first-order lag.
    pump_curve : bool
        Centrifugal pump curve: the delivered flow falls as the head it lifts against rises.
    pump_dead_zone : bool
        Commands below a small threshold leave the drive off (no flow).
    outlet_inertia : bool
        The water column in each outlet pipe has inertia (the outlet flow is a state).
    discharge_losses : bool
        Laminar (Hagen-Poiseuille) pipe friction on top of the calibrated quadratic losses.
    low_level_discharge : bool
        Reduced discharge coefficient at low levels (vortex / air entrainment).
    overflow : bool
        Weir overflow at the top of each tank; the spill returns to the sump.
    valve_error : bool
        Three-way valve splits offset from the nominal gamma_a, gamma_b.
    sensor_noise : bool
        Gaussian level-sensor noise (measurement only).
    quantisation : bool
        Level readings rounded to the sensor resolution (measurement only).
    """

    pump_lag: bool = True
    pump_curve: bool = True
    pump_dead_zone: bool = True
    outlet_inertia: bool = True
    discharge_losses: bool = True
    low_level_discharge: bool = True
    overflow: bool = True
    valve_error: bool = True
    sensor_noise: bool = True
    quantisation: bool = True

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        for f in fields(self):
            val = getattr(self, f.name)
            if not isinstance(val, (bool, np.bool_)):
                raise ConfigurationError(f"{f.name}: expected True or False, got {val!r}")
            object.__setattr__(self, f.name, bool(val))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Names of all effects, in declaration order."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def all_on(cls) -> FineEffects:
        """Every effect on."""
        return cls()

    @classmethod
    def all_off(cls) -> FineEffects:
        """Every effect off: the plant is the Torricelli model."""
        return cls(**{name: False for name in cls.names()})

    @classmethod
    def noise_free(cls) -> FineEffects:
        """Every physical effect on, exact measurements (no noise, no quantisation)."""
        return cls(sensor_noise=False, quantisation=False)

    @classmethod
    def only(cls, *names: str) -> FineEffects:
        """Only the named effects on."""
        cls._check_names(names)
        return cls(**{name: name in names for name in cls.names()})

    def without(self, *names: str) -> FineEffects:
        """A copy with the named effects off."""
        self._check_names(names)
        return replace(self, **{name: False for name in names})

    @classmethod
    def _check_names(cls, names: tuple[str, ...]) -> None:
        unknown = [n for n in names if n not in cls.names()]
        if unknown:
            raise ConfigurationError(f"names: unknown effect(s) {unknown}; expected some of {list(cls.names())}")

    @property
    def measurement_only(self) -> bool:
        """True when no physical effect is on (only noise/quantisation may be)."""
        return not any(getattr(self, n) for n in self.names() if n not in ("sensor_noise", "quantisation"))


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not math.isfinite(value) or value <= 0:
        raise BoundsError(f"{name}: expected a finite positive number, got {value!r}")
    return float(value)


def _nonneg(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not math.isfinite(value) or value < 0:
        raise BoundsError(f"{name}: expected a finite number >= 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class FineParameters:
    """Physical parameters of the fine-scale quadruple tank.

    Each value is physically plausible for a laboratory quadruple tank of the Table 1 size
    (0.06 m² tanks, 1.3-1.4 m tall, pumps up to 3-4 m³/h); none was tuned to reproduce the
    paper's results.  "Cal." marks a value at which the plant agrees with Table 1 by
    construction (see the module docstring).

    =============================== ======================== ======== ==========================================================
    Attribute                       Value                    Unit     Why plausible / source
    =============================== ======================== ======== ==========================================================
    tank                            Table 1                  --       Torricelli part: S, a_i, gamma_a/b, g, level/flow bounds
                                                                      (paper Table 1, Alvarado et al. 2011).
    pump_time_constant              2.0                      s        Lag of the delivered flow (rotor, drive ramp, water in the
                                                                      supply line) of a small pump: 1-3 s.  The paper notes
                                                                      the Torricelli model neglects pump dynamics (sec. 4.2).
    pump_shutoff_head               25.0                     m        Shutoff head H0 at full speed of a small multistage
                                                                      centrifugal pump (steep curve; a single-stage pump with a
                                                                      lower H0 would make the flow more head-sensitive).
    pump_free_flow                  5.5                      m³/h     Flow at zero head, full speed, supply-line losses folded in;
                                                                      still >= 5 m³/h at the highest lift, so the Table 1
                                                                      maxima (3.26, 4.0 m³/h) are reachable at speed <= 0.8.
    pump_dead_zone                  (0.065, 0.08)            m³/h     2 % of the Table 1 maxima: commands below leave the drive
                                                                      off; Pedroso & Batista (J. Process Control 118, 2022)
                                                                      identify a small dead zone near zero command.
    lower_inlet_elevation           0.25                     m        Pump centreline to the bottom inlets of tanks 1, 2.
    upper_inlet_elevation           1.90                     m        Pump centreline to the bottom inlets of tanks 3, 4 (above
                                                                      the lower tanks' rims: 0.25 + 1.36 + 0.10 + 0.19 m).
    calibration_levels              (0.65, 0.66, 0.65, 0.66) m        Cal.: the paper's nominal point h0 (sec. 5.2); pump
                                                                      command map and outlet losses are calibrated there.
    outlet_pipe_length              (0.5, 0.5, 0.8, 0.8)     m        Horizontal outlet runs to the outlet valve; the upper tanks'
                                                                      runs are longer.  Water-column time constant 0.05-0.1 s.
    outlet_pipe_diameter            0.020                    m        3/4-inch tube, larger than the outlet orifices
                                                                      (a_i = 0.88-1.51 cm², i.e. 10.6-13.9 mm).
    kinematic_viscosity             1.0e-6                   m²/s     Water at 20 °C; sets the laminar (Hagen-Poiseuille) loss
                                                                      of Modelica.Fluid's LaminarAndQuadraticTurbulent friction.
    vortex_submergence              0.05                     m        Scale h_v of the low-level discharge loss
                                                                      C(h) = 1 - exp(-h/h_v): -1.8 % at 0.2 m, -13.5 % at 0.1 m,
                                                                      < 0.3 % above 0.3 m.  The paper: Torricelli fails below
                                                                      0.2 m from eddy effects (sec. 4.2); order of the critical
                                                                      submergence of intake-vortex correlations (~0.05-0.1 m).
    low_level_deficit               1.0                      --       Depth d of that loss, C(h) = 1 - d exp(-h/h_v): 1 is the
                                                                      full vortex law above; the mismatch dial
                                                                      (:mod:`plants.mismatch`) scales it linearly.
    overflow_crest_length           0.08                     m        Weir perimeter of a 25 mm overflow standpipe.
    overflow_discharge_coefficient  0.62                     --       Sharp-crested weir (Rehbock-type, 0.6-0.65).
    tank_freeboard                  0.10                     m        Rim above the overflow crest (crest = Table 1 h_max: the
                                                                      overflow sets the maximum level, paper sec. 4.3).  The weir
                                                                      head at the largest possible inflow is < 0.02 m.
    valve_error                     (+0.02, -0.02)           --       Relative offsets of gamma_a, gamma_b: one coefficient of
                                                                      variation each; Pedroso & Batista (2022) report 1.5-2.5 %.
                                                                      :meth:`with_random_valve_error` draws them from a seed.
    noise_variance                  1.0e-6                   m²       sigma = 1 mm: 0.07 % of the 1.36 m span, the accuracy class
                                                                      of a hydrostatic (pressure) level transmitter.  The
                                                                      literature's 1e-5 to 1e-3 (qtp-facts) is in each paper's
                                                                      units (often cm² or V²), not m².
    quantisation_step               1.0e-3                   m        1 mm level-sensor resolution.
    =============================== ======================== ======== ==========================================================

    Raises
    ------
    BoundsError
        If a value is out of its physical range (named in the message).
    ConfigurationError
        If ``tank`` is not a :class:`TankParameters`.
    """

    tank: TankParameters = field(default_factory=TankParameters)
    pump_time_constant: float = 2.0
    pump_shutoff_head: float = 25.0
    pump_free_flow: float = 5.5
    pump_dead_zone: tuple[float, float] = (0.065, 0.08)
    lower_inlet_elevation: float = 0.25
    upper_inlet_elevation: float = 1.90
    calibration_levels: tuple[float, float, float, float] = NOMINAL_LEVELS
    outlet_pipe_length: tuple[float, float, float, float] = (0.5, 0.5, 0.8, 0.8)
    outlet_pipe_diameter: float = 0.020
    kinematic_viscosity: float = 1.0e-6
    vortex_submergence: float = 0.05
    low_level_deficit: float = 1.0
    overflow_crest_length: float = 0.08
    overflow_discharge_coefficient: float = 0.62
    tank_freeboard: float = 0.10
    valve_error: tuple[float, float] = (0.02, -0.02)
    noise_variance: float = 1.0e-6
    quantisation_step: float = 1.0e-3

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        if not isinstance(self.tank, TankParameters):
            raise ConfigurationError(f"tank: expected TankParameters, got {type(self.tank).__name__}")
        for name, n in (("pump_dead_zone", 2), ("calibration_levels", 4), ("outlet_pipe_length", 4), ("valve_error", 2)):
            object.__setattr__(self, name, _tuple(getattr(self, name), n, name))
        for name in (
            "pump_time_constant",
            "pump_shutoff_head",
            "pump_free_flow",
            "outlet_pipe_diameter",
            "kinematic_viscosity",
            "vortex_submergence",
            "overflow_crest_length",
            "overflow_discharge_coefficient",
            "tank_freeboard",
            "quantisation_step",
        ):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("lower_inlet_elevation", "upper_inlet_elevation", "noise_variance", "low_level_deficit"):
            object.__setattr__(self, name, _nonneg(name, getattr(self, name)))
        if self.low_level_deficit > 1.0:
            raise BoundsError(f"low_level_deficit: expected a depth in [0, 1], got {self.low_level_deficit!r}")
        if min(self.pump_dead_zone) < 0:
            raise BoundsError(f"pump_dead_zone: expected non-negative thresholds, got {self.pump_dead_zone}")
        if min(self.outlet_pipe_length) <= 0:
            raise BoundsError(f"outlet_pipe_length: expected positive lengths, got {self.outlet_pipe_length}")
        if any(dz >= q for dz, q in zip(self.pump_dead_zone, self.tank.q_max, strict=True)):
            raise BoundsError(f"pump_dead_zone: expected thresholds below q_max {self.tank.q_max}, got {self.pump_dead_zone}")
        if min(self.calibration_levels) <= 0:
            raise BoundsError(f"calibration_levels: expected positive levels, got {self.calibration_levels}")
        g = self.gamma
        if not all(0.0 < v < 1.0 for v in g):
            raise BoundsError(f"valve_error: gives valve splits {g}, expected both strictly inside (0, 1)")
        area = math.pi * self.outlet_pipe_diameter**2 / 4.0
        if min(self.tank.a) >= area:
            raise BoundsError(
                f"outlet_pipe_diameter: the pipe ({area:.3g} m²) must be wider than the outlet orifices "
                f"(up to {max(self.tank.a):.3g} m²)"
            )
        head = self.calibration_head(g)
        if any(h >= self.pump_shutoff_head for h in head):
            raise BoundsError(f"pump_shutoff_head: {self.pump_shutoff_head} m cannot lift the calibration heads {head} m")
        lam = self.laminar_resistance
        for i, (a, h) in enumerate(zip(self.tank.a, self.calibration_levels, strict=True)):
            q = a * math.sqrt(2.0 * self.tank.g * h)
            if lam[i] * q >= h:
                raise BoundsError(
                    f"outlet_pipe_length/outlet_pipe_diameter: laminar loss of outlet {i + 1} exceeds its calibration level {h} m"
                )
        if self.upper_inlet_elevation < self.lower_inlet_elevation:
            raise BoundsError(
                f"upper_inlet_elevation: expected >= lower_inlet_elevation ({self.lower_inlet_elevation} m), "
                f"got {self.upper_inlet_elevation}"
            )

    # -- derived quantities ------------------------------------------------------------
    @property
    def gamma(self) -> tuple[float, float]:
        """Actual valve splits ``(gamma_a, gamma_b)`` with the valve error applied."""
        ea, eb = self.valve_error
        return (self.tank.gamma_a * (1.0 + ea), self.tank.gamma_b * (1.0 + eb))

    def splits(self, valve_error: bool) -> tuple[float, float]:
        """Valve splits with (``valve_error``) or without the valve error."""
        return self.gamma if valve_error else (self.tank.gamma_a, self.tank.gamma_b)

    def pump_head_weights(self, gamma: tuple[float, float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Level weights of the two pump heads for valve splits ``gamma`` (flow-weighted mean head)."""
        ga, gb = gamma
        return ((ga, 0.0, 0.0, 1.0 - ga), (0.0, gb, 1.0 - gb, 0.0))

    def pump_head_offsets(self, gamma: tuple[float, float]) -> tuple[float, float]:
        """Flow-weighted inlet elevations of the two pump heads for valve splits ``gamma``, m."""
        lo, up = self.lower_inlet_elevation, self.upper_inlet_elevation
        return (gamma[0] * lo + (1.0 - gamma[0]) * up, gamma[1] * lo + (1.0 - gamma[1]) * up)

    def calibration_head(self, gamma: tuple[float, float]) -> tuple[float, float]:
        """Pump heads at ``calibration_levels`` for valve splits ``gamma``, m (there command = flow)."""
        w, z = self.pump_head_weights(gamma), self.pump_head_offsets(gamma)
        h = self.calibration_levels
        return (
            z[0] + sum(wi * hi for wi, hi in zip(w[0], h, strict=True)),
            z[1] + sum(wi * hi for wi, hi in zip(w[1], h, strict=True)),
        )

    @property
    def outlet_pipe_area(self) -> float:
        """Cross-section of the outlet pipes, m²."""
        return math.pi * self.outlet_pipe_diameter**2 / 4.0

    @property
    def laminar_resistance(self) -> tuple[float, float, float, float]:
        """Hagen-Poiseuille head loss per unit flow ``32 nu L / (g D² A)``, s/m²."""
        d, nu, g = self.outlet_pipe_diameter, self.kinematic_viscosity, self.tank.g
        area = self.outlet_pipe_area
        return tuple(32.0 * nu * length / (g * d * d * area) for length in self.outlet_pipe_length)  # type: ignore[return-value]

    @property
    def tank_height(self) -> tuple[float, float, float, float]:
        """Rim of each tank: overflow crest (Table 1 ``h_max``) plus freeboard, m."""
        return tuple(h + self.tank_freeboard for h in self.tank.h_max)  # type: ignore[return-value]

    @property
    def noise_std(self) -> float:
        """Standard deviation of the sensor noise, m."""
        return math.sqrt(self.noise_variance)

    @classmethod
    def with_random_valve_error(cls, seed: int, cv: float = 0.02, **kwargs: Any) -> FineParameters:
        """Parameters whose relative valve errors are drawn ``N(0, cv²)`` from ``seed``.

        Parameters
        ----------
        seed
            Seed of :func:`numpy.random.default_rng`; the same seed gives the same plant.
        cv
            Coefficient of variation of the splits (Pedroso & Batista 2022: 0.015-0.025).
        **kwargs
            Other fields of :class:`FineParameters`.
        """
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigurationError(f"seed: expected a non-negative integer, got {seed!r}")
        cv = _nonneg("cv", cv)
        err = np.random.default_rng(int(seed)).normal(0.0, cv, size=2)
        return cls(valve_error=(float(err[0]), float(err[1])), **kwargs)


#: Parameters added after the first shipped network, with the value that reproduces the
#: plant as it was before them: at that value they are left out of the fingerprint, so the
#: fingerprints of earlier plants (and the networks whose cards hold them) stay valid.
LATER_PARAMETERS: dict[str, float] = {"low_level_deficit": 1.0}


def fingerprint_material(params: FineParameters, effects: FineEffects, **numerics: Any) -> dict[str, Any]:
    """Canonical dictionary of everything that determines the plant's output.

    Floats are written with ``repr`` (exact round trip), so equal parameters give equal
    material and any change gives a different one.  A parameter of
    :data:`LATER_PARAMETERS` at its neutral value is left out (it does not change the plant).
    """

    def canon(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: canon(v) for k, v in sorted(value.items())}
        if isinstance(value, (list, tuple)):
            return [canon(v) for v in value]
        if isinstance(value, float):
            return repr(value)
        return value

    return {
        "model": "plants.fine_tank/1",
        "params": canon({k: v for k, v in asdict(params).items() if LATER_PARAMETERS.get(k) != v}),
        "effects": canon(asdict(effects)),
        "numerics": canon(dict(numerics)),
    }
