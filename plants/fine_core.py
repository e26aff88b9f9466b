"""Numerical core of the fine-scale tank: right-hand side, ETDRK4 step, sensor noise.

Private to :mod:`plants.fine_tank` (whose docstring documents the model and the
integration); split out to keep each module to one responsibility.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError
from plants.fine_params import FineEffects, FineParameters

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


def _etd_closed(z: Any, d: float, exp: Callable[[Any], Any] = np.exp) -> tuple[Any, ...]:
    """The weights of :func:`_etd_weights` elementwise in closed form, for ``z <= -0.1``.

    ``z`` is an array (``exp`` numpy's) or, for the float step of :mod:`plants.fine_one`, a
    float with ``exp=math.exp``: the same operations either way.
    """
    e2 = exp(0.5 * z)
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
        routing = np.array([[-1.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, -1.0]])
        self.mo = _ro(routing.T / s)  # outlet flows (m³/s) -> level rates, as QuadrupleTank._mt
        self.k = row4(np.array(t.a) * math.sqrt(2.0 * t.g))
        self.h_reg = t.h_reg
        # pumps: the target flow is sqrt(max(w - c H, 0)), w = u² + c H_c with the drive on, else 0
        c = p.pump_free_flow**2 / p.pump_shutoff_head
        gamma = (ga, gb)
        self.c_hcal = row2(c * np.array(p.calibration_head(gamma)))  # the drive's command map: fixed at build
        self._set_splits(gamma)
        self.leak: FloatArray | None = None  # per-tank leak rate coefficients (set_faults), m^0.5/s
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
        self.deficit = None if p.low_level_deficit == 1.0 else row4(p.low_level_deficit)  # C(h) = 1 - d exp(-|h|/h_v)
        self.one, self.eps = row4(1.0), row4(_CV_EPS)
        self.crest, self.crest_min = row4(t.h_max), min(t.h_max)
        self.kw = row4(p.overflow_discharge_coefficient * (2.0 / 3.0) * math.sqrt(2.0 * t.g) * p.overflow_crest_length / s)
        self.inv_hs, self.hs_inv = row4(-1.0 / _H_BLEND), row4(1.0 / _H_BLEND)
        self.lam_floor = row4(0.1 / d)  # keeps z = -lam d <= -0.1: closed-form ETD weights
        self.half_d, self.full_d, self.sixth_d = row4(0.5 * d), row4(d), row4(d / 6.0)
        nominal = np.array([[t.gamma_a, 0.0], [0.0, t.gamma_b], [0.0, 1.0 - t.gamma_b], [1.0 - t.gamma_a, 0.0]]) / (3600.0 * s)
        self.pinv = _ro(np.linalg.pinv(nominal).T)
        self.sigma = p.noise_std

    # -- run-time faults (plants.fine_tank.BatchSimulator.set_faults) ------------------------
    def _set_splits(self, gamma: tuple[float, float]) -> None:
        """Coefficients that depend on the actual valve splits: flow routing and the pumps' head weights."""
        p, (ga, gb) = self.params, gamma
        c = p.pump_free_flow**2 / p.pump_shutoff_head
        self.gamma = gamma
        self.bq = _ro(np.array([[ga, 0.0, 0.0, 1.0 - ga], [0.0, gb, 1.0 - gb, 0.0]]) / (3600.0 * self.params.tank.S))
        self.c_w = _ro(c * np.array(p.pump_head_weights(gamma)).T)  # (4, 2)
        self.c_z = _ro(np.broadcast_to(c * np.array(p.pump_head_offsets(gamma)), (1, 2)))

    def with_faults(self, gamma: tuple[float, float], leak_areas: tuple[float, float, float, float]) -> _Core:
        """A copy of this core with valve splits ``gamma`` and leak orifices ``leak_areas`` (m²) to the sump.

        The drive's command map (``c_hcal``, calibrated at build) and every other coefficient
        are shared; only the flow routing, the pumps' head weights and the leak term change.
        A leak drains ``a_leak sqrt(2 g h)`` (the regularised root of the outlets) from its tank.
        """
        core = copy.copy(self)
        core._set_splits(gamma)
        t = self.params.tank
        areas = np.asarray(leak_areas, dtype=np.float64)
        core.leak = _ro(areas[None, :] * math.sqrt(2.0 * t.g) / t.S) if areas.any() else None
        return core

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
        the laminar term); ``C(h) = 1 - d exp(-|h|/h_v)`` with ``low_level_discharge``, else 1
        (``d``: ``low_level_deficit``; ``ex`` below is ``d exp(-|h|/h_v)``, so ``C' = sign(h) ex / h_v``).
        """
        e = self.effects
        ah = np.abs(h)
        if e.low_level_discharge:
            ex = np.exp(ah * self.inv_hv)
            if self.deficit is not None:
                ex = ex * self.deficit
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
        if self.leak is not None:  # a fault: orifices at the tank bottoms draining to the sump
            dh = dh - self.leak * self.phi(h)[0]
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
