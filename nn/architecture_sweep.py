"""The paper's architecture sweep (section 5.1, Table 4): 1-3 hidden layers x 5/10/15 neurons.

Every network is trained on the same data with the same :class:`~nn.training.TrainSettings`
(same seed, hence the same splits), one job per network on a
:class:`concurrent.futures.Executor`: by default a local ``ProcessPoolExecutor`` with two
workers that die with this process (:func:`convexmpc.processes.process_pool`; ``spawn``
start method, so scripts need the usual ``if __name__ == "__main__":`` guard); with
``address``, a Dask cluster through ``distributed.Client(address).get_executor()``
(optional dependency).  Any executor can also be passed in.

On a Dask cluster, a worker lost mid-sweep is not an error: the scheduler runs its job
again on another worker, and since every job is seeded the result is the same.  A lost
scheduler ends the sweep with :class:`~convexmpc.errors.SolverError` ("lost the Dask
scheduler at ADDRESS"); an address that is not one, or a scheduler that cannot be
reached, with :class:`~convexmpc.errors.ConfigurationError` naming ``address``, before
any job is sent.

A data set (:class:`nn.dataset.DataSet`) is checked before any job starts (every row
finite and within the bounds its card records, :meth:`~nn.dataset.DataSet.check_values`).
A network whose validation MSE is not finite (a diverged run) is never selected; if no
network has a finite one the sweep raises :class:`~convexmpc.errors.SolverError`.

Selection: the network with the lowest **validation** MSE (``TrainResult.mse_val``) is
selected, as the paper selects "the lowest loss"; the test MSE is reported beside it but
never used to choose, so it stays an unbiased estimate.

Data transport: a memory-mapped array that maps a whole file (``np.load(path,
mmap_mode="r")``, :func:`nn.training.open_arrays`) is sent to the workers as a file
reference and re-opened there, so a paper-size set is never copied; other arrays are
pickled with each job.  With a remote Dask cluster the file must be visible to workers
at the same path.
"""

from __future__ import annotations

import json
import logging
import math
import mmap
import re
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError, Executor, ProcessPoolExecutor, as_completed
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from convexmpc.errors import ConfigurationError, SolverError
from convexmpc.processes import process_pool
from nn.network import Architecture
from nn.training import ArrayData, TrainResult, TrainSettings, as_arrays, train

__all__ = [
    "DASK_TIMEOUT",
    "PAPER_LAYERS",
    "PAPER_NEURONS",
    "PAPER_TABLE4",
    "SweepResult",
    "SweepRow",
    "check_address",
    "paper_grid",
    "sweep",
]

PAPER_NEURONS: tuple[int, ...] = (5, 10, 15)
PAPER_LAYERS: tuple[int, ...] = (1, 2, 3)
#: Paper Table 4: (index, neurons, layers, MSE_train, MSE_test); FNN 8 selected.
PAPER_TABLE4: tuple[tuple[int, int, int, float, float], ...] = (
    (1, 5, 1, 4.421e-5, 4.420e-5),
    (2, 10, 1, 5.562e-6, 5.572e-6),
    (3, 15, 1, 4.161e-6, 4.186e-6),
    (4, 5, 2, 2.839e-5, 2.829e-5),
    (5, 10, 2, 6.070e-6, 6.082e-6),
    (6, 15, 2, 1.021e-5, 1.022e-5),
    (7, 5, 3, 1.531e-5, 1.529e-5),
    (8, 10, 3, 2.143e-6, 2.174e-6),
    (9, 15, 3, 1.090e-5, 1.091e-5),
)

Trainer = Callable[..., TrainResult]


def paper_grid(neurons: Sequence[int] = PAPER_NEURONS, layers: Sequence[int] = PAPER_LAYERS) -> tuple[tuple[int, ...], ...]:
    """Hidden-layer tuples in Table 4 order (layers outer, neurons inner): (5,), (10,), ..., (15, 15, 15)."""
    return tuple((int(n),) * int(n_layers) for n_layers in layers for n in neurons)


