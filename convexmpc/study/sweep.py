"""The mismatch sweep: every controller's sse_mm as a function of the mismatch ``alpha``.

For each ``alpha`` of the dial (:mod:`plants.mismatch`) the sweep has three kinds of cell:

- ``network``: identify a network on the noise-free plant ``alpha:A`` with the project's
  own workflow (:func:`~convexmpc.study.identify.run_generate`, then
  :func:`~convexmpc.study.identify.run_identify` with one architecture; the quick profile
  by default), into ``WORK/alpha_A/``;
- ``run``: one controller's closed loop over the schedule on that plant (NN-MPC and its
  variants with that ``alpha``'s network, so they wait for its ``network`` cell);
- ``bound``: the plant's own steady floor (:func:`~convexmpc.study.steady_bound.steady_error_bound`):
  the least sse_mm constant inputs allow with the schedule's four-level references.

Cells run on a :class:`concurrent.futures.Executor` (spawned local processes by default;
a Dask cluster's executor with ``address``; any executor with ``executor=``; on a cluster
``WORK`` must be on a shared file system).  Each finished cell is written at once
(atomically) to the results file, with the settings; a rerun with the same settings skips
every cell it finds there (a network cell only while its files exist), so an interrupted
sweep resumes where it stopped, and more ``alpha`` values or controllers can be added later.
"""

from __future__ import annotations

import math
import multiprocessing
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from convexmpc.errors import ConfigurationError
from convexmpc.io import read_json, write_json
from convexmpc.study.benchmark import PAPER_LEVELS, schedule_from_levels
from convexmpc.study.registry import CONTROLLERS, NETWORK_CONTROLLERS
from plants.mismatch import check_alpha

__all__ = [
    "DEFAULT_ALPHAS",
    "SWEEP_CONTROLLERS",
    "SweepConfig",
    "SweepResult",
    "run_sweep",
]

#: The default mismatches.
DEFAULT_ALPHAS: tuple[float, ...] = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0)

#: The default controllers: the paper's four and their offset-free variants with the L1 target.
SWEEP_CONTROLLERS: tuple[str, ...] = ("lmpc", "ltv", "nlmpc", "nnmpc", "lmpc+ofl1", "ltv+ofl1", "nlmpc+ofl1", "nnmpc+ofl1")

#: Format of the results file.
RESULTS_FORMAT = 1

#: Simulated settling time of the floor's runs, s: 50 of the slowest level time constants (~400 s).
BOUND_SETTLE_S = 20_000.0


@dataclass(frozen=True)
class SweepConfig:
    """What the sweep runs.

    Attributes
    ----------
    alphas : tuple of float
        Mismatches in [0, 1] (default :data:`DEFAULT_ALPHAS`).
    controllers : tuple of str
        Registry keys (default :data:`SWEEP_CONTROLLERS`).
    profile : str
        Identification profile of the networks (``quick`` or ``paper``).
    hidden : tuple of int
        The one architecture identified at each ``alpha``.
    bound : bool
        Compute the plant's steady floor at each ``alpha``.
    levels : tuple of (float, float, float)
        The schedule's ``(t_end, h1, h2)`` rows (default: the paper's Table 3).
    horizon : int
        Prediction horizon.
    seed : int
        Seed of the data, the training and the (unused, noise-free) sensors.
    epochs : int or None
        Override the profile's epochs.
    prbs_days, constant_days : float or None
        Override the profile's excitation lengths (for short test sweeps).
    """

    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    controllers: tuple[str, ...] = SWEEP_CONTROLLERS
    profile: str = "quick"
    hidden: tuple[int, ...] = (15, 15, 15)
    bound: bool = True
    levels: tuple[tuple[float, float, float], ...] = PAPER_LEVELS
    horizon: int = 5
    seed: int = 0
    epochs: int | None = None
    prbs_days: float | None = None
    constant_days: float | None = None

    def __post_init__(self) -> None:
        """Check the mismatches, controllers, profile, network sizes, schedule and horizon; normalise them to tuples."""
        alphas = tuple(check_alpha(a) for a in self.alphas)
        if not alphas or len(set(alphas)) != len(alphas):
            raise ConfigurationError(f"alphas: expected distinct mismatches in [0, 1], got {self.alphas!r}")
        object.__setattr__(self, "alphas", tuple(sorted(alphas)))
        unknown = [c for c in self.controllers if c not in CONTROLLERS]
        if unknown or not self.controllers:
            raise ConfigurationError(f"controllers: unknown {unknown}; expected some of {sorted(CONTROLLERS)}")
        object.__setattr__(self, "controllers", tuple(self.controllers))
        if self.profile not in ("quick", "paper"):
            raise ConfigurationError(f"profile: expected 'quick' or 'paper', got {self.profile!r}")
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ConfigurationError(f"hidden: expected positive neuron counts, got {self.hidden!r}")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        object.__setattr__(self, "levels", tuple((float(t), float(a), float(b)) for t, a, b in self.levels))
        if not self.levels:
            raise ConfigurationError("levels: expected at least one (t_end, h1, h2) row")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ConfigurationError(f"horizon: expected an integer >= 1, got {self.horizon!r}")

    @property
    def needs_networks(self) -> bool:
        """Whether a controller predicts with a network."""
        return any(c in NETWORK_CONTROLLERS for c in self.controllers)

    def settings(self) -> dict[str, Any]:
        """Everything but the alphas and the controllers: a results file is resumed only with equal settings."""
        d = asdict(self)
        del d["alphas"], d["controllers"]
        d["hidden"] = list(self.hidden)
        d["levels"] = [list(r) for r in self.levels]
        return d


