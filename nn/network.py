r"""The feedforward one-step predictor (paper section 3, eq. 9).

The network maps ``v_k = cat(u_k, x_k)`` (``nu + nx`` values, physical units: pump flows
in m³/h, levels in m) to the predicted state ``x_{k+1}`` (``nx`` values, m).  Hidden layers
use the Swish / SiLU activation ``silu(z) = z * sigmoid(z)``; the output layer is affine.

Standardisation is part of the module: the mean and standard deviation of the inputs and
of the outputs (computed from the training data, see :class:`Normalization`) are held as
buffers, so :meth:`FNN.forward` takes and returns physical units and a saved state dict
carries everything needed to evaluate the network.

``residual=True`` goes beyond the paper: the network predicts the standardised
*increment* and returns

.. math::

    \hat x_{k+1} = x_k + \sigma_\Delta \odot \mathrm{MLP}\big((v_k - \mu_v) / \sigma_v\big) + \mu_\Delta

where ``mu_Delta``, ``sigma_Delta`` are the statistics of ``x_{k+1} - x_k``.  With
``residual=False`` (the paper's eq. 9) the MLP output is scaled by the statistics of
``x_{k+1}`` itself.  The choice is recorded in :class:`Architecture` and in the model card.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError, missing_extra

try:
    import torch
except ImportError as exc:  # the optional extra is not installed
    raise missing_extra("torch", "nn", "the neural-network models (nn)") from exc

__all__ = ["ACTIVATIONS", "FNN", "Architecture", "Normalization"]

#: Activations the network (and the analytic Jacobians of :mod:`nn.model`) support.
ACTIVATIONS: tuple[str, ...] = ("silu",)

#: A standard deviation below this is replaced by 1 (a constant column is only centred).
_STD_FLOOR = 1e-12


def _positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 1:
        raise ConfigurationError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Architecture:
    """Shape of a feedforward one-step predictor.

    Attributes
    ----------
    nx : int
        Number of states (network outputs; the last ``nx`` inputs).
    nu : int
        Number of inputs of the plant (the first ``nu`` network inputs).
    hidden : tuple of int
        Neurons of each hidden layer, e.g. ``(10, 10, 10)`` for the paper's FNN 8.
    activation : str
        Hidden activation; only ``"silu"`` (Swish) is supported.
    residual : bool
        Predict ``x_k`` plus a scaled increment (beyond the paper; see module docstring).
    """

    nx: int
    nu: int
    hidden: tuple[int, ...] = (10, 10, 10)
    activation: str = "silu"
    residual: bool = True

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        object.__setattr__(self, "nx", _positive_int(self.nx, "nx"))
        object.__setattr__(self, "nu", _positive_int(self.nu, "nu"))
        if isinstance(self.hidden, (int, np.integer)) or not isinstance(self.hidden, Sequence) or len(self.hidden) == 0:
            raise ConfigurationError(f"hidden: expected a non-empty sequence of layer widths, got {self.hidden!r}")
        object.__setattr__(self, "hidden", tuple(_positive_int(h, "hidden") for h in self.hidden))
        if self.activation not in ACTIVATIONS:
            raise ConfigurationError(f"activation: expected one of {ACTIVATIONS}, got {self.activation!r}")
        if not isinstance(self.residual, bool):
            raise ConfigurationError(f"residual: expected a bool, got {self.residual!r}")

    @property
    def n_in(self) -> int:
        """Number of network inputs, ``nu + nx``."""
        return self.nu + self.nx

    @property
    def label(self) -> str:
        """Short name: neurons x layers when the layers are equal (``"10x3"``), else ``"8-6"``."""
        if len(set(self.hidden)) == 1:
            return f"{self.hidden[0]}x{len(self.hidden)}"
        return "-".join(str(h) for h in self.hidden)

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Expected shape of every entry of :meth:`FNN.state_dict`."""
        shapes: dict[str, tuple[int, ...]] = {}
        widths = (self.n_in, *self.hidden, self.nx)
        for i in range(len(widths) - 1):
            shapes[f"layers.{i}.weight"] = (widths[i + 1], widths[i])
            shapes[f"layers.{i}.bias"] = (widths[i + 1],)
        shapes.update(in_mean=(self.n_in,), in_std=(self.n_in,), out_mean=(self.nx,), out_std=(self.nx,))
        return shapes

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (``hidden`` as a list)."""
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Architecture:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                nx=data["nx"],
                nu=data["nu"],
                hidden=tuple(data["hidden"]),
                activation=data.get("activation", "silu"),
                residual=data.get("residual", False),
            )
        except (KeyError, TypeError) as exc:
            raise ConfigurationError(f"architecture: expected keys nx, nu, hidden, got {dict(data)!r}") from exc


class _Moments:
    """Running mean and population variance over row chunks (Chan's parallel update, float64)."""

    def __init__(self, width: int) -> None:
        self.n = 0
        self.mean = np.zeros(width)
        self.m2 = np.zeros(width)

    def add(self, rows: NDArray[np.float64]) -> None:
        k = rows.shape[0]
        if k == 0:
            return
        cm = rows.mean(axis=0)
        cm2 = ((rows - cm) ** 2).sum(axis=0)
        delta = cm - self.mean
        tot = self.n + k
        self.mean = self.mean + delta * (k / tot)
        self.m2 = self.m2 + cm2 + delta**2 * (self.n * k / tot)
        self.n = tot

    def result(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if self.n == 0:
            raise DimensionError("inputs: expected at least one row to compute the normalisation, got none")
        std = np.sqrt(self.m2 / self.n)
        return self.mean, np.where(std > _STD_FLOOR, std, 1.0)


@dataclass(frozen=True)
class Normalization:
    """Standardisation of the network's inputs and outputs (physical units in and out).

    Attributes
    ----------
    in_mean, in_std : tuple of float
        Statistics of ``cat(u, x)``, length ``nu + nx``.
    out_mean, out_std : tuple of float
        Statistics of the quantity the MLP predicts: ``x_{k+1}``, or ``x_{k+1} - x_k``
        for a residual network; length ``nx``.
    """

    in_mean: tuple[float, ...]
    in_std: tuple[float, ...]
    out_mean: tuple[float, ...]
    out_std: tuple[float, ...]

    def __post_init__(self) -> None:
        """Check the fields; an error names the field and what it expects."""
        for name in ("in_mean", "in_std", "out_mean", "out_std"):
            vals = tuple(float(v) for v in np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
            if not all(math.isfinite(v) for v in vals):
                raise NotFiniteError(f"{name}: expected finite values, got {vals}")
            if name.endswith("std") and min(vals, default=1.0) <= 0:
                raise ConfigurationError(f"{name}: expected positive standard deviations, got {vals}")
            object.__setattr__(self, name, vals)
        if len(self.in_mean) != len(self.in_std) or len(self.out_mean) != len(self.out_std):
            raise DimensionError("Normalization: mean and std must have equal lengths")

    @classmethod
    def identity(cls, arch: Architecture) -> Normalization:
        """No scaling (zero mean, unit std)."""
        return cls((0.0,) * arch.n_in, (1.0,) * arch.n_in, (0.0,) * arch.nx, (1.0,) * arch.nx)

    @classmethod
    def from_chunks(cls, arch: Architecture, chunks: Iterable[tuple[NDArray[Any], NDArray[Any]]]) -> Normalization:
        """Statistics over ``(inputs, targets)`` row chunks, never all rows at once.

        The values are rounded to float32 (what the buffers hold), so a card written from
        them reproduces the buffers exactly.
        """
        acc_in = _Moments(arch.n_in)
        acc_out = _Moments(arch.nx)
        for v, y in chunks:
            v64 = np.asarray(v, dtype=np.float64)
            y64 = np.asarray(y, dtype=np.float64)
            acc_in.add(v64)
            acc_out.add(y64 - v64[:, arch.nu :] if arch.residual else y64)
        mi, si = acc_in.result()
        mo, so = acc_out.result()

        def f32(a: NDArray[np.float64]) -> tuple[float, ...]:
            return tuple(float(v) for v in a.astype(np.float32))

        return cls(f32(mi), f32(si), f32(mo), f32(so))

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-ready dictionary."""
        return {k: list(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Normalization:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(tuple(data["in_mean"]), tuple(data["in_std"]), tuple(data["out_mean"]), tuple(data["out_std"]))
        except (KeyError, TypeError) as exc:
            raise ConfigurationError("normalization: expected keys in_mean, in_std, out_mean, out_std") from exc


def _uninitialised_linear(n_in: int, n_out: int) -> torch.nn.Linear:
    """A ``Linear`` layer whose parameters are allocated, not initialised (no generator is drawn from).

    Built on the meta device, then given real storage: ``torch.nn.utils.skip_init`` does the
    same through ``to_empty``, which imports sympy on its first call (half a second).
    """
    layer = torch.nn.Linear(n_in, n_out, device="meta")
    layer.weight = torch.nn.Parameter(torch.empty(n_out, n_in))
    layer.bias = torch.nn.Parameter(torch.empty(n_out))
    return layer


class FNN(torch.nn.Module):
    """Feedforward one-step predictor ``x_{k+1} = FNN(cat(u_k, x_k))`` in physical units.

    Parameters
    ----------
    architecture
        Layer widths, activation and the residual option.
    normalization
        Input/output statistics; default: identity (set it from the training data, which
        :func:`nn.training.train` does).
    generator
        Source of the initial weights (PyTorch's default rule for ``Linear``: uniform in
        ``±1/sqrt(fan_in)``); None draws from the global torch generator.
        :func:`nn.training.train` passes a seeded local generator, so training never reads
        or changes the global RNG and concurrent trainings stay reproducible.
    """

    in_mean: torch.Tensor
    in_std: torch.Tensor
    out_mean: torch.Tensor
    out_std: torch.Tensor

    def __init__(
        self, architecture: Architecture, normalization: Normalization | None = None, *, generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        if not isinstance(architecture, Architecture):
            raise ConfigurationError(f"architecture: expected an Architecture, got {type(architecture).__name__}")
        self.architecture = architecture
        widths = (architecture.n_in, *architecture.hidden, architecture.nx)
        self.layers = torch.nn.ModuleList(_uninitialised_linear(widths[i], widths[i + 1]) for i in range(len(widths) - 1))
        self.reset_parameters(generator)
        norm = normalization or Normalization.identity(architecture)
        for name in ("in_mean", "in_std", "out_mean", "out_std"):
            self.register_buffer(name, torch.zeros(0))
        self.set_normalization(norm)

    def linears(self) -> list[torch.nn.Linear]:
        """The affine layers, input to output (the last one is the output layer)."""
        return [cast(torch.nn.Linear, m) for m in self.layers]

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Redraw weights and biases uniformly in ``±1/sqrt(fan_in)`` (torch's Linear default) from ``generator``."""
        with torch.no_grad():
            for layer in self.linears():
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)

    def set_normalization(self, normalization: Normalization) -> None:
        """Replace the standardisation buffers (keeps dtype and device of the weights)."""
        arch = self.architecture
        if len(normalization.in_mean) != arch.n_in or len(normalization.out_mean) != arch.nx:
            raise DimensionError(
                f"normalization: expected {arch.n_in} input and {arch.nx} output statistics, "
                f"got {len(normalization.in_mean)} and {len(normalization.out_mean)}"
            )
        ref = self.linears()[0].weight
        for name, vals in normalization.to_dict().items():
            setattr(self, name, torch.tensor(vals, dtype=ref.dtype, device=ref.device))

    @property
    def normalization(self) -> Normalization:
        """The current standardisation, read back from the buffers."""
        return Normalization(
            tuple(self.in_mean.tolist()), tuple(self.in_std.tolist()), tuple(self.out_mean.tolist()), tuple(self.out_std.tolist())
        )

    def standardized(self, v: torch.Tensor) -> torch.Tensor:
        """The MLP's raw output for physical inputs ``v`` (standardised target units)."""
        h = (v - self.in_mean) / self.in_std
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < last:
                h = torch.nn.functional.silu(h)
        return h

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        """Predicted ``x_{k+1}`` (shape ``(..., nx)``) for ``v = cat(u_k, x_k)`` (shape ``(..., nu + nx)``)."""
        out = self.standardized(v) * self.out_std + self.out_mean
        if self.architecture.residual:
            out = out + v[..., self.architecture.nu :]
        return out

    def target_to_standardized(self, v: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Map physical targets ``y = x_{k+1}`` into the units of :meth:`standardized` (for the loss)."""
        if self.architecture.residual:
            y = y - v[..., self.architecture.nu :]
        return (y - self.out_mean) / self.out_std
