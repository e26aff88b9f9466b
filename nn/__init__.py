"""Neural-network prediction models.

The feedforward one-step predictor, training, the sweep, artefacts, and the network as a
:class:`convexmpc.model.Model` for the SQP core.  Each name is loaded on first use: torch
is imported by the modules that need it (training, the ``FNN`` module, saving), not by
``import nn``; a saved network is evaluated without it (``load_weights``, ``NetworkModel``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from convexmpc._lazy import lazy_exports

if TYPE_CHECKING:
    from nn.architecture import Architecture, NetworkWeights, Normalization
    from nn.architecture_sweep import SweepResult, sweep
    from nn.artifact import ArtifactError, load_network, load_weights, save_network
    from nn.model import NetworkModel
    from nn.network import FNN
    from nn.training import TrainResult, TrainSettings, train

_EXPORTS = {
    "ArtifactError": "nn.artifact",
    "load_network": "nn.artifact",
    "load_weights": "nn.artifact",
    "save_network": "nn.artifact",
    "NetworkModel": "nn.model",
    "FNN": "nn.network",
    "Architecture": "nn.architecture",
    "NetworkWeights": "nn.architecture",
    "Normalization": "nn.architecture",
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
    "NetworkWeights",
    "Normalization",
    "SweepResult",
    "TrainResult",
    "TrainSettings",
    "load_network",
    "load_weights",
    "save_network",
    "sweep",
    "train",
]

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