@dataclass(frozen=True)
class _Cell:
    kind: str  # "network", "run" or "bound"
    alpha: float
    controller: str = ""

    @property
    def key(self) -> str:
        return f"{self.kind}|{self.alpha!r}|{self.controller}" if self.controller else f"{self.kind}|{self.alpha!r}"


@dataclass(frozen=True, eq=False)
class SweepResult:
    """The sweep's cells and how long this run took.

    Attributes
    ----------
    config : SweepConfig
        What was swept.
    cells : dict
        Cell key -> its result (``sse_mm`` and more for runs; ``sse_mm`` of the floor for bounds).
    wall_s : float
        Wall time of this call, s.
    cells_run, cells_kept : int
        Cells computed in this call, and kept from the results file.
    """

    config: SweepConfig
    cells: Mapping[str, Mapping[str, Any]]
    wall_s: float
    cells_run: int
    cells_kept: int
    path: Path = field(default=Path("results.json"))

    def sse(self, alpha: float, controller: str) -> float | None:
        """sse_mm of ``controller`` at ``alpha`` (None if not run)."""
        cell = self.cells.get(_Cell("run", float(alpha), controller).key)
        return None if cell is None else float(cell["sse_mm"])

    def floor(self, alpha: float) -> float | None:
        """The plant's steady floor at ``alpha``, mm (None if not computed)."""
        cell = self.cells.get(_Cell("bound", float(alpha)).key)
        return None if cell is None else float(cell["sse_mm"])

    def network(self, alpha: float) -> Mapping[str, Any] | None:
        """The network cell at ``alpha`` (path, test MSE, seconds), if any."""
        return self.cells.get(_Cell("network", float(alpha)).key)


# ---- the cells (module level: the executor pickles them) --------------------------------------
def _plant_key(alpha: float) -> str:
    return f"alpha:{alpha!r}"


def _network_stem(work: Path, alpha: float) -> tuple[Path, Path]:
    folder = work / f"alpha_{alpha:.4f}"
    return folder / "data", folder / "fnn"


