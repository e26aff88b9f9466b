"""Figures 2-5, trajectory CSVs and a Markdown report of a comparison run."""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from convexmpc.errors import ConfigurationError, missing_extra
from convexmpc.io import atomic_write_bytes, atomic_write_text
from convexmpc.sim.schedule import Schedule
from convexmpc.study.benchmark import PAPER_TABLE5
from convexmpc.study.compare import ControllerResult

__all__ = ["FIGURES", "existing_report_files", "plot_levels", "plot_phase", "write_report", "write_trajectory_csv"]

#: file name -> (caption, kind, tank indices)
FIGURES: dict[str, tuple[str, str, tuple[int, int]]] = {
    "fig2_h1_h2.png": ("Fig. 2: h1 and h2 over time, with their references", "time", (0, 1)),
    "fig3_h3_h4.png": ("Fig. 3: h3 and h4 over time, with their references", "time", (2, 3)),
    "fig4_h2_vs_h1.png": ("Fig. 4: h2 over h1 (state trajectory), with the set-points", "phase", (0, 1)),
    "fig5_h4_vs_h3.png": ("Fig. 5: h4 over h3 (state trajectory), with the set-points", "phase", (2, 3)),
}

#: colour and line style per controller (distinct styles, so overlapping curves stay visible)
_STYLE = {
    "LMPC": ("tab:blue", "-"),
    "LTV-MPC": ("tab:orange", "--"),
    "NLMPC": ("tab:green", "-."),
    "NN-MPC": ("tab:red", ":"),
}


def _style(name: str) -> dict[str, object]:
    base = name.split("+")[0]
    colour, ls = _STYLE.get(base, ("tab:gray", "-"))
    return {"color": colour, "ls": ls if "+" not in name else (0, (1, 1))}


def _slug(name: str) -> str:
    return name.lower().replace("-", "").replace("+", "_").replace(" ", "_")


