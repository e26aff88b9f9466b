"""Training of the one-step predictor as in the paper (section 5.1).

Recipe: RAdam, batch 128, 100 epochs; the rows are split once 80/20 into a training and
a test part; the training part is re-split 90/10 into fitting and validation rows every
20 epochs (epochs 0, 20, 40, ...), and the fitting rows are reshuffled every epoch.  The
loss is the mean squared error in standardised output units; the model state (after
an epoch) with the lowest validation MSE is the one returned.  Reported MSEs
(``mse_train`` on the whole 80 % training part, ``mse_val``, ``mse_test``) are in m², on
the physical outputs, averaged over samples and the ``nx`` outputs.

Caveat of the paper's re-split: after epoch 20 the validation rows were fitting rows
before, so ``mse_val`` is slightly optimistic; it still ranks networks fairly in a sweep
(same seed, same splits for all), and ``mse_test`` (rows never trained on) is the honest
figure.

Memory: the data may be memory-mapped (``np.load(path, mmap_mode="r")``, or see
:func:`open_arrays`); only index permutations (8 bytes per row) and one chunk of
``chunk_rows`` rows at a time are held in memory, and the normalisation statistics are
accumulated chunk by chunk.

Determinism: the splits and shuffles come from ``numpy.random.default_rng(seed)``, the
initial weights from a local ``torch.Generator().manual_seed(seed)``
(:meth:`nn.network.FNN.reset_parameters`); neither global RNG (numpy's or torch's) is
read or changed, so concurrent trainings in threads of one process (a threaded Dask
worker) are reproducible too.  On CPU, with the same data, settings (including ``num_threads``), torch version and
machine, two runs give bitwise identical weights.  A different thread count or CPU may
change floating-point reduction order and hence the last bits.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from convexmpc.errors import ConfigurationError, DimensionError, missing_extra
from nn.arrays import ArrayData, as_arrays, check_rows, chunks, open_arrays
from nn.network import FNN, Architecture, Normalization

try:
    import torch
except ImportError as exc:  # the optional extra is not installed
    raise missing_extra("torch", "nn", "the neural-network models (nn)") from exc

__all__ = [
    "ArrayData",
    "EpochRecord",
    "TrainResult",
    "TrainSettings",
    "as_arrays",
    "check_training_rows",
    "open_arrays",
    "train",
]

LRSchedule = Literal["constant", "cosine", "step"]


@dataclass(frozen=True)
class TrainSettings:
    """Settings of :func:`train` (defaults: the paper's recipe, constant learning rate).

    Attributes
    ----------
    epochs, batch_size : int
        Passes over the fitting rows (100) and rows per optimiser step (128).
    lr : float
        RAdam learning rate (torch default 1e-3).
    lr_schedule : {"constant", "cosine", "step"}
        ``"cosine"``: per-batch cosine decay from ``lr`` to ``lr * lr_min_factor`` over the
        run; ``"step"``: multiply by ``step_gamma`` every ``step_every`` epochs.
    test_fraction, val_fraction : float
        The 80/20 train/test and 90/10 fit/validation splits.
    resplit_every : int
        Epochs between re-splits of the training part (paper: 20).
    seed : int
        Seed of the splits, shuffles and initial weights.
    device : str
        Torch device (``"cpu"`` by default).
    num_threads : int or None
        Torch intra-op threads during training (restored afterwards); 1 is fastest for
        these small networks and leaves the other cores free.  None keeps the current.
    chunk_rows : int
        Rows gathered from the (possibly memory-mapped) arrays at a time.
    progress : bool
        Show a tqdm bar over the epochs.
    """

    epochs: int = 100
    batch_size: int = 128
    lr: float = 1e-3
    lr_schedule: LRSchedule = "constant"
    lr_min_factor: float = 0.01
    step_every: int = 20
    step_gamma: float = 0.5
    test_fraction: float = 0.2
    val_fraction: float = 0.1
    resplit_every: int = 20
    seed: int = 0
    device: str = "cpu"
    num_threads: int | None = 1
    chunk_rows: int = 262_144
    progress: bool = True

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        for name in ("epochs", "batch_size", "resplit_every", "step_every", "chunk_rows"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigurationError(f"{name}: expected an integer >= 1, got {v!r}")
        if self.num_threads is not None and (
            isinstance(self.num_threads, bool) or not isinstance(self.num_threads, int) or self.num_threads < 1
        ):
            raise ConfigurationError(f"num_threads: expected an integer >= 1 or None, got {self.num_threads!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigurationError(f"seed: expected a non-negative integer, got {self.seed!r}")
        for name, lo, hi in (("lr", 0.0, math.inf), ("lr_min_factor", 0.0, 1.0), ("step_gamma", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo < v <= hi and math.isfinite(v)):
                raise ConfigurationError(f"{name}: expected a number in ({lo}, {hi}], got {v!r}")
        for name in ("test_fraction", "val_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 < v < 1.0):
                raise ConfigurationError(f"{name}: expected a fraction in (0, 1), got {v!r}")
        if self.lr_schedule not in ("constant", "cosine", "step"):
            raise ConfigurationError(f"lr_schedule: expected 'constant', 'cosine' or 'step', got {self.lr_schedule!r}")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigurationError(f"device: expected a torch device name such as 'cpu', got {self.device!r}") from exc

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return asdict(self)


@dataclass(frozen=True)
class EpochRecord:
    """One epoch of :func:`train` (passed to the callback and kept in the history).

    ``train_loss`` is the mean standardised MSE over the epoch's batches; ``val_mse`` the
    physical validation MSE (m²) after the epoch; ``resplit`` says the fit/validation
    split was drawn anew at the start of this epoch.
    """

    epoch: int
    train_loss: float
    val_mse: float
    lr: float
    resplit: bool
    seconds: float


@dataclass(frozen=True, eq=False)
class TrainResult:
    """Outcome of :func:`train`: metrics (m²), the history and the selected weights.

    Attributes
    ----------
    architecture, normalization, settings
        What was trained, and how.
    mse_train, mse_val, mse_test : float
        MSE of the selected state on the training part (fit + validation rows, 80 %),
        on the validation rows of its epoch, and on the test part (20 %).
    best_epoch, epochs : int
        Epoch (0-based) of the selected state; epochs run.
    seconds : float
        Wall time of the whole call.
    n_train, n_test : int
        Rows in the training and test parts.
    history : tuple of EpochRecord
    state : dict of str to ndarray
        The selected ``state_dict`` as float32 numpy arrays (see :meth:`network`).
    """

    architecture: Architecture
    normalization: Normalization
    settings: TrainSettings
    mse_train: float
    mse_val: float
    mse_test: float
    best_epoch: int
    epochs: int
    seconds: float
    n_train: int
    n_test: int
    history: tuple[EpochRecord, ...]
    state: Mapping[str, NDArray[np.float32]] = field(repr=False)

    @property
    def seconds_per_epoch(self) -> float:
        """Mean wall time of an epoch (fitting plus validation)."""
        return sum(r.seconds for r in self.history) / max(len(self.history), 1)

    def network(self) -> FNN:
        """A fresh :class:`~nn.network.FNN` holding the selected weights (CPU, float32)."""
        return FNN.from_state(self.architecture, self.state).eval()

    def metrics(self) -> dict[str, float | int]:
        """The figures a model card records."""
        return {
            "mse_train": self.mse_train,
            "mse_val": self.mse_val,
            "mse_test": self.mse_test,
            "best_epoch": self.best_epoch,
            "epochs": self.epochs,
            "seconds": self.seconds,
            "seconds_per_epoch": self.seconds_per_epoch,
            "n_train": self.n_train,
            "n_test": self.n_test,
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the weights)."""
        return {
            "architecture": self.architecture.to_dict(),
            "normalization": self.normalization.to_dict(),
            "settings": self.settings.to_dict(),
            "metrics": self.metrics(),
            "history": [asdict(r) for r in self.history],
        }


def check_training_rows(data: object, inputs: NDArray[Any], targets: NDArray[Any]) -> None:
    """Refuse, before any training, data with a non-finite row, or (a data set with a card) an implausible one.

    A :class:`nn.dataset.DataSet` is checked against the bounds its card records
    (:meth:`~nn.dataset.DataSet.check_values`); other arrays for finite values.  The error
    names the data (the data set's folder, or a memory-mapped file) and the first bad row.
    """
    check = getattr(data, "check_values", None)
    if callable(check):
        check()
        return
    where = getattr(inputs, "filename", None)
    what = f"the training data ({where})" if where else "the training data"
    check_rows(inputs, targets, what=what)


@contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """Use ``n`` torch threads inside the block (process-wide: threads of one process share it)."""
    old = torch.get_num_threads()
    if n is None or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


# ---- training -----------------------------------------------------------------------------
def _mlp(flat: torch.Tensor, sizes: list[int], shapes: list[torch.Size], h: torch.Tensor) -> torch.Tensor:
    """The FNN's standardised MLP evaluated on views of the flat parameter vector."""
    ps = [c.view(shape) for c, shape in zip(torch.split(flat, sizes), shapes, strict=True)]
    last = len(ps) // 2 - 1
    for i in range(last + 1):
        h = torch.nn.functional.linear(h, ps[2 * i], ps[2 * i + 1])
        if i < last:
            h = torch.nn.functional.silu(h)
    return h


def _mse(
    net: FNN, inputs: NDArray[Any], targets: NDArray[Any], idx: NDArray[np.int64], s: TrainSettings, dev: torch.device
) -> float:
    """Physical MSE (m², mean over rows and outputs) of ``net`` on rows ``idx``."""
    if idx.size == 0:
        return math.nan
    total = 0.0
    with torch.no_grad():
        for v, y in chunks(inputs, targets, np.sort(idx), s.chunk_rows):
            err = net(torch.from_numpy(v).to(dev)) - torch.from_numpy(y).to(dev)
            total += float(torch.sum(err.double() ** 2))
    return total / (idx.size * targets.shape[1])


def train(
    data: NDArray[Any] | ArrayData | str | Path,
    targets: NDArray[Any] | None = None,
    *,
    architecture: Architecture,
    settings: TrainSettings | None = None,
    callback: Callable[[EpochRecord], None] | None = None,
) -> TrainResult:
    """Train an :class:`~nn.network.FNN` one-step predictor (recipe in the module docstring).

    Parameters
    ----------
    data, targets
        ``inputs`` (M, nu + nx) and ``targets`` (M, nx) arrays (physical units, may be
        memory-mapped); or a data set object with ``.inputs``/``.targets`` (``targets``
        None); or a path for :func:`open_arrays`.
    architecture
        The network to train; ``nx``/``nu`` must match the array widths.
    settings
        :class:`TrainSettings` (default: the paper's recipe).
    callback
        Called with an :class:`EpochRecord` after every epoch.

    Returns
    -------
    TrainResult
        Metrics of the state with the lowest validation MSE, the history and the weights.

    Raises
    ------
    DimensionError
        If the arrays' shapes do not match each other or ``architecture``, or there are
        too few rows for the splits.
    NotFiniteError
        If a row contains NaN or infinity (checked before training; the message names the
        data and the row).
    BoundsError
        If ``data`` is a data set and a row holds a value outside the bounds its card records.
    """
    t0 = time.perf_counter()
    s = settings or TrainSettings()
    if not isinstance(s, TrainSettings):
        raise ConfigurationError(f"settings: expected TrainSettings or None, got {type(s).__name__}")
    if not isinstance(architecture, Architecture):
        raise ConfigurationError(f"architecture: expected an Architecture, got {type(architecture).__name__}")
    inputs, tgt = as_arrays(data, targets)
    check_training_rows(data, inputs, tgt)
    arch = architecture
    if inputs.shape[1] != arch.n_in or tgt.shape[1] != arch.nx:
        raise DimensionError(
            f"inputs, targets: expected widths nu + nx = {arch.n_in} and nx = {arch.nx} for architecture {arch.label}, "
            f"got {inputs.shape[1]} and {tgt.shape[1]}"
        )
    m = inputs.shape[0]
    rng = np.random.default_rng(s.seed)
    perm = rng.permutation(m)
    n_test = round(s.test_fraction * m)
    test_idx, trainval = perm[:n_test], perm[n_test:]
    n_val = round(s.val_fraction * trainval.size)
    if n_test < 1 or n_val < 1 or trainval.size - n_val < 1:
        raise DimensionError(f"inputs: expected enough rows for the test/validation splits, got {m}")
    dev = torch.device(s.device)
    rows = max(s.batch_size, (s.chunk_rows // s.batch_size) * s.batch_size)
    n_fit = trainval.size - n_val
    batches_per_epoch = math.ceil(n_fit / s.batch_size)
    history: list[EpochRecord] = []
    with _torch_threads(s.num_threads):
        norm = Normalization.from_chunks(arch, chunks(inputs, tgt, np.sort(trainval), rows))
        net = FNN(arch, norm, generator=torch.Generator().manual_seed(s.seed)).to(dev)
        # One flat parameter vector for the optimiser (RAdam is elementwise, so this equals
        # per-tensor RAdam) and a functional forward on views of it: ~35 % less per-step
        # overhead for these tiny networks.  The net's own parameters are synced each epoch.
        flat = torch.nn.Parameter(torch.nn.utils.parameters_to_vector(net.parameters()).detach().clone())
        shapes = [p.shape for p in net.parameters()]
        sizes = [p.numel() for p in net.parameters()]
        opt = torch.optim.RAdam([flat], lr=s.lr)
        sched: torch.optim.lr_scheduler.LRScheduler | None = None
        if s.lr_schedule == "cosine":
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(
                opt, T_max=s.epochs * batches_per_epoch, eta_min=s.lr * s.lr_min_factor
            )
        elif s.lr_schedule == "step":
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=s.step_every, gamma=s.step_gamma)
        best = (math.inf, -1, {k: v.detach().clone() for k, v in net.state_dict().items()})
        fit_idx = trainval[n_val:]
        val_idx = trainval[:n_val]
        bar = tqdm(range(s.epochs), desc=f"FNN {arch.label}", disable=not s.progress, leave=False)
        for epoch in bar:
            te = time.perf_counter()
            resplit = epoch % s.resplit_every == 0
            if resplit:
                shuffled = rng.permutation(trainval)
                val_idx, fit_idx = shuffled[:n_val], shuffled[n_val:]
            else:
                fit_idx = rng.permutation(fit_idx)
            lr_now = opt.param_groups[0]["lr"]
            loss_sum = torch.zeros((), dtype=torch.float64, device=dev)
            for v_np, y_np in chunks(inputs, tgt, fit_idx, rows):
                with torch.no_grad():
                    v = torch.from_numpy(v_np).to(dev)
                    t = net.target_to_standardized(v, torch.from_numpy(y_np).to(dev))
                    z = (v - net.in_mean) / net.in_std
                for b in range(0, z.shape[0], s.batch_size):
                    zb, tb = z[b : b + s.batch_size], t[b : b + s.batch_size]
                    loss = torch.nn.functional.mse_loss(_mlp(flat, sizes, shapes, zb), tb)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    if s.lr_schedule == "cosine" and sched is not None:
                        sched.step()
                    loss_sum += loss.detach() * zb.shape[0]
            with torch.no_grad():
                torch.nn.utils.vector_to_parameters(flat.detach(), net.parameters())
            if s.lr_schedule == "step" and sched is not None:
                sched.step()
            val = _mse(net, inputs, tgt, val_idx, s, dev)
            if val < best[0]:
                best = (val, epoch, {k: v.detach().clone() for k, v in net.state_dict().items()})
            rec = EpochRecord(epoch, float(loss_sum) / n_fit, val, lr_now, resplit, time.perf_counter() - te)
            history.append(rec)
            bar.set_postfix(val_mse=f"{val:.3e}")
            if callback is not None:
                callback(rec)
        bar.close()
        net.load_state_dict(best[2])
        mse_train = _mse(net, inputs, tgt, trainval, s, dev)
        mse_test = _mse(net, inputs, tgt, test_idx, s, dev)
        state = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in net.state_dict().items()}
    return TrainResult(
        architecture=arch,
        normalization=norm,
        settings=s,
        mse_train=mse_train,
        mse_val=best[0],
        mse_test=mse_test,
        best_epoch=best[1],
        epochs=s.epochs,
        seconds=time.perf_counter() - t0,
        n_train=int(trainval.size),
        n_test=int(n_test),
        history=tuple(history),
        state=state,
    )