class _InlineExecutor(Executor):
    """Runs each job at once in the calling process (the sweep's cells are already spread out)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # handed to the caller through the future, as any executor does
            fut.set_exception(exc)
        return fut


def _network_cell(alpha: float, work: str, config: SweepConfig) -> dict[str, Any]:
    from convexmpc.study.identify import run_generate, run_identify

    t0 = time.perf_counter()
    data, stem = _network_stem(Path(work), alpha)
    plant = _plant_key(alpha)
    run_generate(
        data,
        profile=config.profile,
        seed=config.seed,
        prbs_days=config.prbs_days,
        constant_days=config.constant_days,
        overwrite=True,
        progress=False,
        plant=plant,
        noise=False,
    )
    result, card = run_identify(
        data,
        stem,
        profile=config.profile,
        epochs=config.epochs,
        grid=[config.hidden],
        seed=config.seed,
        overwrite=True,
        progress=False,
        plant=plant,
        noise=False,
        executor=_InlineExecutor(),
    )
    best = result.selected
    return {"path": str(stem), "card": str(card), "mse_test": float(best.mse_test), "seconds": time.perf_counter() - t0}


def _run_cell(alpha: float, controller: str, network: str | None, config: SweepConfig) -> dict[str, Any]:
    from convexmpc.study.compare import run_controller
    from convexmpc.study.networks import load_plant_network
    from convexmpc.study.registry import make_plant, prediction_model

    t0 = time.perf_counter()
    plant_key = _plant_key(alpha)
    model: Any
    if controller in NETWORK_CONTROLLERS:
        if network is None:
            raise ConfigurationError(f"network: {controller} at alpha = {alpha} needs the network of its alpha")
        model = load_plant_network(network, plant_key, noise=False)
    else:
        model = prediction_model(controller)
    schedule = schedule_from_levels(prediction_model(), config.levels)
    r = run_controller(controller, make_plant(plant_key), model, schedule, horizon=config.horizon, seed=config.seed)
    return {
        "sse_mm": float(r.error.sse_mm),
        "sse_mm_per_tank": r.error.per_tank_mm.tolist(),
        "step_ms_median": float(r.timing.median_ms),
        "fallbacks": int(r.trajectory.fallbacks),
        "seconds": time.perf_counter() - t0,
    }


def _bound_cell(alpha: float, config: SweepConfig) -> dict[str, Any]:
    from convexmpc.study.steady_bound import schedule_references, steady_error_bound
    from plants.mismatch import mismatch_effects, mismatch_parameters

    t0 = time.perf_counter()
    refs = schedule_references([(a, b) for _, a, b in config.levels])
    # settling capped at BOUND_SETTLE_S: at alpha = 0 (no laminar friction) a drained tank's water column
    # sloshes on at micrometre amplitude, so the grid's empty-tank runs never meet the tolerance
    bound = steady_error_bound(refs, mismatch_parameters(alpha), mismatch_effects(alpha), max_time=BOUND_SETTLE_S)
    return {"sse_mm": bound.sse_mm, "mean_abs_mm": bound.mean_abs_mm.tolist(), "seconds": time.perf_counter() - t0}


# ---- the driver --------------------------------------------------------------------------------
def _load(path: Path, config: SweepConfig) -> dict[str, dict[str, Any]]:
    if not path.exists():
        return {}
    data = read_json(path)
    if not isinstance(data, dict) or data.get("format") != RESULTS_FORMAT or not isinstance(data.get("cells"), dict):
        raise ConfigurationError(f"results: {path} is not a mismatch-sweep results file; pass another path")
    if data.get("settings") != config.settings():
        raise ConfigurationError(
            f"results: {path} holds a sweep with other settings ({data.get('settings')}); "
            "pass another results path (or remove it) to start a new sweep"
        )
    return dict(data["cells"])


def _save(path: Path, config: SweepConfig, cells: Mapping[str, Any]) -> None:
    write_json(path, {"format": RESULTS_FORMAT, "settings": config.settings(), "cells": dict(cells)}, overwrite=True)


def _kept(cell: _Cell, cells: Mapping[str, Any]) -> bool:
    got = cells.get(cell.key)
    if got is None:
        return False
    if cell.kind == "network":  # the files must still be there
        return Path(str(got.get("card", ""))).exists()
    return True


def _make_executor(workers: int, address: str | None) -> tuple[Executor, Any]:
    if address is not None:
        try:
            import distributed
        except ImportError as exc:
            raise ConfigurationError(
                f"address: running the sweep on the Dask cluster at {address!r} needs the optional package "
                "'distributed' (pip install -e '.[dask]')"
            ) from exc
        client = distributed.Client(address)
        return client.get_executor(), client
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigurationError(f"workers: expected an integer >= 1, got {workers!r}")
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")), None


def _terminate(ex: ProcessPoolExecutor) -> None:
    """Stop the pool's workers now (best effort: the pool keeps them in a private mapping)."""
    for proc in list(getattr(ex, "_processes", {}).values()):
        proc.terminate()


