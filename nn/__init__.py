"""Neural-network prediction models.

The feedforward one-step predictor, training, the sweep, artefacts, and the network as a
:class:`convexmpc.model.Model` for the SQP core.  Each name is loaded on first use: torch
is imported by the modules that need it, not by ``import nn``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from convexmpc._lazy import lazy_exports

if TYPE_CHECKING:
    from nn.architecture_sweep import SweepResult, sweep
    from nn.artifact import ArtifactError, load_network, save_network
    from nn.model import NetworkModel
    from nn.network import FNN, Architecture, Normalization
    from nn.training import TrainResult, TrainSettings, train

_EXPORTS = {
    "ArtifactError": "nn.artifact",
    "load_network": "nn.artifact",
    "save_network": "nn.artifact",
    "NetworkModel": "nn.model",
    "FNN": "nn.network",
    "Architecture": "nn.network",
    "Normalization": "nn.network",
    "SweepResult": "nn.architecture_sweep",
    "sweep": "nn.architecture_sweep",
    "TrainResult": "nn.training",
    "TrainSettings": "nn.training",
    "train": "nn.training",
}

__all__ = [
    "FNN",
    "Architecture",
    "ArtifactError",
    "NetworkModel",
    "Normalization",
    "SweepResult",
    "TrainResult",
    "TrainSettings",
    "load_network",
    "save_network",
    "sweep",
    "train",
]

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
