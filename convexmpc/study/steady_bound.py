r"""The least steady-state error two pumps allow on the fine plant.

The paper's metric (``sse_mm``) averages ``|h_i - h_ref,i|`` over all four tanks at steady
state.  Two pumps set two levels, so when the four references are not a steady state of
the plant no controller meets them all.  At a steady state held by constant inputs ``u``
the metric of one set-point segment is at least

.. math::

    e^\star(r) = \min_{u_{\min} \le u \le u_{\max}} \frac{1}{4} \sum_{i=1}^{4} |h^{ss}_i(u) - r_i|

with ``h^{ss}(u)`` the plant's own steady levels under ``u``.  :func:`steady_error_bound`
computes it with the plant as the oracle: a grid of constant inputs over the whole input
box, every run held on the fine plant until it settles (all runs at once, with
:class:`~plants.fine_tank.BatchSimulator`), then grids zoomed round the best point, then
Newton on each pair of levels from there (the minimum of a sum of absolute values of two
inputs lies, as a rule, where two terms vanish).  Every candidate is an
actual steady state of the plant, so the result is attained, and it is the minimum up to
the search: the grids guard against the wrong basin, Newton against their resolution (the
steady levels move by about 0.5 m per m³/h, so a grid alone resolves ``e*`` only to
``0.5 m * spacing``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from convexmpc.errors import ConfigurationError, DimensionError
from convexmpc.study.mismatch import hold_until_settled, noise_free_effects
from plants.fine_params import FineEffects, FineParameters
from plants.fine_tank import BatchSimulator
from plants.quadruple_tank import QuadrupleTank

__all__ = ["SteadyErrorBound", "schedule_references", "steady_error_bound"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class SteadyErrorBound:
    """The best constant inputs for each row of references, and the steady error they leave.

    Attributes
    ----------
    references : ndarray, shape (R, 4)
        Level references, m.
    inputs : ndarray, shape (R, 2)
        Constant pump commands with the least mean absolute steady error, m³/h.
    levels : ndarray, shape (R, 4)
        The fine plant's steady levels under them, m.
    residual : ndarray, shape (R,)
        Largest level change over the last 5 s step of the settling runs, m.
    spacing : ndarray, shape (2,)
        Grid spacing of the last zoom, m³/h: the resolution of :attr:`inputs`.
    """

    references: FloatArray
    inputs: FloatArray
    levels: FloatArray
    residual: FloatArray
    spacing: FloatArray

    @property
    def error_mm(self) -> FloatArray:
        """Steady level minus reference, mm, shape (R, 4)."""
        return 1000.0 * (self.levels - self.references)

    @property
    def mean_abs_mm(self) -> FloatArray:
        """Mean absolute steady error over the four tanks for each row, mm: the least ``sse_mm`` of that segment."""
        return np.abs(self.error_mm).mean(axis=1)

    @property
    def sse_mm(self) -> float:
        """Mean of :attr:`mean_abs_mm` over the rows: the least ``sse_mm`` of a schedule of these segments."""
        return float(self.mean_abs_mm.mean())

    def per_tank_mm(self) -> FloatArray:
        """Mean over the rows of ``|error|`` per tank, mm, shape (4,) (as ``SteadyStateError.per_tank_mm``)."""
        return np.abs(self.error_mm).mean(axis=0)

    def table(self) -> str:
        """The bound as a Markdown table, one row per segment."""
        lines = [
            "| references h1..h4 (m) | best u (m³/h) | error h1..h4 (mm) | mean (mm) |",
            "|---|---|---|--:|",
        ]
        for r, u, e, m in zip(self.references, self.inputs, self.error_mm, self.mean_abs_mm, strict=True):
            refs = ", ".join(f"{v:.3f}" for v in r)
            errs = ", ".join(f"{v:+.2f}" for v in e)
            lines.append(f"| {refs} | {u[0]:.3f}, {u[1]:.3f} | {errs} | {m:.2f} |")
        lines.append(f"| **mean over segments** | | | **{self.sse_mm:.2f}** |")
        return "\n".join(lines)


def _torricelli_levels(params: FineParameters, u: FloatArray) -> FloatArray:
    """Steady levels of the Torricelli model under ``u`` (B, 2): the settling runs' starting point."""
    p = params.tank
    qa, qb = u[:, 0] / 3600.0, u[:, 1] / 3600.0
    q3, q4 = (1.0 - p.gamma_b) * qb, (1.0 - p.gamma_a) * qa
    flows = np.stack([p.gamma_a * qa + q3, p.gamma_b * qb + q4, q3, q4], axis=1)
    return (flows / np.asarray(p.a)) ** 2 / (2.0 * p.g)


