r"""The mismatch dial: one scalar ``alpha`` from the Torricelli model's steady states to the full rig.

The fine plant (:mod:`plants.fine_tank`) departs from the Torricelli model in two ways:
*dynamically* (pump lag, outlet-pipe inertia, the overflow weir at the top of each tank:
they shape transients and the limits, not the steady state inside the bounds) and
*statically* (its steady-state map ``u -> h`` differs).  The dial keeps every dynamic effect
as it is and scales each static departure linearly in ``alpha``:

========================= ====================================================== =====================================
static departure          scaled quantity (value at the rig, ``alpha = 1``)       how the dial sets it
========================= ====================================================== =====================================
pump curve                head sensitivity of the delivered flow                  ``pump_shutoff_head`` = H0 / alpha
                          ``c = Qf²/H0`` (1.21 (m³/h)² per m)                     (a stiffer pump; at 0 an ideal
                                                                                  flow source: ``pump_curve`` off)
pump dead zone            thresholds (0.065, 0.08) m³/h                           ``pump_dead_zone`` x alpha
valve-split error         relative offsets (+0.02, -0.02) of gamma_a, gamma_b      ``valve_error`` x alpha
laminar outlet losses     ``r1 = 32 nu L/(g D² A)`` (the losses beyond the        ``kinematic_viscosity`` x alpha (the
                          calibrated quadratic ones), 13-21 s/m²                  one parameter that enters r1 alone;
                                                                                  L and D also set the pipe inertia)
low-level discharge       deficit ``1 - C(h) = d exp(-h/h_v)``, d = 1             ``low_level_deficit`` = alpha
========================= ====================================================== =====================================

The calibration at the nominal point h0 (:mod:`plants.fine_params`) is kept at every
``alpha``: the pump still delivers the commanded flow and each outlet passes the Torricelli
flow there (the quadratic loss ``r3`` is re-derived from the scaled ``r1``), so the dial
moves the plant away from the model everywhere but at h0, as the rig itself does.

``alpha = 1`` returns today's parameters exactly (:class:`FineParameters` ``()``: same
fingerprint, so the network identified on the rig stays valid); the fingerprint covers the
effective parameters, never ``alpha`` itself.  At ``alpha = 0`` every scaled quantity is
0: the static effects are switched off (the limit is continuous: ``c -> 0`` gives ``q = u``,
``r1 -> 0`` the Torricelli orifice, ``d -> 0`` ``C = 1``), and the plant's steady-state map is
the Torricelli model's, with pump lag, outlet inertia and overflow still on.  The
steady-state mismatch itself is not linear in ``alpha`` (the pump curve enters under a
square root); the departures' parameters are.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from convexmpc.errors import BoundsError, ConfigurationError
from plants.fine_params import FineEffects, FineParameters

__all__ = ["DYNAMIC_EFFECTS", "STATIC_EFFECTS", "check_alpha", "mismatch_effects", "mismatch_parameters", "static_departures"]

#: Effects that change the plant's steady-state map: scaled by the dial.
STATIC_EFFECTS: tuple[str, ...] = ("pump_curve", "pump_dead_zone", "valve_error", "discharge_losses", "low_level_discharge")

#: Effects the dial keeps as they are at every ``alpha`` (transients and limits only).
DYNAMIC_EFFECTS: tuple[str, ...] = ("pump_lag", "outlet_inertia", "overflow")


def check_alpha(alpha: Any) -> float:
    """``alpha`` as a float in [0, 1]; :class:`BoundsError` naming it otherwise."""
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not math.isfinite(alpha) or not 0.0 <= alpha <= 1.0:
        raise BoundsError(f"alpha: expected a mismatch in [0, 1] (0: Torricelli steady states, 1: the rig), got {alpha!r}")
    return float(alpha)


def mismatch_parameters(alpha: float, base: FineParameters | None = None) -> FineParameters:
    """The fine plant's parameters at mismatch ``alpha`` (see the module docstring).

    Parameters
    ----------
    alpha
        0 (the Torricelli steady-state map) to 1 (``base``, by default today's rig).
    base
        The rig the dial starts from (default :class:`FineParameters` ``()``).

    Returns
    -------
    FineParameters
        ``base`` itself at ``alpha = 1``; otherwise ``base`` with the static departures
        scaled by ``alpha`` (at 0 the pump curve's and the laminar loss's parameters are
        left as in ``base``: :func:`mismatch_effects` switches those effects off).

    Raises
    ------
    BoundsError
        If ``alpha`` is outside [0, 1].
    ConfigurationError
        If ``base`` is not a :class:`FineParameters`.
    """
    a = check_alpha(alpha)
    b = FineParameters() if base is None else base
    if not isinstance(b, FineParameters):
        raise ConfigurationError(f"base: expected FineParameters or None, got {type(b).__name__}")
    if a == 1.0:
        return b
    dz, err = b.pump_dead_zone, b.valve_error
    return replace(
        b,
        pump_shutoff_head=b.pump_shutoff_head / a if a > 0.0 else b.pump_shutoff_head,
        pump_dead_zone=(a * dz[0], a * dz[1]),
        valve_error=(a * err[0], a * err[1]),
        kinematic_viscosity=a * b.kinematic_viscosity if a > 0.0 else b.kinematic_viscosity,
        low_level_deficit=a * b.low_level_deficit,
    )


def mismatch_effects(alpha: float, effects: FineEffects | None = None) -> FineEffects:
    """The effect switches at mismatch ``alpha``: ``effects`` (default: noise-free), the static ones off at 0.

    Raises
    ------
    BoundsError
        If ``alpha`` is outside [0, 1].
    ConfigurationError
        If ``effects`` is not a :class:`FineEffects`.
    """
    a = check_alpha(alpha)
    eff = FineEffects.noise_free() if effects is None else effects
    if not isinstance(eff, FineEffects):
        raise ConfigurationError(f"effects: expected FineEffects or None, got {type(eff).__name__}")
    return eff.without(*STATIC_EFFECTS) if a == 0.0 else eff


def static_departures(params: FineParameters, effects: FineEffects) -> dict[str, tuple[float, ...]]:
    """The size of each static departure of a plant (0 where its effect is off): what the dial scales.

    Returns
    -------
    dict
        ``pump_curve_slope`` (``c = Qf²/H0``, (m³/h)²/m), ``pump_dead_zone`` (m³/h),
        ``valve_error`` (relative), ``laminar_resistance`` (``r1`` per outlet, s/m²),
        ``low_level_deficit`` (``d``), each as a tuple.
    """
    if not isinstance(params, FineParameters) or not isinstance(effects, FineEffects):
        raise ConfigurationError("params, effects: expected FineParameters and FineEffects")
    e = effects
    return {
        "pump_curve_slope": (params.pump_free_flow**2 / params.pump_shutoff_head if e.pump_curve else 0.0,),
        "pump_dead_zone": params.pump_dead_zone if e.pump_dead_zone else (0.0, 0.0),
        "valve_error": params.valve_error if e.valve_error else (0.0, 0.0),
        "laminar_resistance": params.laminar_resistance if e.discharge_losses else (0.0, 0.0, 0.0, 0.0),
        "low_level_deficit": (params.low_level_deficit if e.low_level_discharge else 0.0,),
    }
