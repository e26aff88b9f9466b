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
  ``low_level_discharge``: ``C(h) = 1 - exp(-|h|/h_v)`` (vortex, air entrainment; else 1).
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

One implementation serves everything: :class:`BatchSimulator` advances ``B`` runs as
arrays; :func:`simulate_batch` wraps it; :class:`FinePlant` is a ``B = 1`` simulator
behind the :class:`plants.protocol.Plant` protocol.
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
from plants.fine_params import FineEffects, FineParameters, fingerprint_material
from plants.quadruple_tank import QuadrupleTank

__all__ = ["BatchSimulator", "FinePlant", "FineState", "simulate_batch"]

FloatArray = NDArray[np.float64]
U64 = NDArray[np.uint64]

_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_GOLDEN, _C_SENSOR, _C_SAMPLE = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xD1B54A32D192ED03), np.uint64(0x8CB92BA72F3D8DD7)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_CV_EPS = 1e-12  # added to C(h)² so the outlet balance never divides by zero
_H_BLEND = 0.01  # m: below ~this level the pipe-deviation variable fades into the plain outlet flow
_SIGMA_ONE = 40.0 * _H_BLEND  # above this level 1 - exp(-h/_H_BLEND) is 1.0 in float64


def _mix64(x: U64) -> U64:
    """SplitMix64 finaliser (bijective, avalanching) on a uint64 array (wraps silently)."""
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


def _stream_keys(seed: int | Sequence[int] | None, batch: int) -> tuple[U64, int | list[int]]:
    """Per-run 64-bit noise keys: an int seeds runs ``0..B-1``; a sequence gives run ``b`` seed ``s_b``."""
    if seed is None:
        seed = int(np.random.SeedSequence().entropy) & (2**64 - 1)  # type: ignore[arg-type]
    used: int | list[int]
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if seed < 0:
            raise ConfigurationError(f"seed: expected a non-negative integer, got {seed}")
        seeds, runs, used = np.full(batch, int(seed) % 2**64, dtype=np.uint64), np.arange(batch, dtype=np.uint64), int(seed)
    else:
        vals = list(seed)  # type: ignore[arg-type]
        if len(vals) != batch or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0 for v in vals):
            raise ConfigurationError(f"seed: expected an int or {batch} non-negative ints (one per run), got {seed!r}")
        seeds = np.array([int(v) % 2**64 for v in vals], dtype=np.uint64)
        runs, used = np.zeros(batch, np.uint64), [int(v) for v in vals]
    keys = _mix64(seeds ^ _mix64(runs * _C_SAMPLE + _GOLDEN))
    return _mix64(keys[:, None] + np.arange(4, dtype=np.uint64)[None, :] * _C_SENSOR), used


def _std_normal(base: U64, samples: U64) -> FloatArray:
    """Standard normals for sample indices ``samples`` (T,) and keys ``base`` (B, 4): shape (T, B, 4)."""
    z1 = _mix64(base[None, :, :] + (samples * _C_SAMPLE)[:, None, None])
    z2 = _mix64(z1 ^ _GOLDEN)
    u1 = ((z1 >> _S11).astype(np.float64) + 1.0) * 2.0**-53  # (0, 1]
    u2 = (z2 >> _S11).astype(np.float64) * (2.0 * math.pi * 2.0**-53)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(u2)


def _ro(arr: ArrayLike) -> FloatArray:
    out = np.array(arr, dtype=np.float64)
    out.flags.writeable = False
    return out


