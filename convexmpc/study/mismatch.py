"""How far the fine-scale plant is from the Torricelli model: steady states and step responses.

:func:`steady_state_mismatch` holds each Table 3 steady input (from the Torricelli static
model) on the fine plant until it settles and compares the levels;
:func:`step_responses` steps each pump on both plants; :func:`plot_mismatch` draws both.
Sensor noise is off throughout (true levels are compared).
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError, missing_extra
from convexmpc.io import atomic_write_bytes
from convexmpc.study.benchmark import TABLE3_SETPOINTS
from plants.fine_params import FineEffects, FineParameters
from plants.fine_tank import BatchSimulator
from plants.quadruple_tank import QuadrupleTank

__all__ = [
    "SteadyMismatch",
    "StepResponses",
    "hold_until_settled",
    "noise_free_effects",
    "plot_mismatch",
    "steady_state_mismatch",
    "step_responses",
]

FloatArray = NDArray[np.float64]

#: The paper's (h1, h2) set-points (Table 3), m.


def noise_free_effects(effects: FineEffects | None) -> FineEffects:
    """``effects`` (default: every physical effect) without sensor noise and quantisation: true levels are compared."""
    eff = FineEffects.noise_free() if effects is None else effects
    if not isinstance(eff, FineEffects):
        raise ConfigurationError(f"effects: expected FineEffects, got {type(eff).__name__}")
    return eff.without("sensor_noise", "quantisation")


@dataclass(frozen=True, eq=False)
class SteadyMismatch:
    """Steady levels of the fine plant and of the Torricelli model under the same inputs.

    Attributes
    ----------
    setpoints : ndarray, shape (R, 2)
        ``(h1, h2)`` set-points, m.
    inputs : ndarray, shape (R, 2)
        Torricelli steady pump flows for them, m³/h (held on the fine plant).
    torricelli, fine : ndarray, shape (R, 4)
        Steady levels of each plant, m.
    residual : ndarray, shape (R,)
        Largest level change over the last 5 s of the fine simulation, m (convergence check).
    settle_time : float
        Simulated time the fine plant was run, s.
    """

    setpoints: FloatArray
    inputs: FloatArray
    torricelli: FloatArray
    fine: FloatArray
    residual: FloatArray
    settle_time: float

    @property
    def difference_mm(self) -> FloatArray:
        """Fine minus Torricelli levels, mm, shape (R, 4)."""
        return 1000.0 * (self.fine - self.torricelli)

    def table(self) -> str:
        """The comparison as a plain-text table."""
        head = "set-point (h1, h2) m | u (m³/h)       | Torricelli h1..h4 (m)       | fine h1..h4 (m)             | "
        lines = [head + "fine - Torricelli (mm)"]
        for sp, u, xt, xf, dd in zip(self.setpoints, self.inputs, self.torricelli, self.fine, self.difference_mm, strict=True):
            lines.append(
                f"({sp[0]:.2f}, {sp[1]:.2f})         | ({u[0]:.3f}, {u[1]:.3f}) | "
                + " ".join(f"{v:.3f}" for v in xt)
                + "     | "
                + " ".join(f"{v:.3f}" for v in xf)
                + "     | "
                + " ".join(f"{v:+7.1f}" for v in dd)
            )
        return "\n".join(lines)


def steady_state_mismatch(
    params: FineParameters | None = None,
    effects: FineEffects | None = None,
    *,
    setpoints: Sequence[tuple[float, float]] = TABLE3_SETPOINTS,
    tol: float = 1e-9,
    max_time: float = 50_000.0,
) -> SteadyMismatch:
    """Hold each Torricelli steady input on the fine plant until it settles; compare the levels.

    Parameters
    ----------
    params, effects
        Fine plant (defaults: :class:`FineParameters`, every physical effect on); noise and
        quantisation are switched off.
    setpoints
        ``(h1, h2)`` rows; default: the paper's Table 3.
    tol
        Settled when no level moves more than this over one 5 s step, m.
    max_time
        Give up after this much simulated time, s (``residual`` then says how far it was).
    """
    sim = BatchSimulator(params, noise_free_effects(effects))
    model = QuadrupleTank(sim.params.tank)
    rows = [model.steady_state(float(h1), float(h2)) for h1, h2 in setpoints]
    x_t = np.array([r[0] for r in rows])
    u = np.array([r[1] for r in rows])
    h, residual, settle_time = hold_until_settled(sim, u, x_t, tol=tol, max_time=max_time, chunk=200)
    return SteadyMismatch(np.array(setpoints, dtype=np.float64), u, x_t, h, residual, settle_time)


def hold_until_settled(
    sim: BatchSimulator, u: FloatArray, start: FloatArray, *, tol: float, max_time: float, chunk: int = 100
) -> tuple[FloatArray, FloatArray, float]:
    """Hold every input row of ``u`` (B, 2) on ``sim`` from the levels ``start`` (B, 4) until it settles.

    Runs ``chunk`` steps at a time until no level of any run moves more than ``tol`` over
    one step, or ``max_time`` seconds have been simulated.

    Returns
    -------
    levels, residual, seconds
        The final levels (B, 4), each run's largest change over the last step (B,), the
        simulated time.
    """
    sim.reset(start)
    block = np.broadcast_to(u, (chunk, *u.shape))
    steps = round(max_time / sim.dt)
    done = 0
    while True:
        true, _ = sim.run(block)
        done += chunk
        residual = np.abs(true[-1] - true[-2]).max(axis=1)
        if done >= steps or residual.max() <= tol:
            return true[-1].copy(), residual, done * sim.dt


@dataclass(frozen=True, eq=False)
class StepResponses:
    """Responses of both plants to a step on each pump, from each plant's equilibrium at the same input.

    Attributes
    ----------
    t : ndarray, shape (K+1,)
        Time since the step, s.
    u0 : ndarray, shape (2,)
        Operating input (Torricelli steady input of ``setpoint``), m³/h.
    step : float
        Step size added to one pump, m³/h.
    torricelli, fine : ndarray, shape (2, K+1, 4)
        Levels after a step on pump a (index 0) and on pump b (index 1), m.
    """

    t: FloatArray
    u0: FloatArray
    step: float
    torricelli: FloatArray
    fine: FloatArray

    def deviation_mm(self, which: str) -> FloatArray:
        """Level change since the step, mm, for ``which`` = ``"torricelli"`` or ``"fine"``."""
        if which not in ("torricelli", "fine"):
            raise ConfigurationError(f"which: expected 'torricelli' or 'fine', got {which!r}")
        x = getattr(self, which)
        return 1000.0 * (x - x[:, :1, :])


def step_responses(
    params: FineParameters | None = None,
    effects: FineEffects | None = None,
    *,
    setpoint: tuple[float, float] = (0.65, 0.65),
    step: float = 0.3,
    duration: float = 2000.0,
) -> StepResponses:
    """Step each pump by ``step`` m³/h on both plants, each starting from its equilibrium under ``u0``.

    Starting each plant at its own equilibrium for the same input shows only the step
    response (gain, time constants, pump lag), not the fine plant's drift from the
    Torricelli steady state (that is :func:`steady_state_mismatch`).
    """
    if not (np.isfinite(step) and step != 0.0):
        raise ConfigurationError(f"step: expected a finite non-zero flow step in m³/h, got {step!r}")
    settled = steady_state_mismatch(params, effects, setpoints=[setpoint])
    model = QuadrupleTank(FineParameters().tank if params is None else params.tank)
    u0 = settled.inputs[0]
    k = round(duration / model.dt)
    steps = u0[None, :] + np.diag([step, step])
    if (steps > model.u_max).any() or (steps < model.u_min).any():
        raise ConfigurationError(f"step: u0 + step = {steps.tolist()} leaves the pump range {model.u_max.tolist()}")
    tor = np.empty((k + 1, 2, 4))
    tor[0] = settled.torricelli[0]
    for i in range(k):
        tor[i + 1] = model.step(tor[i], steps)
    sim = BatchSimulator(params, noise_free_effects(effects))
    sim.reset(np.repeat(settled.fine, 2, axis=0))
    fine, _ = sim.run(np.broadcast_to(steps, (k, 2, 2)))
    fine = np.concatenate([np.repeat(settled.fine, 2, axis=0)[None], fine])
    return StepResponses(
        np.arange(k + 1, dtype=np.float64) * model.dt, u0, float(step), tor.transpose(1, 0, 2), fine.transpose(1, 0, 2)
    )


def plot_mismatch(
    path: str | os.PathLike[str],
    params: FineParameters | None = None,
    effects: FineEffects | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Write a PNG: steady-state level differences and step responses of both plants.

    The file is written atomically; an existing file is replaced only with ``overwrite``.
    """
    target = Path(path)
    if target.exists() and not overwrite:
        raise ConfigurationError(f"path: {target} exists; pass overwrite=True to replace it")
    try:
        import matplotlib
    except ImportError as exc:
        raise missing_extra("matplotlib", "plot", "the mismatch figure") from exc

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steady = steady_state_mismatch(params, effects)
    resp = step_responses(params, effects)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    diff = steady.difference_mm
    width = 0.2
    for j in range(4):
        axes[0].bar(np.arange(len(diff)) + (j - 1.5) * width, diff[:, j], width, label=f"tank {j + 1}")
    axes[0].set_xticks(range(len(diff)), [f"({a:.2f}, {b:.2f})" for a, b in steady.setpoints])
    axes[0].axhline(0.0, color="k", lw=0.8)
    axes[0].set_xlabel("set-point (h1, h2) [m], Torricelli steady input held")
    axes[0].set_ylabel("fine - Torricelli steady level [mm]")
    axes[0].set_title("Steady-state mismatch (Table 3 inputs)")
    axes[0].legend()
    tor, fine = resp.deviation_mm("torricelli"), resp.deviation_mm("fine")
    for p, name in enumerate(("a", "b")):
        ax = axes[p + 1]
        for j in range(4):
            (line,) = ax.plot(resp.t, fine[p, :, j], label=f"h{j + 1} fine")
            ax.plot(resp.t, tor[p, :, j], "--", color=line.get_color(), label=f"h{j + 1} Torricelli")
        ax.set_xlabel("time since step [s]")
        ax.set_ylabel("level change [mm]")
        ax.set_title(f"Step {resp.step:+g} m³/h on pump {name}")
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle(
        "Fine plant (solid) vs Torricelli model (dashed); steps from each plant's equilibrium at "
        f"u0 = ({resp.u0[0]:.3f}, {resp.u0[1]:.3f}) m³/h"
    )
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(target, buf.getvalue(), overwrite=True)  # existence was checked above
    return target