def _settle(sim: BatchSimulator, u: FloatArray, start: FloatArray, tol: float, max_time: float) -> tuple[FloatArray, FloatArray]:
    """:func:`~convexmpc.study.mismatch.hold_until_settled` from ``start`` clipped into the tanks."""
    h, residual, _ = hold_until_settled(
        sim, u, np.clip(start, 1e-3, np.asarray(sim.params.tank_height)), tol=tol, max_time=max_time
    )
    return h, residual


def steady_error_bound(
    references: ArrayLike,
    params: FineParameters | None = None,
    effects: FineEffects | None = None,
    *,
    grid: tuple[int, int] = (56, 71),
    zooms: int = 3,
    points: int = 21,
    tol: float = 1e-8,
    max_time: float = 100_000.0,
) -> SteadyErrorBound:
    """The constant inputs with the least mean absolute steady error for each row of ``references``.

    Parameters
    ----------
    references
        Level references, shape (R, 4) (or (4,)), m.
    params, effects
        The fine plant (defaults: :class:`FineParameters`, :meth:`FineEffects.noise_free`);
        sensor noise and quantisation are switched off (true levels are compared).
    grid
        Points of the first grid over the input box, per pump.
    zooms
        Number of zoomed grids after it; each spans four cells of the previous grid round
        its best point, with ``points`` points per pump.
    points
        Points per pump of each zoomed grid (odd, so the best point stays on it).
    tol
        A run has settled when no level moves more than this over one 5 s step, m.
    max_time
        Simulated time after which a run counts as settled anyway (see ``residual``), s.

    Returns
    -------
    SteadyErrorBound
        Best inputs, the steady levels and errors, the grid resolution.
    """
    refs = np.atleast_2d(np.asarray(references, dtype=np.float64))
    if refs.ndim != 2 or refs.shape[1] != 4 or not np.isfinite(refs).all():
        raise DimensionError(f"references: expected finite levels of shape (R, 4), got shape {np.shape(references)}")
    if len(grid) != 2 or min(grid) < 2 or points < 3 or points % 2 == 0 or zooms < 0:
        raise ConfigurationError(
            f"grid, points, zooms: expected >= 2 points per pump, odd points >= 3, zooms >= 0; got {grid}, {points}, {zooms}"
        )
    pars = FineParameters() if params is None else params
    sim = BatchSimulator(pars, noise_free_effects(effects))
    lo = np.array(pars.tank.q_min, dtype=np.float64)
    hi = np.array(pars.tank.q_max, dtype=np.float64)
    rows = refs.shape[0]
    axes = [np.linspace(lo[j], hi[j], grid[j]) for j in range(2)]
    u = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    h, res = _settle(sim, u, _torricelli_levels(pars, u), tol, max_time)
    err = np.abs(h[None, :, :] - refs[:, None, :]).mean(axis=2)  # (R, G)
    best = err.argmin(axis=1)
    centre, level, residual = u[best], h[best], res[best]
    spacing = (hi - lo) / (np.array(grid) - 1)
    offsets = np.linspace(-2.0, 2.0, points)
    cell = np.stack(np.meshgrid(offsets, offsets, indexing="ij"), axis=-1).reshape(-1, 2)
    for _ in range(zooms):
        cand = np.clip(centre[:, None, :] + cell[None] * spacing, lo, hi)  # (R, P, 2)
        start = np.broadcast_to(level[:, None, :], (*cand.shape[:2], 4)).reshape(-1, 4)
        h, res = _settle(sim, cand.reshape(-1, 2), start, tol, max_time)
        h = h.reshape(rows, -1, 4)
        err = np.abs(h - refs[:, None, :]).mean(axis=2)
        best = err.argmin(axis=1)
        idx = np.arange(rows)
        centre, level, residual = cand[idx, best], h[idx, best], res.reshape(rows, -1)[idx, best]
        spacing = spacing * (4.0 / (points - 1))
    centre, level, residual = _polish(sim, refs, centre, level, residual, lo, hi, tol, max_time)
    return SteadyErrorBound(references=refs, inputs=centre, levels=level, residual=residual, spacing=spacing)


