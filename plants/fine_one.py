"""One run of the fine-scale tank on Python floats: the step of :class:`plants.fine_core._Core` for ``B = 1``.

A single run (:class:`~plants.fine_tank.FinePlant`, the closed loops of the study) spends
its time in numpy's per-call overhead: the ETDRK4 step makes about 1,200 numpy calls on
arrays of four levels and two pumps, each costing about a microsecond.  :class:`OneRun`
evaluates the same right-hand side and the same scheme on Python floats, operation for
operation as the array code (the same expressions in the same order, the same branches),
so a step costs a fraction of the array step's time and equals it to rounding: only the
matrix products (routing, pump weights), which numpy leaves to BLAS, and ``exp`` may
round differently in the last bit.  ``tests/test_fine_tank.py`` checks the two against
each other for every effect, the faults and long closed-loop-like runs.

The coefficients are read from a :class:`~plants.fine_core._Core`, so the physics has one
source of parameters; the module docstring of :mod:`plants.fine_tank` documents the model
and the integration.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from plants.fine_core import _SIGMA_ONE, _Core, _etd_closed

__all__ = ["OneRun"]

FloatArray = NDArray[np.float64]
Vec = list[float]

_SQRT, _EXP = math.sqrt, math.exp


def _row(arr: FloatArray | None, width: int) -> Vec:
    """A ``(1, width)`` coefficient row of the array core as floats (zeros for None)."""
    if arr is None:
        return [0.0] * width
    return [float(v) for v in np.broadcast_to(arr, (1, width))[0]]


def _sign(v: float) -> float:
    """``np.sign`` of a float (0 at 0)."""
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


class OneRun:
    """The ETDRK4 step of one run, built from the array core's coefficients (see the module docstring)."""

    def __init__(self, core: _Core) -> None:
        e = core.effects
        self.pump_curve, self.pump_lag, self.inertia = e.pump_curve, e.pump_lag, e.outlet_inertia
        self.losses, self.low_level, self.overflow = e.discharge_losses, e.low_level_discharge, e.overflow
        self.substeps, self.d = core.substeps, core.sub
        self.mo = [[float(v) for v in row] for row in core.mo]  # (4, 4): outlet flows -> level rates
        self.bq = [[float(v) for v in row] for row in core.bq]  # (2, 4): pump flows -> level rates
        self.c_w = [[float(v) for v in row] for row in core.c_w]  # (4, 2): levels -> pump head terms
        self.c_z, self.c_hcal, self.dz = _row(core.c_z, 2), _row(core.c_hcal, 2), _row(core.dz, 2)
        self.inv_tau = _row(core.inv_tau, 2)
        self.wq = [_row(w, 2) for w in core.etd_q]
        self.k, self.h_reg = _row(core.k, 4), float(core.h_reg)
        self.alpha, self.r1, self.r1sq, self.r3 = _row(core.alpha, 4), _row(core.r1, 4), _row(core.r1sq, 4), _row(core.r3, 4)
        self.inv_hv, self.dlog = _row(core.inv_hv, 4), _row(core.dlog, 4)
        self.deficit = None if core.deficit is None else _row(core.deficit, 4)
        self.eps = _row(core.eps, 4)
        self.crest, self.crest_min, self.kw = _row(core.crest, 4), float(core.crest_min), _row(core.kw, 4)
        self.inv_hs, self.hs_inv = _row(core.inv_hs, 4), _row(core.hs_inv, 4)
        self.lam_floor = _row(core.lam_floor, 4)
        self.half_d, self.full_d, self.sixth_d = _row(core.half_d, 4), _row(core.full_d, 4), _row(core.sixth_d, 4)
        self.leak = None if core.leak is None else _row(core.leak, 4)
        deficit = self.deficit or [1.0] * 4
        #: per tank, what its outlet needs (one tuple read instead of eight attribute lookups)
        self.outlets = [
            (self.k[i], self.r1[i], self.r1sq[i], self.r3[i], self.inv_hv[i], self.dlog[i], deficit[i], self.eps[i])
            for i in range(4)
        ]

    # -- outlets -----------------------------------------------------------------------
    def _phi(self, h: float) -> tuple[float, float]:
        """Regularised sqrt of one level and its derivative (``_Core.phi`` per entry)."""
        eps = self.h_reg
        if h >= eps:
            root = _SQRT(h)
            return root, 0.5 / root
        if h >= 0.0:
            return h * (3.0 * eps - h) / (2.0 * eps**1.5), (3.0 * eps - 2.0 * h) / (2.0 * eps**1.5)
        return 1.5 * h / math.sqrt(eps), 1.5 / math.sqrt(eps)

    def _outflow(self, i: int, h: float, slope: bool) -> tuple[float, float, float]:
        """``(Q*, dQ*/dh, r3/C²)`` of tank ``i`` (``_Core.outflow`` per entry; the slope 0.0 when not asked for)."""
        k, r1, r1sq, r3, inv_hv, dlog, deficit, eps = self.outlets[i]
        ah = abs(h)
        cv = ex = cv2 = 0.0
        low_level = self.low_level
        if low_level:
            ex = _EXP(ah * inv_hv)
            if self.deficit is not None:
                ex = ex * deficit
            cv = 1.0 - ex
            cv2 = cv * cv + eps
            r3 = r3 / cv2
        if not self.losses:
            root, droot = self._phi(h)
            qs = root * k
            if not low_level:
                return qs, (droot * k if slope else 0.0), r3
            ds = (droot * k) * cv + qs * ((_sign(h) * ex) * dlog * 0.5) if slope else 0.0
            return qs * cv, ds, r3
        qs = (h + h) / (r1 + _SQRT(r1sq + (r3 + r3) * (ah + ah)))
        if not slope:
            return qs, 0.0, r3
        aq = abs(qs)
        den = r1 + (r3 + r3) * aq
        if not low_level:
            return qs, 1.0 / den, r3
        num = 1.0 + (dlog * (cv * ex / cv2)) * (ah - r1 * aq)
        return qs, num / den, r3

    def _pipe_rate(self, i: int, h: float, q: float, r3: float) -> float:
        loss = r3 * (q * abs(q))
        if self.losses:
            loss = loss + self.r1[i] * q
        return self.alpha[i] * (h - loss)

    # -- pumps -------------------------------------------------------------------------
    def _pump_input(self, u: Vec) -> Vec:
        """``_Core.pump_input`` of the saturated commands (two pump terms, or four level rates)."""
        dz = self.dz
        if self.pump_curve:
            ch, cz = self.c_hcal, self.c_z
            return [(u[p] * u[p] + ch[p] if u[p] > dz[p] else 0.0) - cz[p] for p in (0, 1)]
        flow = [u[p] if u[p] > dz[p] else 0.0 for p in (0, 1)]
        if self.pump_lag:
            return flow
        bq = self.bq
        return [flow[0] * bq[0][j] + flow[1] * bq[1][j] for j in range(4)]

    def _pump_target(self, h: Vec, pump: Vec) -> Vec:
        if not self.pump_curve:
            return pump
        cw = self.c_w
        out = []
        for p in (0, 1):
            head = h[0] * cw[0][p] + h[1] * cw[1][p] + h[2] * cw[2][p] + h[3] * cw[3][p]
            out.append(_SQRT(max(pump[p] - head, 0.0)))
        return out

    # -- right-hand side ---------------------------------------------------------------
    def _level_rate(self, h: Vec, qo: Vec, flow: Vec) -> Vec:
        mo = self.mo
        if self.pump_lag or self.pump_curve:
            bq = self.bq
            dh = [
                (qo[0] * mo[0][j] + qo[1] * mo[1][j] + qo[2] * mo[2][j] + qo[3] * mo[3][j])
                + (flow[0] * bq[0][j] + flow[1] * bq[1][j])
                for j in range(4)
            ]
        else:
            dh = [(qo[0] * mo[0][j] + qo[1] * mo[1][j] + qo[2] * mo[2][j] + qo[3] * mo[3][j]) + flow[j] for j in range(4)]
        if self.overflow and max(h) > self.crest_min:
            for j in range(4):
                over = max(h[j] - self.crest[j], 0.0)
                dh[j] = dh[j] - self.kw[j] * over * _SQRT(over)
        if self.leak is not None:
            for j in range(4):
                dh[j] = dh[j] - self.leak[j] * self._phi(h[j])[0]
        return dh

    def _rhs(
        self, h: Vec, q: Vec | None, dev: Vec | None, pump: Vec, pre: tuple[Vec, Vec, Vec] | None = None
    ) -> tuple[Vec, Vec | None, Vec | None]:
        """``_Core.rhs`` on floats: ``(dh/dt, N_q, de/dt)``."""
        target = self._pump_target(h, pump)
        nq = None if q is None else [target[0] * self.inv_tau[0], target[1] * self.inv_tau[1]]
        flow = target if q is None else q
        if dev is None:
            f = self._outflow
            qo = [f(0, h[0], False)[0], f(1, h[1], False)[0], f(2, h[2], False)[0], f(3, h[3], False)[0]]
            return self._level_rate(h, qo, flow), nq, None
        qs, ds, r3 = self._outflows(h) if pre is None else pre
        if min(h) >= _SIGMA_ONE:
            qo = [qs[i] + dev[i] for i in range(4)]
            dh = self._level_rate(h, qo, flow)
            return dh, nq, [self._pipe_rate(i, h[i], qo[i], r3[i]) - ds[i] * dh[i] for i in range(4)]
        ex = [_EXP(abs(h[i]) * self.inv_hs[i]) for i in range(4)]
        sig = [1.0 - ex[i] for i in range(4)]
        qo = [sig[i] * qs[i] + dev[i] for i in range(4)]
        dh = self._level_rate(h, qo, flow)
        out = []
        for i in range(4):
            slope = sig[i] * ds[i] + (_sign(h[i]) * ex[i] * self.hs_inv[i]) * qs[i]
            out.append(self._pipe_rate(i, h[i], qo[i], r3[i]) - slope * dh[i])
        return dh, nq, out

    def _outflows(self, h: Vec) -> tuple[Vec, Vec, Vec]:
        f = self._outflow
        a, b, c, d = f(0, h[0], True), f(1, h[1], True), f(2, h[2], True), f(3, h[3], True)
        return [a[0], b[0], c[0], d[0]], [a[1], b[1], c[1], d[1]], [a[2], b[2], c[2], d[2]]

    def _pipe_rate_bound(self, h: Vec, dh: Vec, pre: tuple[Vec, Vec, Vec], dev: Vec) -> Vec:
        qs, _, r3 = pre
        out = []
        for i in range(4):
            blend = 1.0 - _EXP(abs(h[i]) * self.inv_hs[i])
            now = self.alpha[i] * (self.r1[i] + (r3[i] + r3[i]) * abs(blend * qs[i] + dev[i]))
            qa, _, ra = self._outflow(i, h[i] + self.full_d[i] * max(dh[i], 0.0), False)
            later = self.alpha[i] * (self.r1[i] + (ra + ra) * abs(qa))
            out.append(max(max(now, later), self.lam_floor[i]))
        return out

    # -- the step ----------------------------------------------------------------------
    def advance(
        self, h_in: FloatArray, q_in: FloatArray | None, dev_in: FloatArray | None, u_in: FloatArray
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        """``_Core.advance`` for one run: arrays of shape (1, 4), (1, 2), (1, 4) and commands (1, 2) in and out."""
        h = h_in[0].tolist()
        q = None if q_in is None else q_in[0].tolist()
        dev = None if dev_in is None else dev_in[0].tolist()
        pump = self._pump_input(u_in[0].tolist())
        d = self.d
        rng4 = range(4)
        if q is None and dev is None:  # classical RK4
            c2, c6 = 0.5 * d, d / 6.0
            for _ in range(self.substeps):
                k1 = self._rhs(h, None, None, pump)[0]
                k2 = self._rhs([h[i] + c2 * k1[i] for i in rng4], None, None, pump)[0]
                k3 = self._rhs([h[i] + c2 * k2[i] for i in rng4], None, None, pump)[0]
                k4 = self._rhs([h[i] + d * k3[i] for i in rng4], None, None, pump)[0]
                h = [h[i] + c6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in rng4]
            return np.array([h]), None, None
        wq, hd, fd, sd = self.wq, self.half_d, self.full_d, self.sixth_d
        for _ in range(self.substeps):
            if dev is None:
                assert q is not None
                k1, nq1, _ = self._rhs(h, q, None, pump)
                assert nq1 is not None
                qa = [wq[0][p] * q[p] + wq[1][p] * nq1[p] for p in (0, 1)]
                k2, nq2, _ = self._rhs([h[i] + hd[i] * k1[i] for i in rng4], qa, None, pump)
                assert nq2 is not None
                qb = [wq[0][p] * q[p] + wq[1][p] * nq2[p] for p in (0, 1)]
                k3, nq3, _ = self._rhs([h[i] + hd[i] * k2[i] for i in rng4], qb, None, pump)
                assert nq3 is not None
                qc = [wq[0][p] * qa[p] + wq[1][p] * (nq3[p] + nq3[p] - nq1[p]) for p in (0, 1)]
                k4, nq4, _ = self._rhs([h[i] + fd[i] * k3[i] for i in rng4], qc, None, pump)
                assert nq4 is not None
                h = [h[i] + sd[i] * (k1[i] + k4[i] + (k2[i] + k3[i]) + (k2[i] + k3[i])) for i in rng4]
                q = [wq[2][p] * q[p] + wq[3][p] * nq1[p] + wq[4][p] * (nq2[p] + nq3[p]) + wq[5][p] * nq4[p] for p in (0, 1)]
                continue
            pre = self._outflows(h)
            k1, nq1, f1 = self._rhs(h, q, dev, pump, pre)
            assert f1 is not None
            lam = self._pipe_rate_bound(h, k1, pre, dev)
            we = [_etd_closed(-d * lam[i], d, _EXP) for i in rng4]
            ne1 = [f1[i] + lam[i] * dev[i] for i in rng4]
            qa2 = None if q is None or nq1 is None else [wq[0][p] * q[p] + wq[1][p] * nq1[p] for p in (0, 1)]
            ea = [we[i][0] * dev[i] + we[i][1] * ne1[i] for i in rng4]
            k2, nq2, f2 = self._rhs([h[i] + hd[i] * k1[i] for i in rng4], qa2, ea, pump)
            assert f2 is not None
            ne2 = [f2[i] + lam[i] * ea[i] for i in rng4]
            qb2 = None if q is None or nq2 is None else [wq[0][p] * q[p] + wq[1][p] * nq2[p] for p in (0, 1)]
            eb = [we[i][0] * dev[i] + we[i][1] * ne2[i] for i in rng4]
            k3, nq3, f3 = self._rhs([h[i] + hd[i] * k2[i] for i in rng4], qb2, eb, pump)
            assert f3 is not None
            ne3 = [f3[i] + lam[i] * eb[i] for i in rng4]
            qc2 = (
                None
                if qa2 is None or nq3 is None or nq1 is None
                else [wq[0][p] * qa2[p] + wq[1][p] * (nq3[p] + nq3[p] - nq1[p]) for p in (0, 1)]
            )
            ec = [we[i][0] * ea[i] + we[i][1] * (ne3[i] + ne3[i] - ne1[i]) for i in rng4]
            k4, nq4, f4 = self._rhs([h[i] + fd[i] * k3[i] for i in rng4], qc2, ec, pump)
            assert f4 is not None
            ne4 = [f4[i] + lam[i] * ec[i] for i in rng4]
            h = [h[i] + sd[i] * (k1[i] + k4[i] + (k2[i] + k3[i]) + (k2[i] + k3[i])) for i in rng4]
            if q is not None:
                assert nq1 is not None and nq2 is not None and nq3 is not None and nq4 is not None
                q = [wq[2][p] * q[p] + wq[3][p] * nq1[p] + wq[4][p] * (nq2[p] + nq3[p]) + wq[5][p] * nq4[p] for p in (0, 1)]
            dev = [we[i][2] * dev[i] + we[i][3] * ne1[i] + we[i][4] * (ne2[i] + ne3[i]) + we[i][5] * ne4[i] for i in rng4]
        return np.array([h]), (None if q is None else np.array([q])), (None if dev is None else np.array([dev]))
