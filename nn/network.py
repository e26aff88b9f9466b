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
from collections.abc import Mapping
from typing import Any, cast

import numpy as np

from convexmpc.errors import ConfigurationError, DimensionError, missing_extra
from nn.architecture import ACTIVATIONS, Architecture, Normalization

try:
    import torch
except ImportError as exc:  # the optional extra is not installed
    raise missing_extra("torch", "nn", "the neural-network models (nn)") from exc

__all__ = ["ACTIVATIONS", "FNN", "Architecture", "Normalization"]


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

    @classmethod
    def from_state(cls, architecture: Architecture, state: Mapping[str, Any], *, dtype: torch.dtype = torch.float32) -> FNN:
        """A network of ``architecture`` in ``dtype`` holding ``state`` (``state_dict`` entries as arrays, buffers included).

        No generator is drawn from: the parameters are allocated, then overwritten by ``state``.
        """
        net = cls(architecture, generator=torch.Generator()).to(dtype=dtype)
        net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()})
        return net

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
