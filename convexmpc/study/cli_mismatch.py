"""The mismatch sub-commands of ``convexmpc``: ``calibrate``, ``mismatch-sweep`` and ``side-by-side``.

Kept beside :mod:`convexmpc.study.cli` (which registers them) so that the main parser stays
one page per job.
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

from convexmpc.errors import ConfigurationError

__all__ = ["add_parsers", "run"]

COMMANDS: tuple[str, ...] = ("calibrate", "mismatch-sweep", "side-by-side")


def add_parsers(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``calibrate``, ``mismatch-sweep`` and ``side-by-side`` to the sub-command parsers ``sub``."""
    from convexmpc.study.registry import CONTROLLERS

    cal = sub.add_parser(
        "calibrate",
        help="find the mismatch alpha at which a controller's sse_mm equals the paper's (the 'paper' preset)",
        description=(
            "Bisect on the mismatch dial alpha (0: the Torricelli model's steady states, 1: the rig) with the "
            "project's own comparison (noise-free plant alpha:A, the paper's schedule) until the controller's "
            "sse_mm, rounded to 3 decimals, equals the target (default: NLMPC and the paper's 2.720 mm). This is "
            "how the 'paper' preset was calibrated; every evaluation is printed and recorded."
        ),
    )
    cal.add_argument("--controller", default="nlmpc", choices=sorted(CONTROLLERS), help="controller (default nlmpc)")
    cal.add_argument("--target", type=float, default=None, help="sse_mm to match (default: the paper's, Table 5)")
    cal.add_argument("--lo", type=float, default=0.0, help="lower end of the alpha bracket (default 0)")
    cal.add_argument("--hi", type=float, default=1.0, help="upper end of the alpha bracket (default 1)")
    cal.add_argument("--json", metavar="PATH", help="also write the record as JSON to PATH")
    cal.add_argument("--force", action="store_true", help="allow --json to replace an existing file")

    from convexmpc.study.sweep import DEFAULT_ALPHAS, SWEEP_CONTROLLERS

    swp = sub.add_parser(
        "mismatch-sweep",
        help="sse_mm of the controllers as a function of the mismatch alpha (table, figure, docs/mismatch.md)",
        description=(
            "For each alpha, identify a network on the noise-free plant alpha:A (generate-data and identify with the "
            "quick profile and one architecture), run each controller over the paper's schedule on that plant, and "
            "compute the plant's own steady floor (steady-bound). Cells run on a concurrent.futures executor (local "
            "processes, or a Dask cluster with --dask); finished cells are kept in --results and skipped on a rerun, "
            "so an interrupted sweep resumes. Writes the table and a log-scale figure (sse_mm vs alpha)."
        ),
    )
    swp.add_argument(
        "--alphas",
        default=",".join(f"{a:g}" for a in DEFAULT_ALPHAS),
        help=f"comma-separated mismatches in [0, 1] (default {','.join(f'{a:g}' for a in DEFAULT_ALPHAS)})",
    )
    swp.add_argument(
        "--controllers",
        default=",".join(SWEEP_CONTROLLERS),
        help=f"comma-separated controllers, from {', '.join(CONTROLLERS)} (default {','.join(SWEEP_CONTROLLERS)})",
    )
    swp.add_argument("--work", default="mismatch-sweep", metavar="DIR", help="folder for data sets, networks, results")
    swp.add_argument("--results", default=None, metavar="PATH", help="results file (default DIR/results.json); resumed")
    swp.add_argument("--figure", default=None, metavar="PATH", help="also write the figure (PNG) to PATH")
    swp.add_argument(
        "--markdown",
        default=None,
        metavar="PATH",
        help="also write the table to PATH (between '<!-- mismatch-sweep:start -->' and ':end -->' if present)",
    )
    swp.add_argument("--profile", default="quick", choices=("quick", "paper"), help="identification profile (default quick)")
    swp.add_argument("--hidden", default="15,15,15", metavar="SIZES", help="the one architecture (default 15,15,15)")
    swp.add_argument("--no-bound", action="store_true", help="skip the plant's steady floor (steady-bound) per alpha")
    swp.add_argument("--schedule", default="paper", choices=("paper", "wide"), help="set-point schedule (default: paper Table 3)")
    swp.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    swp.add_argument("--dask", metavar="ADDRESS", default=None, help="run the cells on the Dask cluster at ADDRESS")
    swp.add_argument("--force", action="store_true", help="allow --figure and --markdown to replace existing files")
    swp.add_argument("--no-progress", action="store_true", help="no progress bar")

    sbs = sub.add_parser(
        "side-by-side",
        help="Figures 2-5 of several comparison reports side by side (e.g. the paper preset beside the rig)",
        description=(
            "Read the reports written by 'convexmpc compare --out DIR' (results.json and the trajectory CSVs) and "
            "draw each of Figures 2-5 once, one column per report, every controller in its own colour and line style."
        ),
    )
    sbs.add_argument("reports", nargs="+", metavar="DIR", help="report folders, one column each, left to right")
    sbs.add_argument("--out", required=True, metavar="DIR", help="folder for the figures")
    sbs.add_argument("--suffix", default="side_by_side", help="file names fig2_h1_h2_SUFFIX.png, ... (default side_by_side)")
    sbs.add_argument("--force", action="store_true", help="replace existing figures")


