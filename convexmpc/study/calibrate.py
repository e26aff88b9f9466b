"""Calibrating the ``paper`` preset: the mismatch at which NLMPC's sse_mm equals the paper's 2.720 mm.

The dial (:mod:`plants.mismatch`) is the one free variable: the paper does not give its
Modelica plant's parameters.  :func:`calibrate_alpha` bisects on ``alpha`` with the
project's own comparison (:func:`convexmpc.study.compare.run_comparison`, noise-free plant
``alpha:A``, the paper's schedule) until the controller's ``sse_mm``, rounded to 3
decimals, equals the target.  Every evaluation is kept, so the record says how the value
was found; ``convexmpc calibrate`` prints and writes it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from convexmpc.errors import ConfigurationError
from convexmpc.study.benchmark import PAPER_TABLE5
from convexmpc.study.registry import CONTROLLERS

__all__ = ["Calibration", "calibrate_alpha", "sse_at"]


@dataclass(frozen=True)
class Calibration:
    """The result of :func:`calibrate_alpha`.

    Attributes
    ----------
    controller : str
        Registry key of the controller calibrated on.
    target_mm : float
        The sse_mm matched (3 decimals).
    alpha : float
        The mismatch found.
    sse_mm : float
        The controller's sse_mm there.
    evaluations : tuple of (float, float)
        Every ``(alpha, sse_mm)`` evaluated, in order (the bracket's ends first).
    """

    controller: str
    target_mm: float
    alpha: float
    sse_mm: float
    evaluations: tuple[tuple[float, float], ...]

    def to_dict(self) -> dict[str, object]:
        """JSON-ready record."""
        return {
            "controller": self.controller,
            "target_sse_mm": self.target_mm,
            "alpha": self.alpha,
            "sse_mm": self.sse_mm,
            "method": (
                "bisection on alpha (midpoints rounded to 5 decimals) with run_comparison([controller], 'alpha:A'), "
                "noise-free plant, the paper's Table 3 schedule, horizon 5, until round(sse_mm, 3) equals the target"
            ),
            "evaluations": [{"alpha": a, "sse_mm": s} for a, s in self.evaluations],
        }


def sse_at(alpha: float, controller: str = "nlmpc", *, horizon: int = 5) -> float:
    """``sse_mm`` of ``controller`` on the noise-free fine plant at mismatch ``alpha`` (the paper's schedule)."""
    from convexmpc.study.compare import run_comparison

    _, _, results = run_comparison([controller], f"alpha:{float(alpha)!r}", horizon=horizon)
    return float(results[0].error.sse_mm)


def calibrate_alpha(
    target_mm: float | None = None,
    controller: str = "nlmpc",
    *,
    lo: float = 0.0,
    hi: float = 1.0,
    max_evaluations: int = 30,
    evaluate: Callable[[float], float] | None = None,
    log: Callable[[str], None] | None = None,
) -> Calibration:
    """Bisect on ``alpha`` in ``[lo, hi]`` until ``round(sse_mm, 3) == round(target_mm, 3)``.

    Parameters
    ----------
    target_mm
        The sse_mm to match; default: the paper's figure for ``controller`` (Table 5).
    controller
        Registry key (default ``nlmpc``).
    lo, hi
        The bracket; the target must lie between the sse_mm at its ends.
    max_evaluations
        Stop (and raise) after this many closed-loop runs.
    evaluate
        ``alpha -> sse_mm``; default :func:`sse_at` for ``controller`` (for tests).
    log
        Called with one line per evaluation (e.g. ``print``).

    Raises
    ------
    ConfigurationError
        For an unknown controller, a bracket that does not hold the target, or no match
        within ``max_evaluations``.
    """
    if controller not in CONTROLLERS:
        raise ConfigurationError(f"controller: unknown {controller!r}; expected one of {sorted(CONTROLLERS)}")
    if target_mm is None:
        row = PAPER_TABLE5.get(CONTROLLERS[controller][0])
        if row is None:
            raise ConfigurationError(f"target_mm: the paper gives no figure for {controller!r}; pass one")
        target_mm = row.sse_mm
    if not 0.0 <= lo < hi <= 1.0:
        raise ConfigurationError(f"lo, hi: expected 0 <= lo < hi <= 1, got {lo}, {hi}")
    f = evaluate if evaluate is not None else (lambda a: sse_at(a, controller))
    goal = round(float(target_mm), 3)
    evals: list[tuple[float, float]] = []

    def run(a: float) -> float:
        s = float(f(a))
        evals.append((a, s))
        if log is not None:
            log(f"alpha = {a:.5f}: {controller} sse_mm = {s:.4f}")
        return s

    s_lo, s_hi = run(lo), run(hi)
    for a, s in ((lo, s_lo), (hi, s_hi)):
        if round(s, 3) == goal:
            return Calibration(controller, goal, a, s, tuple(evals))
    if not (min(s_lo, s_hi) < goal < max(s_lo, s_hi)):
        raise ConfigurationError(
            f"lo, hi: sse_mm is {s_lo:.4f} at alpha = {lo} and {s_hi:.4f} at {hi}; the target {goal} is not between them"
        )
    rising = s_hi > s_lo
    while len(evals) < max_evaluations:
        mid = round(0.5 * (lo + hi), 5)
        if mid in (lo, hi):
            break
        s = run(mid)
        if round(s, 3) == goal:
            return Calibration(controller, goal, mid, s, tuple(evals))
        if (s < goal) == rising:
            lo = mid
        else:
            hi = mid
    raise ConfigurationError(
        f"max_evaluations: no alpha with round(sse_mm, 3) = {goal} after {len(evals)} runs (bracket [{lo}, {hi}])"
    )