def write_trajectory_csv(result: ControllerResult, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """One row per sample: time, true and measured levels, inputs, references, step time."""
    tr = result.trajectory
    k = tr.u.shape[0]
    nan_u = np.full((1, tr.u.shape[1]), np.nan)
    cols = [
        tr.t[:, None],
        tr.x,
        tr.y,
        np.vstack([tr.u, nan_u]),
        np.vstack([tr.x_ref, np.full((1, tr.x_ref.shape[1]), np.nan)]),
        np.vstack([tr.u_ref, nan_u]),
        np.append(tr.step_time * 1e3, np.nan)[:, None],
    ]
    header = (
        "t_s,h1_m,h2_m,h3_m,h4_m,y1_m,y2_m,y3_m,y4_m,qa_m3h,qb_m3h,"
        "h1_ref_m,h2_ref_m,h3_ref_m,h4_ref_m,qa_ref_m3h,qb_ref_m3h,step_ms"
    )
    buf = io.StringIO()
    np.savetxt(buf, np.hstack(cols), delimiter=",", header=header, comments="", fmt="%.9g")
    if k + 1 != tr.t.size:  # pragma: no cover - Trajectory invariant
        raise ValueError("trajectory: inconsistent lengths")
    return atomic_write_text(path, buf.getvalue(), overwrite=overwrite)


def _figure() -> Any:
    try:
        import matplotlib
    except ImportError as exc:
        raise missing_extra("matplotlib", "plot", "the report's figures") from exc

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_levels(
    results: Sequence[ControllerResult], tanks: tuple[int, int], path: str | os.PathLike[str], *, overwrite: bool = True
) -> Path:
    """Two stacked panels: level of each tank over time for every controller, with the reference.

    The PNG is written atomically; with ``overwrite=False`` an existing file raises
    :class:`ConfigurationError` (figures replace their file by default).
    """
    plt = _figure()
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for ax, i in zip(axes, tanks, strict=True):
        ref = results[0].trajectory
        ax.step(ref.t[:-1], ref.x_ref[:, i], where="post", color="k", ls="--", lw=1.2, label="reference")
        for r in results:
            ax.plot(r.trajectory.t, r.trajectory.x[:, i], lw=1.3, label=r.name, **_style(r.name))
        ax.set_ylabel(f"h{i + 1} (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"Water levels h{tanks[0] + 1} and h{tanks[1] + 1}")
    fig.tight_layout()
    return _save(fig, plt, path, overwrite)


def plot_phase(
    results: Sequence[ControllerResult],
    tanks: tuple[int, int],
    schedule: Schedule,
    path: str | os.PathLike[str],
    *,
    overwrite: bool = True,
) -> Path:
    """State trajectory ``h_j`` over ``h_i`` for every controller, set-points marked (written as :func:`plot_levels`)."""
    plt = _figure()
    i, j = tanks
    fig, ax = plt.subplots(figsize=(6.5, 6))
    for r in results:
        ax.plot(r.trajectory.x[:, i], r.trajectory.x[:, j], lw=1.2, label=r.name, **_style(r.name))
    pts = np.array([seg.x_ref[[i, j]] for seg in schedule.segments])
    ax.plot(pts[:, 0], pts[:, 1], "kx", ms=10, mew=2, label="set-points")
    x0 = results[0].trajectory.x[0]
    ax.plot(x0[i], x0[j], "ko", mfc="none", ms=8, label="start")
    ax.set_xlabel(f"h{i + 1} (m)")
    ax.set_ylabel(f"h{j + 1} (m)")
    ax.set_title(f"h{j + 1} over h{i + 1}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, plt, path, overwrite)


def _save(fig: Any, plt: Any, path: str | os.PathLike[str], overwrite: bool) -> Path:
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110)
    finally:
        plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)


def existing_report_files(out: str | os.PathLike[str]) -> list[Path]:
    """Files of a comparison report already in the folder ``out``.

    Parameters
    ----------
    out
        The report folder (it need not exist).

    Returns
    -------
    list of Path
        ``report.md``, ``results.json``, the figures of :data:`FIGURES` and any
        ``trajectory_*.csv`` present in ``out``, sorted; empty when there are none.
    """
    folder = Path(out)
    if not folder.is_dir():
        return []
    named = [folder / n for n in ("report.md", "results.json", *FIGURES)]
    return sorted({*(p for p in named if p.exists()), *folder.glob("trajectory_*.csv")})


def write_report(
    results: Sequence[ControllerResult],
    schedule: Schedule,
    out: str | os.PathLike[str],
    *,
    plant_name: str,
    table: str,
    overwrite: bool = False,
) -> Path:
    """Write the CSVs, Figures 2-5 and ``report.md`` into the folder ``out``; return the report path.

    Every file is written atomically; ``report.md`` comes last.

    Parameters
    ----------
    results, schedule
        The comparison run.
    out
        The folder (created if missing).
    plant_name, table
        What the report says about the plant, and the printed results table.
    overwrite
        Replace the files of an earlier report; otherwise a folder holding any report file
        (see :func:`existing_report_files`, ``results.json`` excepted since the caller
        writes it) raises before anything is written.

    Returns
    -------
    Path
        ``out/report.md``.

    Raises
    ------
    ConfigurationError
        If report files exist and ``overwrite`` is false.
    """
    folder = Path(out)
    report = folder / "report.md"
    existing = [p for p in existing_report_files(folder) if p.name != "results.json"]
    if existing and not overwrite:
        raise ConfigurationError(
            f"out: {folder} already holds a report ({', '.join(p.name for p in existing[:3])}); pass --force to replace it"
        )
    folder.mkdir(parents=True, exist_ok=True)
    for r in results:
        write_trajectory_csv(r, folder / f"trajectory_{_slug(r.name)}.csv", overwrite=overwrite)
    for name, (_, kind, tanks) in FIGURES.items():
        if kind == "time":
            plot_levels(results, tanks, folder / name, overwrite=overwrite)
        else:
            plot_phase(results, tanks, schedule, folder / name, overwrite=overwrite)
    lines = [
        "# Four MPCs on the quadruple tank: comparison report",
        "",
        f"Plant: **{plant_name}**. Schedule: the paper's Table 3 ({schedule.duration:.0f} s, dt = 5 s), "
        "initial levels 0.6 m. `sse_mm`: mean |h - h_ref| over the last 600 s of each segment and all four "
        "tanks, averaged over segments (mm, true levels). Step times: wall time of `controller.step` alone.",
        "",
        "```",
        table,
        "```",
        "",
        "Paper (Table 5, Julia/JuMP/Ipopt on a Modelica plant): "
        + ", ".join(f"{k} {v.sse_mm} mm / {v.step_s} s" for k, v in PAPER_TABLE5.items())
        + ".",
        "",
    ]
    for name, (caption, _, _) in FIGURES.items():
        lines += [f"![{caption}]({name})", "", f"*{caption}*", ""]
    lines += ["Trajectories: " + ", ".join(f"[{r.name}](trajectory_{_slug(r.name)}.csv)" for r in results), ""]
    return atomic_write_text(report, "\n".join(lines), overwrite=overwrite)
