"""Example 6: identify a small network from the fine plant's data (a miniature of section 5.1).

Simulate the paper's excitation (PRBS, then random constant levels) on the fine-scale plant,
train one 10x2 SiLU network for a few epochs, and compare its open-loop predictions over the
MPC horizon with the Torricelli model's on held-out data.
Run: ``python examples/06_train_small_network.py``
"""

import tempfile
from pathlib import Path

from nn import Architecture, NetworkModel, TrainSettings, train
from nn.dataset import generate_dataset
from nn.evaluate import prediction_errors
from nn.excitation import ExcitationSettings
from plants import BatchSimulator, FineEffects, FinePlant, QuadrupleTank

with tempfile.TemporaryDirectory() as tmp:
    sim = BatchSimulator(effects=FineEffects.all_on())  # every effect, 1 mm sensor noise included
    short = ExcitationSettings(prbs_days=0.5, constant_days=3.0)
    data = generate_dataset(sim, Path(tmp) / "train", short, runs=8, seed=0, progress=False)
    test = generate_dataset(sim, Path(tmp) / "test", short, runs=8, seed=1, progress=False)
    print(f"{data.rows} training pairs, {test.rows} held-out pairs (measured levels)")

    result = train(
        data,
        architecture=Architecture(nx=4, nu=2, hidden=(10, 10)),
        settings=TrainSettings(epochs=5, progress=False),
    )
    print(f"one-step MSE: train {result.mse_train:.2e} m², test {result.mse_test:.2e} m² ({result.seconds:.0f} s)")

    network = NetworkModel.like(FinePlant(), result.network())
    for name, model in (("network", network), ("Torricelli model", QuadrupleTank())):
        err = prediction_errors(model, test, horizon=5, starts=5000)
        print(f"{name:<17} open-loop MSE after 1 step {err.one_step:.2e}, after 5 steps {err.horizon_mse:.2e} m²")