def run_sweep(
    config: SweepConfig,
    work: str | Path,
    results: str | Path | None = None,
    *,
    workers: int = 2,
    address: str | None = None,
    executor: Executor | None = None,
    progress: bool = True,
    on_cell: Callable[[str, Mapping[str, Any]], None] | None = None,
) -> SweepResult:
    """Run (or resume) the sweep ``config`` in the folder ``work``.

    Parameters
    ----------
    config
        What to sweep.
    work
        Folder for the data sets and networks (``alpha_A/``) and, by default, the results.
    results
        The results file (default ``work/results.json``): read first, written after every cell.
    workers, address, executor
        Where the cells run: ``workers`` spawned local processes (default), the Dask
        cluster at ``address``, or ``executor`` (not shut down here).
    progress
        A tqdm bar over the cells.
    on_cell
        Called with each finished cell's key and result, after it was saved.

    Returns
    -------
    SweepResult
        Every cell of ``config`` (kept or computed), the wall time of this call.

    Raises
    ------
    ConfigurationError
        If the results file holds a sweep with other settings, or a cell fails (the cells
        finished before it stay in the file).
    """
    t0 = time.perf_counter()
    if executor is not None and address is not None:
        raise ConfigurationError("executor, address: pass at most one of them")
    folder = Path(work)
    path = Path(results) if results is not None else folder / "results.json"
    cells = _load(path, config)
    wanted = [_Cell("network", a) for a in config.alphas if config.needs_networks]
    wanted += [_Cell("bound", a) for a in config.alphas if config.bound]
    wanted += [_Cell("run", a, c) for a in config.alphas for c in config.controllers]
    todo = [c for c in wanted if not _kept(c, cells)]
    kept = len(wanted) - len(todo)
    own = executor is None
    client: Any = None
    ex = executor
    if todo and ex is None:
        ex, client = _make_executor(workers, address)
    from tqdm import tqdm

    bar = tqdm(total=len(wanted), initial=kept, desc="mismatch-sweep", unit="cell", disable=not progress)
    try:
        if todo and ex is not None:
            _drive(ex, todo, cells, config, folder, path, bar, on_cell)
    except BaseException:
        if own and isinstance(ex, ProcessPoolExecutor):
            _terminate(ex)  # an interrupt does not wait for the running cells (they are rerun on resume)
        raise
    finally:
        bar.close()
        if own and ex is not None:
            ex.shutdown(wait=True, cancel_futures=True)
        if client is not None:
            client.close()
    return SweepResult(config, dict(cells), time.perf_counter() - t0, len(todo), kept, path)


def _drive(
    ex: Executor,
    todo: Sequence[_Cell],
    cells: dict[str, Any],
    config: SweepConfig,
    folder: Path,
    path: Path,
    bar: Any,
    on_cell: Callable[[str, Mapping[str, Any]], None] | None,
) -> None:
    """Submit every ready cell, record each as it finishes, submit the network runs once their network is there."""
    waiting = [c for c in todo if c.kind == "run" and c.controller in NETWORK_CONTROLLERS]
    running: dict[Future[Any], _Cell] = {}

    def network_of(alpha: float) -> str | None:
        got = cells.get(_Cell("network", alpha).key)
        return None if got is None else str(got["path"])

    def submit(c: _Cell) -> None:
        if c.kind == "network":
            running[ex.submit(_network_cell, c.alpha, str(folder), config)] = c
        elif c.kind == "bound":
            running[ex.submit(_bound_cell, c.alpha, config)] = c
        else:
            running[ex.submit(_run_cell, c.alpha, c.controller, network_of(c.alpha), config)] = c

    # networks first (the longest cells, and the network runs wait for them), then bounds, then runs
    for c in sorted((c for c in todo if c not in waiting), key=lambda c: ("network", "bound", "run").index(c.kind)):
        submit(c)
    try:
        while running or waiting:
            ready = [c for c in waiting if network_of(c.alpha) is not None]
            for c in ready:
                waiting.remove(c)
                submit(c)
            if not running:
                missing = sorted({c.alpha for c in waiting})
                raise ConfigurationError(f"network: no network for alpha = {missing}; its cell did not finish")
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                c = running.pop(fut)
                try:
                    value = fut.result()
                except Exception as exc:
                    raise ConfigurationError(f"{c.key}: the cell failed ({type(exc).__name__}: {exc})") from exc
                cells[c.key] = value
                _save(path, config, cells)
                bar.update(1)
                if on_cell is not None:
                    on_cell(c.key, value)
    finally:
        for fut in running:
            fut.cancel()


# ---- output -------------------------------------------------------------------------------------
def _name(key: str) -> str:
    return CONTROLLERS[key][0]


