"""Figures 2-5 of two (or more) comparison reports side by side, e.g. the ``paper`` preset beside the rig.

Reads what ``convexmpc compare --out DIR`` wrote (``results.json`` for the plant's label and
the controllers, ``trajectory_*.csv`` for the levels and references) and draws each of the
paper's Figures 2-5 once, one column per report, every controller in its own colour and
line style (:func:`convexmpc.study.report._style`), so that the differences the paper
describes between plants can be seen, or their absence stated.  Under each level of the
time plots (Figures 2, 3) a panel shows its error ``h - h_ref`` in mm (within
:data:`ERROR_RANGE_MM`): the steady offsets the metric counts, invisible at the scale of the levels.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError
from convexmpc.study.report import FIGURES, _figure, _save, _slug, _style

__all__ = ["ReportRun", "plot_side_by_side", "read_report", "side_by_side_names"]

FloatArray = NDArray[np.float64]

#: The error panels under each level show h - h_ref within +- this many mm (the steady offsets).
ERROR_RANGE_MM = 40.0


@dataclass(frozen=True, eq=False)
class ReportRun:
    """The trajectories of one comparison report.

    Attributes
    ----------
    label : str
        The plant, as the report names it.
    names : tuple of str
        Controller display names, in the report's order.
    t : ndarray, shape (K+1,)
        Sample times, s.
    x : ndarray, shape (C, K+1, 4)
        True levels per controller, m.
    x_ref : ndarray, shape (K, 4)
        References, m (the same for every controller).
    """

    label: str
    names: tuple[str, ...]
    t: FloatArray
    x: FloatArray
    x_ref: FloatArray


def read_report(folder: str | os.PathLike[str]) -> ReportRun:
    """Read the report that ``convexmpc compare --out folder`` wrote.

    Raises
    ------
    ConfigurationError
        If ``folder`` holds no ``results.json`` or misses a controller's trajectory CSV.
    """
    root = Path(folder)
    res = root / "results.json"
    if not res.is_file():
        raise ConfigurationError(f"folder: {root} holds no results.json; write it with 'convexmpc compare --out {root}'")
    data = json.loads(res.read_text(encoding="utf-8"))
    names = tuple(data["controllers"])
    label = str(data.get("plant_label") or data.get("plant"))
    xs, t, ref = [], None, None
    for name in names:
        csv = root / f"trajectory_{_slug(name)}.csv"
        if not csv.is_file():
            raise ConfigurationError(f"folder: {csv} is missing (the report lists {name})")
        arr = np.loadtxt(csv, delimiter=",", skiprows=1)
        t, ref = arr[:, 0], arr[:-1, 11:15]
        xs.append(arr[:, 1:5])
    if t is None or ref is None:
        raise ConfigurationError(f"folder: the report in {root} lists no controller")
    return ReportRun(label, names, t, np.array(xs), ref)


def side_by_side_names(suffix: str) -> dict[str, str]:
    """File names of the side-by-side figures: ``fig2_h1_h2.png`` -> ``fig2_h1_h2_<suffix>.png``, ..."""
    return {name: name.replace(".png", f"_{suffix}.png") for name in FIGURES}


def plot_side_by_side(
    runs: Sequence[ReportRun], out: str | os.PathLike[str], *, suffix: str = "side_by_side", overwrite: bool = False
) -> list[Path]:
    """Write Figures 2-5 with one column per report of ``runs`` into the folder ``out``; return the paths.

    Each PNG is written atomically; an existing one is replaced only with ``overwrite``.
    """
    if not runs:
        raise ConfigurationError("runs: expected at least one report")
    plt = _figure()
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, target in side_by_side_names(suffix).items():
        caption, kind, (i, j) = FIGURES[name]
        if kind == "time":
            fig, axes = plt.subplots(
                4,
                len(runs),
                figsize=(6.5 * len(runs), 11),
                sharex=True,
                sharey="row",
                squeeze=False,
                gridspec_kw={"height_ratios": [2, 1, 2, 1]},
            )
            for col, run in enumerate(runs):
                for row, k in enumerate((i, j)):
                    ax, err = axes[2 * row, col], axes[2 * row + 1, col]
                    ax.step(run.t[:-1], run.x_ref[:, k], where="post", color="k", ls="--", lw=1.2, label="reference")
                    err.axhline(0.0, color="k", ls="--", lw=1.0)
                    for c, cname in enumerate(run.names):
                        ax.plot(run.t, run.x[c, :, k], lw=1.3, label=cname, **_style(cname))
                        err.plot(run.t[1:], 1e3 * (run.x[c, 1:, k] - run.x_ref[:, k]), lw=1.1, **_style(cname))
                    ax.set_ylabel(f"h{k + 1} (m)")
                    err.set_ylabel(f"h{k + 1} - ref (mm)")
                    err.set_ylim(-ERROR_RANGE_MM, ERROR_RANGE_MM)
                    for a in (ax, err):
                        a.grid(alpha=0.3)
                axes[0, col].set_title(run.label, fontsize=9)
                axes[-1, col].set_xlabel("time (s)")
            axes[0, 0].legend(loc="best", fontsize=8, ncol=3)
        else:
            fig, axes = plt.subplots(1, len(runs), figsize=(6 * len(runs), 5.8), sharex=True, sharey=True, squeeze=False)
            for col, run in enumerate(runs):
                ax = axes[0, col]
                for c, cname in enumerate(run.names):
                    ax.plot(run.x[c, :, i], run.x[c, :, j], lw=1.2, label=cname, **_style(cname))
                pts = np.unique(run.x_ref[:, [i, j]], axis=0)
                ax.plot(pts[:, 0], pts[:, 1], "kx", ms=10, mew=2, label="set-points")
                ax.set_xlabel(f"h{i + 1} (m)")
                ax.set_ylabel(f"h{j + 1} (m)")
                ax.set_title(run.label, fontsize=9)
                ax.grid(alpha=0.3)
            axes[0, 0].legend(loc="best", fontsize=8)
        fig.suptitle(caption)
        fig.tight_layout()
        written.append(_save(fig, plt, folder / target, overwrite))
    return written