def run(args: argparse.Namespace) -> int:
    """Run the sub-command ``args.command`` (one of :data:`COMMANDS`)."""
    if args.command == "calibrate":
        return _calibrate(args)
    if args.command == "side-by-side":
        from convexmpc.study.side_by_side import plot_side_by_side, read_report

        for path in plot_side_by_side([read_report(r) for r in args.reports], args.out, suffix=args.suffix, overwrite=args.force):
            print(f"wrote {path}")
        return 0
    return _sweep(args)


def _refuse_existing(option: str, path: str | None, force: bool) -> None:
    if path and Path(path).exists() and not force:
        raise ConfigurationError(f"{option}: {path} exists; pass --force to replace it")


def _calibrate(args: argparse.Namespace) -> int:
    from convexmpc.io import write_json
    from convexmpc.study.calibrate import calibrate_alpha

    _refuse_existing("--json", args.json, args.force)
    cal = calibrate_alpha(args.target, args.controller, lo=args.lo, hi=args.hi, log=lambda line: print(line, flush=True))
    print(f"{args.controller}: sse_mm = {cal.sse_mm:.4f} at alpha = {cal.alpha:.5f} ({len(cal.evaluations)} closed-loop runs)")
    if args.json:
        data = {**cal.to_dict(), "python": platform.python_version()}
        print(f"wrote {write_json(args.json, data, overwrite=args.force)}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from convexmpc.study.sweep import SweepConfig, format_sweep_table, plot_sweep, run_sweep, write_sweep_markdown

    _refuse_existing("--figure", args.figure, args.force)
    if args.markdown and Path(args.markdown).exists() and not args.force:
        from convexmpc.study.sweep import has_markers

        if not has_markers(Path(args.markdown)):
            raise ConfigurationError(f"--markdown: {args.markdown} exists and holds no sweep markers; pass --force")
    try:
        alphas = tuple(float(a) for a in args.alphas.split(",") if a.strip())
        hidden = tuple(int(v) for v in args.hidden.split(","))
    except ValueError as exc:
        raise ConfigurationError(f"--alphas, --hidden: expected comma-separated numbers ({exc})") from exc
    controllers = tuple(k.strip().lower() for k in args.controllers.split(",") if k.strip())
    from convexmpc.study.benchmark import PAPER_LEVELS, WIDE_LEVELS

    config = SweepConfig(
        alphas=alphas,
        controllers=controllers,
        profile=args.profile,
        hidden=hidden,
        bound=not args.no_bound,
        levels=WIDE_LEVELS if args.schedule == "wide" else PAPER_LEVELS,
    )
    work = Path(args.work)
    results = Path(args.results) if args.results else work / "results.json"
    sweep = run_sweep(config, work, results, workers=args.workers, address=args.dask, progress=not args.no_progress)
    print(format_sweep_table(sweep))
    print(f"wall time: {sweep.wall_s:.0f} s this run ({sweep.cells_run} cells run, {sweep.cells_kept} kept from {results})")
    if args.figure:
        print(f"wrote {plot_sweep(sweep, args.figure, overwrite=args.force)}")
    if args.markdown:
        print(f"wrote {write_sweep_markdown(sweep, args.markdown, overwrite=args.force)}")
    return 0