def _polish(
    sim: BatchSimulator,
    refs: FloatArray,
    u: FloatArray,
    h: FloatArray,
    res: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    tol: float,
    max_time: float,
    iterations: int = 8,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Newton on every pair of levels from the grid's best point, kept where it lowers the mean error.

    A minimum of a sum of ``|h_i(u) - r_i|`` over two inputs lies, as a rule, where two of
    the terms vanish: the grid finds the neighbourhood, Newton (steady-state Jacobian by
    finite differences, every run on the plant) the point, beyond the grid's resolution.
    Each of the six pairs is tried (all at once), since the grid's best point need not
    show which two terms vanish at the minimum.
    """
    rows = refs.shape[0]
    pairs = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])  # (6, 2)
    P = len(pairs)
    # one Newton run per (row, pair): rows repeated P times
    R = np.repeat(refs, P, axis=0)
    pair = np.tile(pairs, (rows, 1))
    uu, hh = np.repeat(u, P, axis=0), np.repeat(h, P, axis=0)
    n = rows * P
    idx = np.arange(n)
    best_u, best_h, best_res = u.copy(), h.copy(), res.copy()
    best_err = np.abs(h - refs).mean(axis=1)
    step = 1e-4
    for it in range(iterations + 1):  # the last pass only evaluates the last Newton update
        probe = np.concatenate([uu, uu + np.array([step, 0.0]), uu + np.array([0.0, step])])  # (3n, 2)
        hp, rp = _settle(sim, probe, np.concatenate([hh, hh, hh]), tol, max_time)
        h0 = hp[:n]
        err = np.abs(h0 - R).mean(axis=1).reshape(rows, P)
        k = err.argmin(axis=1)
        pick = np.arange(rows) * P + k
        better = err[np.arange(rows), k] < best_err
        best_err = np.where(better, err[np.arange(rows), k], best_err)
        best_u = np.where(better[:, None], uu[pick], best_u)
        best_h = np.where(better[:, None], h0[pick], best_h)
        best_res = np.where(better, rp[pick], best_res)
        if it == iterations:
            break
        J = np.stack([(hp[n : 2 * n] - h0) / step, (hp[2 * n :] - h0) / step], axis=2)  # (n, 4, 2)
        Jp = J[idx[:, None], pair]  # (n, 2, 2)
        gap = (h0 - R)[idx[:, None], pair]  # (n, 2)
        det = Jp[:, 0, 0] * Jp[:, 1, 1] - Jp[:, 0, 1] * Jp[:, 1, 0]
        safe = np.abs(det) > 1e-12
        det = np.where(safe, det, 1.0)
        du = (
            np.stack(
                [-(Jp[:, 1, 1] * gap[:, 0] - Jp[:, 0, 1] * gap[:, 1]), -(-Jp[:, 1, 0] * gap[:, 0] + Jp[:, 0, 0] * gap[:, 1])],
                axis=1,
            )
            / det[:, None]
        )
        uu = np.clip(uu + np.where(safe[:, None], du, 0.0), lo, hi)
        hh = h0
    return best_u, best_h, best_res


def schedule_references(setpoints: Sequence[tuple[float, float]]) -> FloatArray:
    """Four-level references of ``(h1, h2)`` set-points from the Torricelli static model (paper Table 3)."""
    model = QuadrupleTank()
    return np.array([model.steady_state(float(a), float(b))[0] for a, b in setpoints])
