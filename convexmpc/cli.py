"""The ``convexmpc`` command line."""

from __future__ import annotations

import argparse
import platform
import sys
from collections.abc import Sequence
from pathlib import Path

from convexmpc.errors import ConfigurationError, ConvexMPCError

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``convexmpc`` (one sub-command per job)."""
    from convexmpc.compare import CONTROLLERS, PLANTS

    parser = argparse.ArgumentParser(
        prog="convexmpc",
        description="Model predictive control on sparse QPs (OSQP): the four-MPC quadruple-tank comparison.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    cmp_ = sub.add_parser(
        "compare",
        help="run the controllers on the paper's benchmark schedule and print Table 5",
        description=(
            "Run each controller in closed loop on the quadruple tank over the paper's 12,000 s schedule "
            "(Table 3 references, x0 = 0.6 m in every tank), print the average steady-state error (sse_mm: "
            "mean |h - h_ref| over the last 600 s of each segment, all tanks, mm) and the wall time of "
            "controller.step (mean, median, p95, ms) beside the paper's Table 5."
        ),
    )
    cmp_.add_argument(
        "--controllers",
        default=",".join(CONTROLLERS),
        help=f"comma-separated controllers to run, from {', '.join(CONTROLLERS)} (default: all)",
    )
    cmp_.add_argument(
        "--plant",
        default="torricelli",
        choices=sorted(PLANTS),
        help="simulated plant (default: torricelli, the controllers' own model)",
    )
    cmp_.add_argument("--horizon", type=int, default=5, help="prediction horizon N in samples of 5 s (default: 5)")
    cmp_.add_argument("--json", metavar="PATH", help="also write the results as JSON to PATH")
    cmp_.add_argument("--force", action="store_true", help="allow --json to replace an existing file")
    cmp_.add_argument("--progress", action="store_true", help="show a progress bar per controller")
    return parser


def _compare(args: argparse.Namespace) -> int:
    from convexmpc.compare import format_table, result_to_json, run_comparison
    from convexmpc.io import write_json

    keys = [k.strip().lower() for k in args.controllers.split(",") if k.strip()]
    if not keys:
        raise ConfigurationError(f"controllers: expected at least one controller name, got {args.controllers!r}")
    if args.json and Path(args.json).exists() and not args.force:
        raise ConfigurationError(f"--json: {args.json} exists; pass --force to replace it")
    _plant, schedule, results = run_comparison(keys, args.plant, horizon=args.horizon, progress=args.progress)
    print(f"plant: {args.plant}   schedule: paper Table 3, {schedule.duration:.0f} s, dt = 5 s, N = {args.horizon}")
    print(format_table(results))
    print("paper columns: Table 5 of the study (Julia/JuMP/Ipopt, Modelica plant), for comparison only")
    if args.json:
        data = {
            "plant": args.plant,
            "horizon": args.horizon,
            "duration_s": schedule.duration,
            "python": platform.python_version(),
            "controllers": {r.name: result_to_json(r) for r in results},
        }
        path = write_json(args.json, data, overwrite=args.force)
        print(f"wrote {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``convexmpc`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "compare":
            return _compare(args)
    except ConvexMPCError as exc:
        print(f"convexmpc: error: {exc}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")  # pragma: no cover
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
