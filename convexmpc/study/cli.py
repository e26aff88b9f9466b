"""The ``convexmpc`` command line."""

from __future__ import annotations

import argparse
import platform
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from convexmpc.errors import ConfigurationError, ConvergenceWarning, ConvexMPCError
from convexmpc.study import cli_mismatch
from convexmpc.study.cli_checks import OneLineParser, check_count, check_days, check_seed, check_writable, install_notes

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``convexmpc`` (one sub-command per job)."""
    from convexmpc.study.benchmark import SCHEDULES
    from convexmpc.study.registry import CONTROLLERS, DEFAULT_CONTROLLERS, DEFAULT_PLANT, PLANT_KEYS
    from convexmpc.study.scenarios import FAULT_PLANTS, FAULT_SCENARIOS

    parser = OneLineParser(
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
        default=",".join(DEFAULT_CONTROLLERS),
        help=(
            f"comma-separated controllers to run, from {', '.join(CONTROLLERS)} "
            f"(default: {','.join(DEFAULT_CONTROLLERS)}; '+of' adds disturbance estimation and a target for h1, h2; "
            "'+of4' and '+ofl1' target all four levels, in least squares and in mean absolute error)"
        ),
    )
    cmp_.add_argument(
        "--plant",
        default=DEFAULT_PLANT,
        metavar="PLANT",
        help=(
            f"simulated plant: {', '.join(sorted(PLANT_KEYS))}, alpha:A (the fine plant at mismatch A in [0, 1]) or "
            "fmu:PATH (an FMU exported by 'convexmpc export-fmu'); default: paper, the fine-scale plant at the mismatch "
            "calibrated on NLMPC's 2.720 mm (rig, alias fine: the full fine-scale plant, alpha = 1)"
        ),
    )
    cmp_.add_argument(
        "--schedule",
        default="paper",
        choices=tuple(SCHEDULES),
        help="set-point schedule: paper (Table 3, default) or wide (set-points from 0.22 m to 1.2 m, 18,000 s)",
    )
    cmp_.add_argument(
        "--network",
        metavar="STEM",
        default=None,
        help="NN-MPC's network (default: the one shipped for the plant, else the rig's); refused if identified on another plant",
    )
    cmp_.add_argument("--noise", action="store_true", help="switch the fine plant's level-sensor noise and quantisation on")
    cmp_.add_argument(
        "--workers",
        type=int,
        default=1,
        help="local processes running the controllers' closed loops side by side (default 1: one after another); the "
        "errors are the same, but parallel loops share the cores, so their step times are not comparable",
    )
    cmp_.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    cmp_.add_argument(
        "--out", metavar="DIR", help="also write results.json, per-controller trajectory CSVs, Figures 2-5 and report.md to DIR"
    )
    cmp_.add_argument("--horizon", type=int, default=5, help="prediction horizon N in samples of 5 s (default: 5)")
    cmp_.add_argument("--json", metavar="PATH", help="also write the results as JSON to PATH")
    cmp_.add_argument("--force", action="store_true", help="allow --json and --out to replace existing files")
    cmp_.add_argument("--progress", action="store_true", help="show a progress bar per controller")

    flt = sub.add_parser(
        "faults",
        help="run the controllers through the fault scenarios and print the fault table",
        description=(
            "Run each controller in closed loop over the paper's 12,000 s schedule once per fault scenario (pump "
            "degradation and failure, a stuck three-way valve, a leak, a sensor noise burst, a sensor dropout) and "
            "print, per (scenario, controller): sse_mm, the mean |h - h_ref| over the run, seconds with a true level "
            "outside the state bounds, fallbacks taken, missing readings (held at their last value), the largest "
            "input-bound violation and non-finite inputs (both must be 0), and the median and largest controller.step "
            "time."
        ),
    )
    flt.add_argument(
        "--controllers",
        default=",".join(DEFAULT_CONTROLLERS),
        help=f"comma-separated controllers, from {', '.join(CONTROLLERS)} (default: {','.join(DEFAULT_CONTROLLERS)})",
    )
    flt.add_argument(
        "--scenarios",
        default=",".join(FAULT_SCENARIOS),
        help=f"comma-separated scenarios, from {', '.join(FAULT_SCENARIOS)} (default: all; see docs/faults.md)",
    )
    flt.add_argument(
        "--plant",
        default="fine",
        choices=FAULT_PLANTS,
        help="simulated plant: fine (the noise-free fine-scale tank, default) or torricelli",
    )
    flt.add_argument("--horizon", type=int, default=5, help="prediction horizon N in samples of 5 s (default: 5)")
    flt.add_argument("--seed", type=int, default=0, help="seed of the noise bursts (default 0)")
    flt.add_argument("--json", metavar="PATH", help="also write the results as JSON to PATH")
    flt.add_argument(
        "--markdown",
        metavar="PATH",
        help=(
            "also write the table as markdown to PATH; in an existing file that holds the markers "
            "'<!-- faults-table:start -->' and '<!-- faults-table:end -->' only the text between them is replaced"
        ),
    )
    flt.add_argument("--force", action="store_true", help="allow --json and --markdown to replace existing files")
    flt.add_argument("--progress", action="store_true", help="show a progress bar per run")
    flt.add_argument(
        "--workers",
        type=int,
        default=1,
        help="local processes running the (scenario, controller) pairs side by side (default 1: one after another; "
        "parallel runs share the cores, so their step times are not comparable)",
    )

    bnd = sub.add_parser(
        "steady-bound",
        help="the least 4-tank steady-state error (sse_mm) constant inputs leave on the fine plant",
        description=(
            "For each set-point segment of the paper's schedule, search the constant pump commands whose steady state "
            "on the noise-free fine plant has the least mean |h - h_ref| over the four tanks (grids over the input box, "
            "every run held on the plant until it settles, then Newton on each pair of levels), and print them: two "
            "pumps cannot set four levels, so with steady inputs no controller's sse_mm on the noise-free fine plant "
            "goes below this figure (up to the search, which tests check against random inputs). About a minute."
        ),
    )
    bnd.add_argument("--plant", default="rig", metavar="PLANT", help="fine plant: rig (default, alias fine), paper or alpha:A")
    bnd.add_argument("--json", metavar="PATH", help="also write the bound as JSON to PATH")
    bnd.add_argument("--force", action="store_true", help="allow --json to replace an existing file")

    gen = sub.add_parser(
        "generate-data",
        help="simulate the identification experiment (paper Table 2) on the fine plant and write a data set",
        description=(
            "Excite both pumps with a PRBS (switching every 500 s between q_min and q_max), then random constant "
            "levels (uniform, held 1200 s), on the fine-scale plant (--plant; the rig by default, with every effect on, "
            "sensor noise and quantisation included), sampled every 5 s. Writes OUT/inputs.npy (rows cat(u_k, y_k)), "
            "OUT/targets.npy (rows y_(k+1)) and OUT/card.json, y being the measured levels."
        ),
    )
    gen.add_argument("--out", required=True, metavar="DIR", help="folder to create")
    gen.add_argument("--profile", default="quick", choices=("quick", "paper"), help="quick: 1 + 15 days; paper: 30 + 450 days")
    gen.add_argument(
        "--runs", type=int, default=None, help="parallel runs the experiment is split across (default: the profile's)"
    )
    gen.add_argument("--seed", type=int, default=0, help="seed of the excitation, initial levels and sensor noise (default 0)")
    gen.add_argument("--prbs-days", type=float, default=None, help="override the profile's PRBS length, days")
    gen.add_argument("--constant-days", type=float, default=None, help="override the profile's random-constant length, days")
    gen.add_argument("--plant", default="rig", metavar="PLANT", help="plant the data come from: rig (default), paper or alpha:A")
    gen.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="sensor noise and quantisation in the data (default: the plant's: on for rig, off for paper and alpha:A)",
    )
    gen.add_argument("--force", action="store_true", help="replace an existing data set")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")

    fmu = sub.add_parser(
        "export-fmu",
        help="export the quadruple tank (fine-scale or Torricelli) as an FMI 2.0 co-simulation FMU",
        description=(
            "Build an FMI 2.0 co-simulation FMU (pythonfmu) of the quadruple tank. Parameters: plant "
            "('fine' or 'torricelli'), noise, seed, h1_0..h4_0, dt; inputs qa, qb (m3/h); outputs h1..h4 (true "
            "levels, m) and y1..y4 (measured). Use it with 'convexmpc compare --plant fmu:PATH'."
        ),
    )
    fmu.add_argument("--out", required=True, metavar="PATH", help="the .fmu file to write")
    fmu.add_argument("--force", action="store_true", help="replace an existing file")

    idf = sub.add_parser(
        "identify",
        help="train the paper's 9 networks on a data set, print Table 4, save the selected one",
        description=(
            "Train 1-3 hidden layers x 5/10/15 SiLU neurons (RAdam, batch 128, 80/20 train/test split, "
            "training part re-split 90/10 every 20 epochs), select the lowest validation MSE, print Table 4 "
            "and save OUT.safetensors, OUT.json (model card) and OUT.sweep.json."
        ),
    )
    idf.add_argument("--data", required=True, metavar="DIR", help="data set written by generate-data")
    idf.add_argument("--out", required=True, metavar="STEM", help="path stem of the model files")
    idf.add_argument("--profile", default="quick", choices=("quick", "paper"), help="quick: 30 epochs; paper: 100 epochs")
    idf.add_argument("--epochs", type=int, default=None, help="override the profile's epochs")
    idf.add_argument(
        "--hidden",
        action="append",
        default=None,
        metavar="SIZES",
        help="train only these hidden layers, e.g. --hidden 15,15,15 (repeatable; default: the paper's 9 networks)",
    )
    idf.add_argument(
        "--lr-schedule",
        default=None,
        choices=("constant", "cosine", "step"),
        help="learning-rate schedule (default: the profile's, constant as in the paper)",
    )
    idf.add_argument("--seed", type=int, default=0, help="training seed (splits, initial weights, batches)")
    idf.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    idf.add_argument("--dask", metavar="ADDRESS", default=None, help="run the sweep on the Dask cluster at ADDRESS")
    idf.add_argument("--plant", default="rig", metavar="PLANT", help="plant the data came from: rig (default), paper or alpha:A")
    idf.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="whether the data carry sensor noise (default: the plant's, as in generate-data)",
    )
    idf.add_argument("--force", action="store_true", help="replace existing model files")
    idf.add_argument("--no-progress", action="store_true", help="no progress bar")

    cli_mismatch.add_parsers(sub)
    return parser


def _compare(args: argparse.Namespace) -> int:
    from convexmpc.io import write_json
    from convexmpc.study.compare import format_table, result_to_json, run_comparison

    keys = _names("controllers", args.controllers)
    check_count("--horizon", args.horizon)
    check_seed("--seed", args.seed)
    check_count("--workers", args.workers)
    _refuse_existing("--json", args.json, args.force)
    check_writable("--json", args.json)
    check_writable("--out", args.out, folder=True)
    if args.out and not args.force:
        from convexmpc.study.report import existing_report_files

        existing = existing_report_files(args.out)
        if existing:
            names = ", ".join(p.name for p in existing[:3])
            raise ConfigurationError(f"--out: {args.out} already holds a report ({names}); pass --force to replace it")
    from convexmpc.study.benchmark import SCHEDULES
    from convexmpc.study.registry import plant_label, prediction_model

    schedule_in = SCHEDULES[args.schedule][1](prediction_model())
    _plant, schedule, results = run_comparison(
        keys,
        args.plant,
        horizon=args.horizon,
        noise=args.noise,
        seed=args.seed,
        progress=args.progress,
        schedule=schedule_in,
        network=args.network,
        workers=args.workers,
    )
    plant_desc = f"{plant_label(args.plant)}{' (sensor noise on)' if args.noise else ''}"
    sched_desc = SCHEDULES[args.schedule][0]
    print(f"plant: {plant_desc}   schedule: {sched_desc}, {schedule.duration:.0f} s, dt = 5 s, N = {args.horizon}")
    notes = sorted({r.note for r in results if r.note})
    for note in notes:
        print(note)
    table = format_table(results)
    print(table)
    print("paper columns: Table 5 of the study (Julia/JuMP/Ipopt, Modelica plant), for comparison only")
    data = {
        "plant": args.plant,
        "plant_label": plant_label(args.plant),
        "schedule": args.schedule,
        "noise": args.noise,
        "seed": args.seed,
        "horizon": args.horizon,
        "workers": args.workers,
        "duration_s": schedule.duration,
        "python": platform.python_version(),
        "controllers": {r.name: result_to_json(r) for r in results},
    }
    if args.json:
        print(f"wrote {write_json(args.json, data, overwrite=args.force)}")
    if args.out:
        from convexmpc.study.report import write_report

        write_json(Path(args.out) / "results.json", data, overwrite=args.force)
        report = write_report(
            results, schedule, args.out, plant_name=plant_desc, table="\n".join([*notes, table]), overwrite=args.force
        )
        print(f"wrote {report} (with results.json, trajectory CSVs and Figures 2-5)")
    return 0


def _names(option: str, value: str) -> list[str]:
    keys = [k.strip().lower() for k in value.split(",") if k.strip()]
    if not keys:
        raise ConfigurationError(f"{option}: expected at least one name, got {value!r}")
    return keys


def _refuse_existing(option: str, path: str | None, force: bool) -> None:
    """No silent overwrite: an existing output file needs --force."""
    if path and Path(path).exists() and not force:
        raise ConfigurationError(f"{option}: {path} exists; pass --force to replace it")


def _faults(args: argparse.Namespace) -> int:
    from convexmpc.io import write_json
    from convexmpc.study.registry import DEFAULT_CONTROLLERS
    from convexmpc.study.scenarios import (
        FAULT_SCENARIOS,
        check_markdown,
        format_table,
        render_markdown,
        results_to_json,
        run_faults,
        write_markdown,
    )

    controllers = _names("controllers", args.controllers)
    scenarios = _names("scenarios", args.scenarios)
    check_count("--horizon", args.horizon)
    check_seed("--seed", args.seed)
    check_count("--workers", args.workers)
    _refuse_existing("--json", args.json, args.force)
    _refuse_existing("--markdown", args.markdown, args.force)
    check_writable("--json", args.json)
    check_writable("--markdown", args.markdown)
    if args.markdown:
        check_markdown(args.markdown, overwrite=args.force, option="--markdown")
    results = run_faults(
        controllers,
        scenarios,
        args.plant,
        horizon=args.horizon,
        seed=args.seed,
        progress=args.progress,
        workers=args.workers,
    )
    duration = float(results[0].trajectory.t[-1])
    print(f"plant: {args.plant}   schedule: paper Table 3, {duration:.0f} s, dt = 5 s, N = {args.horizon}")
    print(format_table(results))
    if args.json:
        data = {
            "plant": args.plant,
            "horizon": args.horizon,
            "seed": args.seed,
            "python": platform.python_version(),
            "results": results_to_json(results),
        }
        print(f"wrote {write_json(args.json, data, overwrite=args.force)}")
    if args.markdown:
        options = {
            "--controllers": ",".join(controllers) if controllers != list(DEFAULT_CONTROLLERS) else None,
            "--scenarios": ",".join(scenarios) if scenarios != list(FAULT_SCENARIOS) else None,
            "--plant": args.plant if args.plant != "fine" else None,
            "--horizon": str(args.horizon) if args.horizon != 5 else None,
            "--seed": str(args.seed) if args.seed != 0 else None,
            "--workers": str(args.workers) if args.workers != 1 else None,
            "--markdown": args.markdown,
            "--json": args.json,
        }
        command = " ".join(["convexmpc faults", *(f"{k} {v}" for k, v in options.items() if v), "--force"])
        block = render_markdown(results, command=command, plant_key=args.plant, horizon=args.horizon)
        print(f"wrote {write_markdown(args.markdown, block, overwrite=args.force)}")
    return 0


def _steady_bound(args: argparse.Namespace) -> int:
    from convexmpc.io import write_json
    from convexmpc.study.benchmark import TABLE3_SETPOINTS
    from convexmpc.study.steady_bound import schedule_references, steady_error_bound
    from plants.registry import make_plant, plant_label

    _refuse_existing("--json", args.json, args.force)
    check_writable("--json", args.json)
    fine = make_plant(args.plant)
    bound = steady_error_bound(schedule_references(TABLE3_SETPOINTS), fine.params, fine.effects)
    print(f"least steady-state error at constant inputs, noise-free {plant_label(args.plant)}, paper Table 3 references:")
    print(bound.table())
    print("per tank (mm): " + ", ".join(f"h{i + 1} {v:.2f}" for i, v in enumerate(bound.per_tank_mm())))
    if args.json:
        data = {
            "plant": args.plant,
            "setpoints": [list(sp) for sp in TABLE3_SETPOINTS],
            "references": bound.references.tolist(),
            "inputs": bound.inputs.tolist(),
            "levels": bound.levels.tolist(),
            "error_mm": bound.error_mm.tolist(),
            "mean_abs_mm": bound.mean_abs_mm.tolist(),
            "per_tank_mm": bound.per_tank_mm().tolist(),
            "sse_mm": bound.sse_mm,
            "residual": bound.residual.tolist(),
            "python": platform.python_version(),
        }
        print(f"wrote {write_json(args.json, data, overwrite=args.force)}")
    return 0


def _generate(args: argparse.Namespace) -> int:
    from convexmpc.study.identify import run_generate

    check_count("--runs", args.runs)
    check_seed("--seed", args.seed)
    check_days("--prbs-days", args.prbs_days)
    check_days("--constant-days", args.constant_days)
    check_writable("--out", args.out, folder=True)
    ds = run_generate(
        args.out,
        profile=args.profile,
        runs=args.runs,
        seed=args.seed,
        prbs_days=args.prbs_days,
        constant_days=args.constant_days,
        overwrite=args.force,
        progress=not args.no_progress,
        plant=args.plant,
        noise=args.noise,
    )
    card = ds.card
    print(
        f"wrote {ds.path}: {ds.rows} one-step pairs ({card['runs']} runs x {card['steps_per_run']} steps of "
        f"{card['dt']:.0f} s), plant {card['plant_fingerprint']}, {card['seconds']:.1f} s"
    )
    return 0


def _identify(args: argparse.Namespace) -> int:
    from convexmpc.study.identify import run_identify
    from nn.architecture_sweep import check_address

    check_count("--epochs", args.epochs)
    check_count("--workers", args.workers)
    check_seed("--seed", args.seed)
    if args.dask is not None:
        try:
            check_address(args.dask)
        except ConfigurationError as exc:
            raise ConfigurationError(str(exc).replace("address: ", "--dask: ", 1)) from exc
    check_writable("--out", args.out)
    grid = None if args.hidden is None else [_hidden(h) for h in args.hidden]
    result, card = run_identify(
        args.data,
        args.out,
        profile=args.profile,
        epochs=args.epochs,
        grid=grid,
        lr_schedule=args.lr_schedule,
        seed=args.seed,
        workers=args.workers,
        address=args.dask,
        overwrite=args.force,
        progress=not args.no_progress,
        plant=args.plant,
        noise=args.noise,
    )
    print(result.format_table(compare_paper=True))
    print(f"wrote {card}")
    return 0


def _hidden(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(v) for v in text.split(","))
    except ValueError as exc:
        raise ConfigurationError(f"--hidden: expected comma-separated neuron counts such as 15,15,15, got {text!r}") from exc
    if not sizes or min(sizes) < 1:
        raise ConfigurationError(f"--hidden: expected positive neuron counts, got {text!r}")
    return sizes


def _one_line_warning(
    message: Warning | str, category: type[Warning], filename: str, lineno: int, file: Any = None, line: str | None = None
) -> None:
    """Show a :class:`~convexmpc.ConvergenceWarning` as one line on stderr, any other warning as Python does."""
    if issubclass(category, ConvergenceWarning):
        print(f"convexmpc: warning: {' '.join(str(message).split())}", file=sys.stderr)
    else:
        (sys.stderr if file is None else file).write(warnings.formatwarning(message, category, filename, lineno, line))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``convexmpc`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    install_notes()
    with warnings.catch_warnings():  # restores warnings.showwarning on return
        warnings.showwarning = _one_line_warning
        return _run(parser, args)


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    try:
        if args.command == "compare":
            return _compare(args)
        if args.command == "faults":
            return _faults(args)
        if args.command == "steady-bound":
            return _steady_bound(args)
        if args.command == "generate-data":
            return _generate(args)
        if args.command == "identify":
            return _identify(args)
        if args.command in cli_mismatch.COMMANDS:
            return cli_mismatch.run(args)
        if args.command == "export-fmu":
            from plants.fmu.export import export_fmu

            check_writable("--out", args.out)
            print(f"wrote {export_fmu(args.out, overwrite=args.force)}")
            return 0
    except ConvexMPCError as exc:
        message = " ".join(str(exc).split())  # one line
        if args.command == "identify" and message.startswith("address: "):
            message = "--dask: " + message[len("address: ") :]
        print(f"convexmpc: error: {message}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full, permission denied, a folder where a file is expected, ...
        print(f"convexmpc: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")  # pragma: no cover
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