def format_sweep_table(sweep: SweepResult, *, markdown: bool = False) -> str:
    """sse_mm per alpha (rows) and controller (columns), with the steady floor; 3 decimals."""
    cfg = sweep.config
    heads = ["alpha", *(_name(c) for c in cfg.controllers)] + (["steady floor"] if cfg.bound else [])

    def cell(v: float | None) -> str:
        return "-" if v is None or not math.isfinite(v) else f"{v:.3f}"

    rows = []
    for a in cfg.alphas:
        vals = [cell(sweep.sse(a, c)) for c in cfg.controllers] + ([cell(sweep.floor(a))] if cfg.bound else [])
        rows.append([f"{a:g}", *vals])
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|" + "|".join(["---"] + ["--:"] * (len(heads) - 1)) + "|"]
        return "\n".join([*lines, *("| " + " | ".join(r) + " |" for r in rows)])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    out = ["  ".join(h.rjust(w) for h, w in zip(heads, widths, strict=True))]
    out.append("-" * len(out[0]))
    out += ["  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(out)


#: Markers between which :func:`write_sweep_markdown` replaces the table in an existing file.
MARKERS: tuple[str, str] = ("<!-- mismatch-sweep:start -->", "<!-- mismatch-sweep:end -->")


def has_markers(path: Path) -> bool:
    """Whether the file ``path`` holds both :data:`MARKERS`, in order."""
    text = path.read_text(encoding="utf-8")
    return 0 <= text.find(MARKERS[0]) < text.find(MARKERS[1])


def sweep_markdown(sweep: SweepResult) -> str:
    """The table block (with its markers and the settings) for ``docs/mismatch.md``."""
    cfg = sweep.config
    nets = [sweep.network(a) for a in cfg.alphas]
    mse = ", ".join(f"{a:g}: {n['mse_test']:.2e}" for a, n in zip(cfg.alphas, nets, strict=True) if n is not None)
    lines = [
        MARKERS[0],
        "",
        f"sse_mm (mm) on the noise-free plant alpha:A, schedule of {len(cfg.levels)} segments "
        f"({cfg.levels[-1][0]:.0f} s), N = {cfg.horizon}; NN-MPC with a network identified at each alpha "
        f"(profile {cfg.profile}, hidden {','.join(map(str, cfg.hidden))}, noise-free data"
        + (f"; test MSE {mse} m²" if mse else "")
        + ").",
        "",
        format_sweep_table(sweep, markdown=True),
        "",
        MARKERS[1],
        "",
    ]
    return "\n".join(lines)


def write_sweep_markdown(sweep: SweepResult, path: str | Path, *, overwrite: bool = False) -> Path:
    """Write the table block to ``path``: only between the :data:`MARKERS` of an existing file that holds them."""
    from convexmpc.io import atomic_write_text

    target = Path(path)
    block = sweep_markdown(sweep)
    if target.exists():
        old = target.read_text(encoding="utf-8")
        start, end = old.find(MARKERS[0]), old.find(MARKERS[1])
        if 0 <= start < end:
            return atomic_write_text(target, old[:start] + block.rstrip("\n") + old[end + len(MARKERS[1]) :], overwrite=True)
        if not overwrite:
            raise ConfigurationError(f"path: {target} exists and holds no sweep markers; pass overwrite=True (--force)")
    return atomic_write_text(target, block, overwrite=True)


def plot_sweep(sweep: SweepResult, path: str | Path, *, overwrite: bool = False, floor_mm: float = 1e-3) -> Path:
    """Write a PNG: sse_mm against alpha per controller (log scale), with the plant's steady floor.

    Values below ``floor_mm`` are drawn at it (a log axis has no 0), marked by open symbols.
    """
    from convexmpc.study.report import _figure, _save, _style

    plt = _figure()
    cfg = sweep.config
    fig, ax = plt.subplots(figsize=(8, 5.5))
    xs = list(cfg.alphas)
    for c in cfg.controllers:
        ys = [sweep.sse(a, c) for a in xs]
        pts = [(a, max(y, floor_mm), y < floor_mm) for a, y in zip(xs, ys, strict=True) if y is not None]
        if not pts:
            continue
        style = _style(_name(c))
        (line,) = ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", lw=1.5, label=_name(c), **style)
        low = [p for p in pts if p[2]]
        if low:
            ax.plot([p[0] for p in low], [p[1] for p in low], "o", mfc="white", color=line.get_color())
    if cfg.bound:
        fl = [(a, sweep.floor(a)) for a in xs]
        pts2 = [(a, max(v, floor_mm)) for a, v in fl if v is not None]
        ax.plot([p[0] for p in pts2], [p[1] for p in pts2], "k-", lw=2.5, alpha=0.5, label="plant's steady floor")
    ax.set_yscale("log")
    ax.set_xlabel("mismatch alpha (0: Torricelli steady states, 1: the rig)")
    ax.set_ylabel("sse_mm (mm, log scale)")
    ax.set_title(f"Steady-state error against plant-model mismatch (open symbols: below {floor_mm:g} mm)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    return _save(fig, plt, path, overwrite)