@dataclass(frozen=True)
class SweepRow:
    """One row of the sweep table (Table 4 plus the validation MSE and training time)."""

    index: int
    hidden: tuple[int, ...]
    mse_train: float
    mse_val: float
    mse_test: float
    seconds: float
    selected: bool

    @property
    def neurons(self) -> int:
        """Neurons per hidden layer (the widest layer when they differ)."""
        return max(self.hidden)

    @property
    def layers(self) -> int:
        """Number of hidden layers."""
        return len(self.hidden)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return {
            "index": self.index,
            "neurons": self.neurons,
            "layers": self.layers,
            "hidden": list(self.hidden),
            "mse_train": self.mse_train,
            "mse_val": self.mse_val,
            "mse_test": self.mse_test,
            "seconds": self.seconds,
            "selected": self.selected,
        }


@dataclass(frozen=True, eq=False)
class SweepResult:
    """Outcome of :func:`sweep`: the table rows and every network's :class:`TrainResult`."""

    rows: tuple[SweepRow, ...]
    results: tuple[TrainResult, ...]
    settings: TrainSettings
    criterion: str = "mse_val"

    @property
    def selected_index(self) -> int:
        """1-based index (Table 4 numbering) of the selected network."""
        return next(r.index for r in self.rows if r.selected)

    @property
    def selected(self) -> TrainResult:
        """The training result of the selected network (lowest validation MSE)."""
        return self.results[self.selected_index - 1]

    def format_table(self, *, compare_paper: bool = False) -> str:
        """Plain-text table like the paper's Table 4; ``*`` marks the selected network.

        With ``compare_paper`` (and the paper's grid) the paper's MSEs are printed beside.
        """
        paper = {(n, layers): (tr, te) for _, n, layers, tr, te in PAPER_TABLE4}
        head = f"{'FNN':>4}  {'Neurons/layer':>13}  {'Hidden layers':>13}  {'MSE_train':>10}  {'MSE_val':>10}  {'MSE_test':>10}"
        if compare_paper:
            head += f"  {'paper train':>11}  {'paper test':>10}"
        lines = [
            "FNNs trained for system identification (cf. paper Table 4; MSE in m²)",
            f"* selected: lowest validation MSE ({self.criterion}); test MSE reported, not used to select",
            head,
            "-" * len(head),
        ]
        for r in self.rows:
            mark = "*" if r.selected else " "
            line = f"{mark}{r.index:>3}  {r.neurons:>13}  {r.layers:>13}  "
            line += f"{r.mse_train:>10.3e}  {r.mse_val:>10.3e}  {r.mse_test:>10.3e}"
            if compare_paper:
                ref = paper.get((r.neurons, r.layers)) if len(set(r.hidden)) == 1 else None
                line += f"  {ref[0]:>11.3e}  {ref[1]:>10.3e}" if ref else f"  {'-':>11}  {'-':>10}"
            lines.append(line)
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary: rows, criterion, selected index, settings, residual option."""
        return {
            "criterion": self.criterion,
            "selected": self.selected_index,
            "residual": self.results[0].architecture.residual if self.results else None,
            "settings": self.settings.to_dict(),
            "rows": [r.to_dict() for r in self.rows],
        }

    def to_json(self, indent: int = 2) -> str:
        """:meth:`to_dict` as JSON text."""
        return json.dumps(self.to_dict(), indent=indent)


# ---- jobs -------------------------------------------------------------------------------
@dataclass(frozen=True)
class _ArrayRef:
    """An array for a worker: a file reference for a whole-file memory map, else the array."""

    array: NDArray[Any] | None = None
    filename: str | None = None
    offset: int = 0
    shape: tuple[int, ...] = ()
    dtype: str = ""
    fortran: bool = False

    @classmethod
    def of(cls, a: NDArray[Any]) -> _ArrayRef:
        if (
            isinstance(a, np.memmap)
            and isinstance(a.base, mmap.mmap)
            and a.filename is not None
            and (a.flags.c_contiguous or a.flags.f_contiguous)
        ):
            fortran = bool(a.flags.f_contiguous and not a.flags.c_contiguous)
            return cls(None, str(a.filename), int(a.offset), tuple(a.shape), a.dtype.str, fortran)
        return cls(np.asarray(a))

    def open(self) -> NDArray[Any]:
        if self.array is not None:
            return self.array
        if self.filename is None:
            raise ConfigurationError("data: an array reference holds neither an array nor a file name")
        try:
            return np.memmap(
                Path(self.filename),
                dtype=np.dtype(self.dtype),
                mode="r",
                shape=self.shape,
                offset=self.offset,
                order="F" if self.fortran else "C",
            )
        except (OSError, ValueError) as exc:  # removed, or truncated since the sweep started
            raise ConfigurationError(
                f"data: {self.filename} can no longer be mapped as {self.shape} {self.dtype} at offset {self.offset} "
                f"(moved, truncated or replaced during the sweep?): {exc}"
            ) from exc


@dataclass(frozen=True)
class _Job:
    inputs: _ArrayRef
    targets: _ArrayRef
    architecture: Architecture
    settings: TrainSettings
    trainer: Trainer


def _run_job(job: _Job) -> TrainResult:
    """Worker entry point (module level, so every executor can pickle it)."""
    return job.trainer(job.inputs.open(), job.targets.open(), architecture=job.architecture, settings=job.settings)


#: ``host:port`` of a Dask scheduler address (a name, an IPv4 address, or an IPv6 one in brackets).
_HOST_PORT = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})")
#: Network schemes of distributed's comms (``inproc://`` addresses are in-process, any text after the scheme).
_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")
#: Seconds to connect to a Dask scheduler (and to try again once it is lost).
DASK_TIMEOUT = 10.0


def check_address(address: str) -> str:
    """``address`` (stripped) if it is a Dask scheduler address (``[tcp://]host:port``, ``inproc://...``).

    Raises
    ------
    ConfigurationError
        Naming ``address``, for anything else (``'not an address'``, a missing port, an unknown scheme).
    """
    text = address.strip() if isinstance(address, str) else ""
    scheme, rest = text.split("://", 1) if "://" in text else ("tcp", text)
    match = _HOST_PORT.fullmatch(rest)
    ok = (scheme == "inproc" and bool(rest)) or (scheme in _SCHEMES and match is not None and 0 < int(match.group(2)) <= 65535)
    if not ok:
        raise ConfigurationError(
            f"address: expected a Dask scheduler address such as tcp://127.0.0.1:8786 (protocol://host:port), got {address!r}"
        )
    return text


def _dask_executor(address: str) -> tuple[Executor, Any]:
    try:
        import distributed
    except ImportError as exc:
        raise ConfigurationError(
            f"address: running the sweep on the Dask cluster at {address!r} needs the optional package 'distributed' "
            "(pip install distributed), or pass executor= / leave address=None for local processes"
        ) from exc
    address = check_address(address)
    try:
        with _quiet_dask():
            client = distributed.Client(address, timeout=DASK_TIMEOUT)
    except (OSError, TimeoutError) as exc:  # refused, unreachable, no scheduler answering in time
        raise ConfigurationError(f"address: cannot reach a Dask scheduler at {address} ({type(exc).__name__}: {exc})") from exc
    return client.get_executor(), client


@contextmanager
def _quiet_dask() -> Iterator[None]:
    """Keep distributed's client-side log records (reconnection attempts, tracebacks) off stderr."""
    loggers = [logging.getLogger(name) for name in ("distributed", "tornado")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _lost_scheduler(client: Any) -> bool:
    """True if the Dask ``client`` has lost its scheduler (closed, or trying to reconnect)."""
    return str(getattr(client, "status", "")) in ("connecting", "closing", "closed")


def sweep(
    data: NDArray[Any] | ArrayData | str | Path,
    targets: NDArray[Any] | None = None,
    *,
    grid: Sequence[Sequence[int]] | None = None,
    residual: bool = True,
    settings: TrainSettings | None = None,
    executor: Executor | None = None,
    address: str | None = None,
    max_workers: int = 2,
    trainer: Trainer = train,
    progress: bool = True,
) -> SweepResult:
    """Train one network per hidden-layer tuple of ``grid`` and select the lowest validation MSE.

    Parameters
    ----------
    data, targets
        As :func:`nn.training.train`.
    grid
        Hidden-layer tuples; default :func:`paper_grid` (the 9 networks of Table 4).
    residual
        Architecture option for every network (see :mod:`nn.network`).
    settings
        Training settings shared by all jobs (their progress bars are switched off).
    executor
        Where to run the jobs (not shut down here).  Default: a ``ProcessPoolExecutor``
        with ``max_workers`` spawned workers, or the Dask cluster at ``address``.
    address
        Scheduler address of a Dask cluster (needs ``distributed``).
    max_workers
        Local worker processes when neither ``executor`` nor ``address`` is given.
    trainer
        The training function (picklable, signature of :func:`nn.training.train`); for tests.
    progress
        A tqdm bar over finished jobs.

    Returns
    -------
    SweepResult
        Rows in grid order, numbered from 1 like Table 4.

    Raises
    ------
    ConfigurationError
        For invalid arguments, an ``address`` that is not one or a scheduler that cannot
        be reached (before any job is sent).
    NotFiniteError, BoundsError
        For a data set with a non-finite or implausible row (before any job is sent).
    SolverError
        If the Dask scheduler is lost during the sweep ("lost the Dask scheduler at
        ADDRESS"), or no network reaches a finite validation MSE.
    """
    s = settings or TrainSettings()
    if not isinstance(s, TrainSettings):
        raise ConfigurationError(f"settings: expected TrainSettings or None, got {type(s).__name__}")
    if executor is not None and address is not None:
        raise ConfigurationError("executor, address: pass at most one of them")
    if isinstance(max_workers, bool) or not isinstance(max_workers, int) or max_workers < 1:
        raise ConfigurationError(f"max_workers: expected an integer >= 1, got {max_workers!r}")
    inputs, tgt = as_arrays(data, targets)
    check = getattr(data, "check_values", None)
    if callable(check):  # a data set: every row finite and plausible, once, before any job starts
        check()
    nx = tgt.shape[1]
    hidden = paper_grid() if grid is None else tuple(tuple(h) for h in grid)
    if not hidden:
        raise ConfigurationError("grid: expected at least one hidden-layer tuple, got none")
    archs = [Architecture(nx, inputs.shape[1] - nx, tuple(h), residual=residual) for h in hidden]
    job_settings = replace(s, progress=False)
    ref_in, ref_tgt = _ArrayRef.of(inputs), _ArrayRef.of(tgt)
    client: Any = None
    own = executor is None
    if executor is not None:
        ex = executor
    elif address is not None:
        ex, client = _dask_executor(address)
    else:
        ex = process_pool(max_workers)
    results: list[TrainResult | None] = [None] * len(archs)
    try:
        with _quiet_dask() if client is not None else nullcontext():
            futures = {ex.submit(_run_job, _Job(ref_in, ref_tgt, a, job_settings, trainer)): i for i, a in enumerate(archs)}
            for fut in tqdm(as_completed(futures), total=len(futures), desc="sweep", disable=not progress):
                results[futures[fut]] = fut.result()
    except (CancelledError, OSError, TimeoutError) as exc:
        if client is not None and (isinstance(exc, CancelledError) or _lost_scheduler(client)):
            raise SolverError(f"address: lost the Dask scheduler at {address} during the sweep ({type(exc).__name__})") from exc
        raise
    finally:
        with _quiet_dask() if client is not None else nullcontext():
            if isinstance(ex, ProcessPoolExecutor) and own:
                ex.shutdown(wait=True, cancel_futures=True)
            elif own:  # the Dask executor made here
                ex.shutdown(wait=True)
            if client is not None:
                client.close()
    done = [r for r in results if r is not None]
    finite = [i for i, r in enumerate(done) if math.isfinite(r.mse_val)]
    if not finite:
        raise SolverError(
            f"grid: no network reached a finite validation MSE (got {[r.mse_val for r in done]}); training diverged "
            "(check the data and the learning rate)"
        )
    best = min(finite, key=lambda i: (done[i].mse_val, i))
    rows = tuple(
        SweepRow(i + 1, archs[i].hidden, r.mse_train, r.mse_val, r.mse_test, r.seconds, i == best) for i, r in enumerate(done)
    )
    return SweepResult(rows=rows, results=tuple(done), settings=s)
