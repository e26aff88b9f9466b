"""Neural-network prediction models.

The feedforward one-step predictor, training, the sweep, artefacts, and the network as a
:class:`plants.protocol.Model` for the SQP core.

Importing :mod:`nn` imports torch; the MPC toolkit itself does not need it.
"""

from nn.artifact import ArtifactError, load_network, save_network
from nn.model import NetworkModel
from nn.network import FNN, Architecture, Normalization
from nn.sweep import SweepResult, sweep
from nn.train import TrainResult, TrainSettings, train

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