def _etd_weights(z: float, d: float) -> tuple[float, ...]:
    """Cox-Matthews ETDRK4 weights ``(e^{z/2}, (e^{z/2}-1)/L, e^z, f1, 2 f2, f3)`` for ``z = L d``.

    ``f1 = d (phi1 - 3 phi2 + 4 phi3)``, ``f2 = d (phi2 - 2 phi3)``, ``f3 = d (4 phi3 - phi2)``
    with ``phi_k(z) = sum_n z^n / (n + k)!`` (series for ``|z| < 0.1``, closed form above).
    At ``z = 0`` they are the classical RK4 weights ``(1, d/2, 1, d/6, d/3, d/6)``.
    """

    def phis(x: float) -> tuple[float, float, float]:
        if abs(x) >= 0.1:
            ex = math.exp(x)
            return (ex - 1.0) / x, (ex - 1.0 - x) / x**2, (ex - 1.0 - x - 0.5 * x * x) / x**3
        out = []
        for k in (1, 2, 3):
            out.append(sum(x**n / math.factorial(n + k) for n in range(12)))
        return out[0], out[1], out[2]

    p1, p2, p3 = phis(z)
    f1, f2x2, f3 = d * (p1 - 3.0 * p2 + 4.0 * p3), 2.0 * d * (p2 - 2.0 * p3), d * (4.0 * p3 - p2)
    return math.exp(0.5 * z), 0.5 * d * phis(0.5 * z)[0], math.exp(z), f1, f2x2, f3


def _etd_closed(z: FloatArray, d: float) -> tuple[FloatArray, ...]:
    """The weights of :func:`_etd_weights` elementwise in closed form, for arrays ``z <= -0.1``."""
    e2 = np.exp(0.5 * z)
    ee = e2 * e2
    dz3 = d / (z * z * z)
    return (
        e2,
        d * (e2 - 1.0) / z,
        ee,
        dz3 * (-4.0 - z + ee * (4.0 + z * (z - 3.0))),
        (dz3 + dz3) * (2.0 + z + ee * (z - 2.0)),
        dz3 * (-4.0 - z * (3.0 + z) + ee * (4.0 - z)),
    )


