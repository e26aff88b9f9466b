"""The shape of a feedforward one-step predictor and the statistics it standardises with.

:class:`Architecture` (layer widths, activation, residual form) and :class:`Normalization`
(the input and output statistics) describe a network without holding its weights: a model
card reads them, :class:`nn.network.FNN` is built from them, and
:class:`nn.model.NetworkModel` evaluates saved weights with them in numpy, so none of this
needs torch.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from convexmpc.errors import ConfigurationError, DimensionError, NotFiniteError

__all__ = ["ACTIVATIONS", "Architecture", "NetworkWeights", "Normalization"]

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


@dataclass(frozen=True, eq=False)
class NetworkWeights:
    """A network's weights as numpy arrays: what :func:`nn.artifact.load_weights` reads, no torch needed.

    Attributes
    ----------
    architecture : Architecture
        The layer widths and the form of the network.
    state : dict of str to ndarray
        The entries of the network's ``state_dict`` (``layers.{i}.weight`` of shape
        ``(out, in)``, ``layers.{i}.bias``, and the standardisation ``in_mean``, ``in_std``,
        ``out_mean``, ``out_std``), as read-only float arrays.
    """

    architecture: Architecture
    state: Mapping[str, NDArray[Any]]

    def __post_init__(self) -> None:
        """Check the entries against the architecture's shapes; store read-only copies."""
        if not isinstance(self.architecture, Architecture):
            raise ConfigurationError(f"architecture: expected an Architecture, got {type(self.architecture).__name__}")
        expected = self.architecture.tensor_shapes()
        got = {k: tuple(np.shape(v)) for k, v in self.state.items()}
        if got != expected:
            raise DimensionError(f"state: expected the entries and shapes {expected}, got {got}")
        frozen = {}
        for k, v in self.state.items():
            arr = np.array(v)
            if not np.issubdtype(arr.dtype, np.floating):
                raise ConfigurationError(f"state: entry {k!r} expected floating-point values, got {arr.dtype}")
            arr.flags.writeable = False
            frozen[k] = arr
        object.__setattr__(self, "state", frozen)

    @property
    def normalization(self) -> Normalization:
        """The standardisation the buffers hold."""
        s = self.state
        return Normalization(
            tuple(float(v) for v in s["in_mean"]),
            tuple(float(v) for v in s["in_std"]),
            tuple(float(v) for v in s["out_mean"]),
            tuple(float(v) for v in s["out_std"]),
        )

    def layers(self) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        """``(weight, bias)`` of each affine layer, input to output, in float64 (weights ``(out, in)``)."""
        n = len(self.architecture.hidden) + 1
        return [
            (self.state[f"layers.{i}.weight"].astype(np.float64), self.state[f"layers.{i}.bias"].astype(np.float64))
            for i in range(n)
        ]
