"""NN-MPC's network per plant (convexmpc.study.networks): the choice, the note, the refusal of another plant's card."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from convexmpc.errors import DimensionError
from convexmpc.study.networks import (
    MODELS_DIR,
    SHIPPED_NETWORKS,
    choose_network,
    data_simulator,
    known_plant_of,
    load_plant_network,
)
from convexmpc.study.registry import network_note, prediction_model
from nn.artifact import ArtifactError, read_card
from plants import QuadrupleTank

RIG = MODELS_DIR / SHIPPED_NETWORKS["rig"]
PAPER = MODELS_DIR / SHIPPED_NETWORKS["paper"]


def test_each_plant_gets_its_own_network_else_the_rigs() -> None:
    rig = choose_network("fine")
    assert (rig.plant, rig.source, rig.path, rig.own) == ("rig", "rig", RIG, True)
    paper = choose_network("paper")
    assert (paper.source, paper.path, paper.own) == ("paper", PAPER, True)
    assert "identified on the 'paper' plant" in paper.note
    other = choose_network("torricelli")
    assert (other.source, other.path, other.own) == ("rig", RIG, False)
    assert "no network ships for 'torricelli'" in other.note
    assert choose_network("alpha:0.5").source == "rig" and choose_network("fmu:/tmp/x.fmu").source == "rig"
    assert network_note(["lmpc"], "paper") is None
    assert network_note(["lmpc", "nnmpc+ofl1"], "paper") == paper.note


def test_the_cards_name_their_plants() -> None:
    assert read_card(RIG).plant_fingerprint == data_simulator("rig").fingerprint()  # sensors on: the rig's data
    assert read_card(PAPER).plant_fingerprint == data_simulator("paper").fingerprint()  # noise-free, as the paper's
    assert not data_simulator("paper").effects.sensor_noise and data_simulator("rig").effects.sensor_noise
    assert known_plant_of(read_card(RIG).plant_fingerprint) == "rig"
    assert known_plant_of(read_card(PAPER).plant_fingerprint) == "paper"
    record = json.loads(PAPER.with_name(PAPER.name + ".sweep.json").read_text(encoding="utf-8"))
    assert record["plant"] == "paper" and record["data_noise"] is False
    model = prediction_model("nnmpc", "paper")
    assert model.nx == 4 and not isinstance(model, QuadrupleTank)
    assert isinstance(prediction_model("nlmpc", "paper"), QuadrupleTank)


def test_a_network_of_another_plant_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ArtifactError, match="identified on the 'rig' plant, not on 'paper'"):
        load_plant_network(RIG, "paper")
    with pytest.raises(ArtifactError, match="identified on the 'paper' plant, not on 'rig'"):
        load_plant_network(PAPER, "fine")
    with pytest.raises(ArtifactError, match=re.escape("identified on the 'rig' plant, not on 'alpha:0.5'")):
        load_plant_network(RIG, "alpha:0.5")
    # a copy whose card was edited to name a plant nobody knows: refused too, the fingerprint named
    for suffix in (".safetensors", ".json"):
        shutil.copy(RIG.with_name(RIG.name + suffix), tmp_path / f"net{suffix}")
    card = json.loads((tmp_path / "net.json").read_text(encoding="utf-8"))
    card["plant_fingerprint"] = "0123456789abcdef"
    (tmp_path / "net.json").write_text(json.dumps(card), encoding="utf-8")
    with pytest.raises(ArtifactError, match=re.escape("an unknown plant (0123456789abcdef)")):
        load_plant_network(tmp_path / "net", "rig")
    assert load_plant_network(RIG, "rig").nx == 4  # as its own plant's model: accepted


def test_a_shipped_network_predicts_without_torch() -> None:
    """The study loads NN-MPC's network as numpy weights: no torch import, the same model as through the FNN."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from convexmpc import NNMPC\n"
        "from convexmpc.study.registry import prediction_model, make_plant\n"
        "ctrl = NNMPC(prediction_model('nnmpc', 'paper'))\n"
        "xr, ur = make_plant('paper').steady_state(0.5, 0.75)\n"
        "sol = ctrl.step(np.full(4, 0.6), xr, ur)\n"
        "assert sol.success, sol.status\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stderr


def test_weights_and_the_torch_module_give_the_same_model() -> None:
    import numpy as np

    from nn.architecture import NetworkWeights
    from nn.artifact import load_network, load_weights
    from nn.model import NetworkModel

    fp, plant = data_simulator("paper").fingerprint(), QuadrupleTank()
    net, _ = load_network(PAPER, plant_fingerprint=fp, dt=5.0)
    weights, _ = load_weights(PAPER, plant_fingerprint=fp, dt=5.0)
    a, b = NetworkModel.like(plant, net), NetworkModel.like(plant, weights)
    rng = np.random.default_rng(1)
    x, u, w = rng.uniform(0.2, 1.2, (20, 4)), rng.uniform(0.0, 3.0, (20, 2)), rng.normal(size=(20, 4))
    from_net = a.step_and_jacobians(x, u) + a.weighted_hessians(x, u, w)
    from_weights = b.step_and_jacobians(x, u) + b.weighted_hessians(x, u, w)
    for pa, pb in zip(from_net, from_weights, strict=True):
        np.testing.assert_array_equal(pa, pb)
    ref = NetworkModel.like(plant, weights, jacobians="autograd").step_and_jacobians(x, u)  # torch built from the arrays
    for pa, pr in zip(a.step_and_jacobians(x, u), ref, strict=True):
        np.testing.assert_allclose(pa, pr, rtol=0, atol=1e-12)
    with pytest.raises(DimensionError, match=r"state: expected the entries and shapes"):
        NetworkWeights(weights.architecture, {k: v for k, v in weights.state.items() if k != "in_std"})
    assert not weights.state["layers.0.weight"].flags.writeable