class _Core:
    """Coefficients and the numerical step shared by every simulator (see the module docstring).

    Per-tank constants are stored with shape (1, 4) and per-pump ones with (1, 2): for a
    single run every elementwise operation then works on equal shapes (numpy's fast path).
    """

    def __init__(self, params: FineParameters, effects: FineEffects, dt: float, substeps: int) -> None:
        p, e, t = params, effects, params.tank
        self.params, self.effects, self.dt, self.substeps = p, e, dt, substeps
        self.sub = d = dt / substeps
        ga, gb = p.splits(e.valve_error)
        s = t.S
        row4, row2 = (
            (lambda v: _ro(np.broadcast_to(np.asarray(v, dtype=np.float64), (1, 4)))),
            (lambda v: _ro(np.broadcast_to(np.asarray(v, dtype=np.float64), (1, 2)))),
        )
        self.bq = _ro(np.array([[ga, 0.0, 0.0, 1.0 - ga], [0.0, gb, 1.0 - gb, 0.0]]) / (3600.0 * s))
        routing = np.array([[-1.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, -1.0]])
        self.mo = _ro(routing.T / s)  # outlet flows (m³/s) -> level rates, as QuadrupleTank._mt
        self.k = row4(np.array(t.a) * math.sqrt(2.0 * t.g))
        self.h_reg = t.h_reg
        # pumps: the target flow is sqrt(max(w - c H, 0)), w = u² + c H_c with the drive on, else 0
        c = p.pump_free_flow**2 / p.pump_shutoff_head
        gamma = (ga, gb)
        self.c_hcal = row2(c * np.array(p.calibration_head(gamma)))
        self.c_w = _ro(c * np.array(p.pump_head_weights(gamma)).T)  # (4, 2)
        self.c_z = row2(c * np.array(p.pump_head_offsets(gamma)))
        self.dz = row2(p.pump_dead_zone if e.pump_dead_zone else (0.0, 0.0))
        self.u_lo, self.u_hi = _ro(t.q_min), _ro(t.q_max)
        self.inv_tau = row2(1.0 / p.pump_time_constant)
        self.etd_q = tuple(row2(w) for w in _etd_weights(-d / p.pump_time_constant, d))
        # outlets
        self.alpha = row4(t.g * p.outlet_pipe_area / np.array(p.outlet_pipe_length))
        r1 = np.array(p.laminar_resistance) if e.discharge_losses else np.zeros(4)
        hc = np.array(p.calibration_levels)
        qc = np.array(t.a) * np.sqrt(2.0 * t.g * hc)
        self.r1, self.r1sq = row4(r1), row4(r1 * r1)
        self.r3 = row4((hc - r1 * qc) / qc**2)  # = 1/(2 g a²) without the laminar loss
        self.inv_hv, self.dlog = row4(-1.0 / p.vortex_submergence), row4(2.0 / p.vortex_submergence)
        self.one, self.eps = row4(1.0), row4(_CV_EPS)
        self.crest, self.crest_min = row4(t.h_max), min(t.h_max)
        self.kw = row4(p.overflow_discharge_coefficient * (2.0 / 3.0) * math.sqrt(2.0 * t.g) * p.overflow_crest_length / s)
        self.inv_hs, self.hs_inv = row4(-1.0 / _H_BLEND), row4(1.0 / _H_BLEND)
        self.lam_floor = row4(0.1 / d)  # keeps z = -lam d <= -0.1: closed-form ETD weights
        self.half_d, self.full_d, self.sixth_d = row4(0.5 * d), row4(d), row4(d / 6.0)
        nominal = np.array([[t.gamma_a, 0.0], [0.0, t.gamma_b], [0.0, 1.0 - t.gamma_b], [1.0 - t.gamma_a, 0.0]]) / (3600.0 * s)
        self.pinv = _ro(np.linalg.pinv(nominal).T)
        self.sigma = p.noise_std

    # -- outlets -----------------------------------------------------------------------
    def phi(self, h: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Regularised sqrt(h) and its derivative, exactly as :class:`QuadrupleTank` computes them."""
        eps = self.h_reg
        if h.min() >= eps:
            root = np.sqrt(h)
            return root, 0.5 / root
        root = np.sqrt(np.maximum(h, eps))
        phi = np.where(h >= eps, root, np.where(h >= 0.0, h * (3.0 * eps - h) / (2.0 * eps**1.5), 1.5 * h / math.sqrt(eps)))
        dphi = np.where(h >= eps, 0.5 / root, np.where(h >= 0.0, (3.0 * eps - 2.0 * h) / (2.0 * eps**1.5), 1.5 / math.sqrt(eps)))
        return phi, dphi

    def outflow(self, h: FloatArray, slope: bool = False) -> tuple[FloatArray, FloatArray | None, FloatArray]:
        """Quasi-steady outlet flows ``Q*(h)`` (m³/s), optionally ``dQ*/dh``, and ``r3/C(h)²``.

        ``Q*`` solves ``h = r1 Q + r3 Q|Q| / C(h)²`` (the Torricelli ``C k phi(h)`` without
        the laminar term); ``C(h) = 1 - exp(-|h|/h_v)`` with ``low_level_discharge``, else 1.
        """
        e = self.effects
        ah = np.abs(h)
        if e.low_level_discharge:
            ex = np.exp(ah * self.inv_hv)
            cv = self.one - ex
            cv2 = cv * cv + self.eps
            r3 = self.r3 / cv2
        else:
            r3 = self.r3
        if not e.discharge_losses:
            root, droot = self.phi(h)
            qs = root * self.k
            if not e.low_level_discharge:
                return qs, (droot * self.k if slope else None), r3
            ds = (droot * self.k) * cv + qs * ((np.sign(h) * ex) * self.dlog * 0.5) if slope else None
            return qs * cv, ds, r3
        qs = (h + h) / (self.r1 + np.sqrt(self.r1sq + (r3 + r3) * (ah + ah)))
        if not slope:
            return qs, None, r3
        aq = np.abs(qs)
        den = self.r1 + (r3 + r3) * aq
        if not e.low_level_discharge:
            return qs, self.one / den, r3
        # d/dh of C² divided by C² is 2 C'/C with C' = sign(h) ex / h_v; and sign(h)(h - r1 Q) = |h| - r1 |Q|
        num = self.one + (self.dlog * (cv * ex / cv2)) * (ah - self.r1 * aq)
        return qs, num / den, r3

    def pipe_rate(self, h: FloatArray, q: FloatArray, r3: FloatArray) -> FloatArray:
        """``dQ/dt`` of the outlet water columns, m³/s²."""
        loss = r3 * (q * np.abs(q))
        if self.effects.discharge_losses:
            loss = loss + self.r1 * q
        return self.alpha * (h - loss)

    # -- pumps -------------------------------------------------------------------------
    def pump_input(self, u: FloatArray) -> FloatArray:
        """Per-``dt`` pump term: ``w - c z`` (pump curve), the commanded flow (lag) or its level rate."""
        e = self.effects
        if e.pump_curve:
            return np.where(u > self.dz, u * u + self.c_hcal, 0.0) - self.c_z
        flow = np.where(u > self.dz, u, 0.0)
        return flow if e.pump_lag else flow @ self.bq

    def pump_target(self, h: FloatArray, pump: FloatArray) -> FloatArray:
        """Flow (m³/h) the pumps deliver in steady operation at levels ``h``."""
        return np.sqrt(np.maximum(pump - h.dot(self.c_w), 0.0)) if self.effects.pump_curve else pump

    # -- right-hand side ---------------------------------------------------------------
    def level_rate(self, h: FloatArray, qo: FloatArray, flow: FloatArray) -> FloatArray:
        """``dh/dt`` from outlet flows ``qo`` (m³/s) and pump flows ``flow`` (m³/h, or a level rate)."""
        e = self.effects
        if e.pump_lag or e.pump_curve:
            dh = qo.dot(self.mo) + flow.dot(self.bq)
        else:
            dh = qo @ self.mo + flow  # as QuadrupleTank._f
        if e.overflow and h.max() > self.crest_min:  # below every crest the weir term is exactly 0
            over = np.maximum(h - self.crest, 0.0)
            dh = dh - self.kw * over * np.sqrt(over)
        return dh

    def rhs(
        self,
        h: FloatArray,
        q: FloatArray | None,
        dev: FloatArray | None,
        pump: FloatArray,
        pre: tuple[FloatArray, FloatArray | None, FloatArray] | None = None,
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        """``(dh/dt, N_q, de/dt)``: level rates, the pump flows' ETD remainder and the pipe deviations' rate.

        The outlet flow is ``Q = sigma(h) Q*(h) + e``; ``pre`` is ``outflow(h, slope=True)``
        when the caller has it already.
        """
        target = self.pump_target(h, pump)
        nq = None if q is None else target * self.inv_tau
        if dev is None:
            return self.level_rate(h, self.outflow(h)[0], target if q is None else q), nq, None
        qs, ds, r3 = self.outflow(h, slope=True) if pre is None else pre
        if h.min() >= _SIGMA_ONE:  # sigma = 1 to rounding (1 - e^-40); its slope term is below rounding too
            qo = qs + dev
            dh = self.level_rate(h, qo, target if q is None else q)
            return dh, nq, self.pipe_rate(h, qo, r3) - ds * dh  # type: ignore[operator]
        ex = np.exp(np.abs(h) * self.inv_hs)
        sig = self.one - ex
        qo = sig * qs + dev
        dh = self.level_rate(h, qo, target if q is None else q)
        slope = sig * ds + (np.sign(h) * ex * self.hs_inv) * qs  # type: ignore[operator]  # d(sigma Q*)/dh
        return dh, nq, self.pipe_rate(h, qo, r3) - slope * dh

    # -- the step ----------------------------------------------------------------------
    def advance(
        self, h: FloatArray, q: FloatArray | None, dev: FloatArray | None, u: FloatArray
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        """Advance levels, pump flows and pipe deviations by ``dt`` under the commands ``u`` (B, 2)."""
        pump = self.pump_input(u)
        rhs = self.rhs
        if q is None and dev is None:  # classical RK4, operation for operation as QuadrupleTank.step
            d = self.sub
            for _ in range(self.substeps):
                k1, _, _ = rhs(h, None, None, pump)
                k2, _, _ = rhs(h + 0.5 * d * k1, None, None, pump)
                k3, _, _ = rhs(h + 0.5 * d * k2, None, None, pump)
                k4, _, _ = rhs(h + d * k3, None, None, pump)
                h = h + (d / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return h, None, None
        wq, hd, fd, sd, d = self.etd_q, self.half_d, self.full_d, self.sixth_d, self.sub
        for _ in range(self.substeps):
            if dev is None:
                k1, nq1, _ = rhs(h, q, None, pump)
                qa = wq[0] * q + wq[1] * nq1  # type: ignore[operator]
                k2, nq2, _ = rhs(h + hd * k1, qa, None, pump)
                qb = wq[0] * q + wq[1] * nq2  # type: ignore[operator]
                k3, nq3, _ = rhs(h + hd * k2, qb, None, pump)
                k4, nq4, _ = rhs(h + fd * k3, wq[0] * qa + wq[1] * (nq3 + nq3 - nq1), None, pump)  # type: ignore[operator]
                k23 = k2 + k3
                h = h + sd * (k1 + k4 + k23 + k23)
                q = wq[2] * q + wq[3] * nq1 + wq[4] * (nq2 + nq3) + wq[5] * nq4  # type: ignore[operator]
                continue
            pre = self.outflow(h, slope=True)
            k1, nq1, f1 = rhs(h, q, dev, pump, pre)
            lam = self.pipe_rate_bound(h, k1, pre, dev)
            we = _etd_closed(-d * lam, d)
            ne1 = f1 + lam * dev  # type: ignore[operator]
            qa = None if q is None else wq[0] * q + wq[1] * nq1  # type: ignore[operator]
            ea = we[0] * dev + we[1] * ne1
            k2, nq2, f2 = rhs(h + hd * k1, qa, ea, pump)
            ne2 = f2 + lam * ea  # type: ignore[operator]
            qb = None if q is None else wq[0] * q + wq[1] * nq2  # type: ignore[operator]
            eb = we[0] * dev + we[1] * ne2
            k3, nq3, f3 = rhs(h + hd * k2, qb, eb, pump)
            ne3 = f3 + lam * eb  # type: ignore[operator]
            qc = None if q is None else wq[0] * qa + wq[1] * (nq3 + nq3 - nq1)  # type: ignore[operator]
            ec = we[0] * ea + we[1] * (ne3 + ne3 - ne1)
            k4, nq4, f4 = rhs(h + fd * k3, qc, ec, pump)
            ne4 = f4 + lam * ec  # type: ignore[operator]
            k23 = k2 + k3
            h = h + sd * (k1 + k4 + k23 + k23)
            if q is not None:
                q = wq[2] * q + wq[3] * nq1 + wq[4] * (nq2 + nq3) + wq[5] * nq4  # type: ignore[operator]
            dev = we[2] * dev + we[3] * ne1 + we[4] * (ne2 + ne3) + we[5] * ne4
        return h, q, dev

    def blend(self, h: FloatArray) -> FloatArray:
        """``sigma(h) = 1 - exp(-|h|/0.01 m)``: weight of ``Q*`` in the outlet flow ``Q = sigma Q* + e``."""
        return self.one - np.exp(np.abs(h) * self.inv_hs)

    def pipe_rate_bound(
        self, h: FloatArray, dh: FloatArray, pre: tuple[FloatArray, FloatArray | None, FloatArray], dev: FloatArray
    ) -> FloatArray:
        """ETD rate of the pipe deviations over a substep: ``(gA/L)(r1 + 2 r3 |Q|/C²)`` now or at its end, the larger.

        The look-ahead to ``h + d max(dh/dt, 0)`` keeps the rate from being underestimated
        when a tank fills from empty (the rate then grows from ~0 to a few 1/s in a substep).
        """
        qs, _, r3 = pre
        now = self.alpha * (self.r1 + (r3 + r3) * np.abs(self.blend(h) * qs + dev))
        ahead = h + self.full_d * np.maximum(dh, 0.0)
        qa, _, ra = self.outflow(ahead)
        later = self.alpha * (self.r1 + (ra + ra) * np.abs(qa))
        return np.maximum(np.maximum(now, later), self.lam_floor)

    def derivatives(
        self, h: FloatArray, qo: FloatArray | None, q: FloatArray | None, u: FloatArray
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        """Continuous-time ``(dh/dt, dQ/dt, dq/dt)`` in the original variables (for reference solvers)."""
        pump = self.pump_input(u)
        target = self.pump_target(h, pump)
        if qo is None:
            flows, dq_o = self.outflow(h)[0], None
        else:
            flows, dq_o = qo, self.pipe_rate(h, qo, self.outflow(h)[2])
        dh = self.level_rate(h, flows, target if q is None else q)
        return dh, dq_o, (None if q is None else (target - q) * self.inv_tau)

    def initial(self, h: FloatArray) -> tuple[FloatArray | None, FloatArray | None, FloatArray]:
        """Steady pump flows for the Torricelli steady-input guess at ``h``, steady pipe deviations, the guess.

        The guess minimises ``|f(h, u)|`` of the Torricelli model (as
        :meth:`QuadrupleTank.steady_input_lstsq`), clipped to the pump range.
        """
        drift = (self.phi(h)[0] * self.k) @ self.mo
        u = np.clip(-drift @ self.pinv, self.u_lo, self.u_hi)
        q = self.pump_target(h, self.pump_input(u)) if self.effects.pump_lag else None
        if not self.effects.outlet_inertia:
            return q, None, u
        qs = self.outflow(h)[0]
        return q, qs - self.blend(h) * qs, u  # Q = Q*(h): the water columns are steady

    def flows(self, h: FloatArray, q: FloatArray | None, dev: FloatArray | None, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Outlet flows (m³/s) and delivered pump flows (m³/h) now."""
        qs = self.outflow(h)[0]
        qo = qs if dev is None else self.blend(h) * qs + dev
        if q is not None:
            return qo, q.copy()
        if self.effects.pump_curve:
            return qo, self.pump_target(h, self.pump_input(u))
        return qo, np.where(u > self.dz, u, 0.0)

    def readings(self, h: FloatArray, base: U64, samples: U64) -> FloatArray:
        """Sensor readings of levels ``h`` (T, B, 4) at sample indices ``samples`` (T,)."""
        y = h
        if self.effects.sensor_noise and self.sigma > 0.0:
            y = h + self.sigma * _std_normal(base, samples)
        if self.effects.quantisation:
            step = self.params.quantisation_step
            y = np.round(y / step) * step
        return y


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
        self._h: FloatArray | None = None
        self._q: FloatArray | None = None  # delivered pump flows (pump_lag)
        self._e: FloatArray | None = None  # outlet-flow deviations from quasi-steady (outlet_inertia)
        self._u = np.zeros((0, 2))
        self._base = np.zeros((0, 4), dtype=np.uint64)
        self._k = 0
        self.seed: int | list[int] | None = None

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

    def fingerprint(self) -> str:
        """Short stable hash (16 hex digits) of all parameters, effects and numerical settings."""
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
        self._h, self._q, self._e = self._core.advance(h, self._q, self._e, ua)
        self._u = ua
        self._k += 1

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
            h, q, dev = core.advance(h, q, dev, arr[t])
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
    """The fine-scale quadruple tank as a :class:`plants.protocol.Plant` (a ``B = 1`` :class:`BatchSimulator`).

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
        """Torricelli static model (paper Table 3), so ``Schedule.paper(plant)`` works."""
        return self.torricelli.steady_state(h1, h2, check_bounds=check_bounds)

    def fingerprint(self) -> str:
        """Short stable hash of all parameters, effects and numerical settings."""
        return self._sim.fingerprint()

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
