"""The nn package: network, training, sweep, artifacts, the network as a model.

Data: one-step pairs of the Torricelli quadruple tank (random levels and flows inside the
bounds), small enough that every training run takes well under a second.
"""

from __future__ import annotations

import itertools
import json
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import pytest
import torch

from convexmpc import ConfigurationError, DimensionError, NotFiniteError, SQPController
from convexmpc.errors import BoundsError, MissingDependencyError
from convexmpc.model import Model
from nn.architecture_sweep import SweepResult, paper_grid, sweep
from nn.artifact import ArtifactError, hash_arrays, load_network, read_card, save_network
from nn.model import NetworkModel
from nn.network import FNN, Architecture, Normalization
from nn.training import EpochRecord, TrainResult, TrainSettings, open_arrays, train
from plants import QuadrupleTank

PLANT = QuadrupleTank()
FAST = TrainSettings(epochs=3, progress=False)


def tank_pairs(m: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(PLANT.x_min, PLANT.x_max, (m, 4))
    u = rng.uniform(PLANT.u_min, PLANT.u_max, (m, 2))
    return np.concatenate([u, x], axis=1).astype(np.float32), PLANT.step(x, u).astype(np.float32)


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    return tank_pairs(3000)


@pytest.fixture(scope="module")
def small() -> tuple[np.ndarray, np.ndarray]:
    return tank_pairs(400, seed=1)


@pytest.fixture(scope="module")
def trained(data) -> TrainResult:
    return train(*data, architecture=Architecture(4, 2, (12, 12)), settings=replace(FAST, epochs=20, lr=1e-2))


def random_network(residual: bool, hidden=(7, 5, 6), seed: int = 3) -> FNN:
    arch = Architecture(4, 2, hidden, residual=residual)
    norm = Normalization(
        (1.6, 2.0, 0.7, 0.7, 0.7, 0.7), (0.9, 1.1, 0.3, 0.3, 0.3, 0.3), (0.01, -0.02, 0.0, 0.03), (0.02, 0.03, 0.01, 0.02)
    )
    return FNN(arch, norm, generator=torch.Generator().manual_seed(seed))


# --------------------------------------------------------------------------------------
# network and training
# --------------------------------------------------------------------------------------
def test_architecture_validation_and_shapes():
    arch = Architecture(4, 2, (10, 10, 10))
    assert arch.label == "10x3" and arch.n_in == 6
    assert arch.tensor_shapes()["layers.0.weight"] == (10, 6)
    assert Architecture.from_dict(arch.to_dict()) == arch
    with pytest.raises(ConfigurationError, match="hidden"):
        Architecture(4, 2, ())
    with pytest.raises(ConfigurationError, match="activation"):
        Architecture(4, 2, (5,), activation="relu")
    with pytest.raises(ConfigurationError, match="nx"):
        Architecture(0, 2, (5,))


def test_forward_takes_and_returns_physical_units(data):
    v, y = data
    res = train(v, y, architecture=Architecture(4, 2, (8,)), settings=FAST)
    net = res.network()
    with torch.no_grad():
        pred = net(torch.from_numpy(v[:50])).numpy()
    assert np.abs(pred - y[:50]).max() < 0.05  # metres: the prediction is a level, not a z-score
    assert np.allclose(net.in_mean.numpy(), v.mean(0), rtol=0.05, atol=0.05)  # statistics of the training rows


def test_training_lowers_the_loss(trained):
    h = trained.history
    assert h[-1].val_mse < 0.5 * h[0].val_mse
    assert h[-1].train_loss < h[0].train_loss
    assert trained.mse_test < 2e-5 and trained.mse_train < 2e-5
    assert trained.n_train + trained.n_test == 3000 and trained.n_test == 600
    assert trained.seconds > 0 and trained.seconds_per_epoch > 0


def test_selected_state_has_the_lowest_validation_loss(trained):
    vals = [r.val_mse for r in trained.history]
    assert trained.mse_val == min(vals)
    assert trained.best_epoch == int(np.argmin(vals))


def test_training_is_deterministic_and_leaves_global_state_alone(small):
    arch = Architecture(4, 2, (6, 6))
    rng_before = torch.get_rng_state()
    threads = torch.get_num_threads()
    a = train(*small, architecture=arch, settings=FAST)
    assert torch.equal(torch.get_rng_state(), rng_before)
    assert torch.get_num_threads() == threads
    b = train(*small, architecture=arch, settings=FAST)
    c = train(*small, architecture=arch, settings=replace(FAST, seed=1))
    assert all(np.array_equal(a.state[k], b.state[k]) for k in a.state)
    assert a.mse_test == b.mse_test
    assert not np.array_equal(a.state["layers.0.weight"], c.state["layers.0.weight"])


def test_resplit_every_20_epochs(small):
    seen: list[EpochRecord] = []
    res = train(*small, architecture=Architecture(4, 2, (4,)), settings=replace(FAST, epochs=45), callback=seen.append)
    assert [r.epoch for r in seen if r.resplit] == [0, 20, 40]
    assert tuple(seen) == res.history and len(seen) == 45
    short = train(*small, architecture=Architecture(4, 2, (4,)), settings=replace(FAST, epochs=7, resplit_every=3))
    assert [r.epoch for r in short.history if r.resplit] == [0, 3, 6]


def test_lr_schedules_are_applied(small):
    arch = Architecture(4, 2, (4,))
    cos = train(*small, architecture=arch, settings=replace(FAST, epochs=4, lr_schedule="cosine", lr=1e-2))
    lrs = [r.lr for r in cos.history]
    assert lrs[0] == pytest.approx(1e-2) and all(x > y for x, y in itertools.pairwise(lrs))
    step = train(*small, architecture=arch, settings=replace(FAST, epochs=4, lr_schedule="step", step_every=2, step_gamma=0.1))
    assert [r.lr for r in step.history] == pytest.approx([1e-3, 1e-3, 1e-4, 1e-4])


def test_memory_mapped_npz_gives_the_same_network(small, tmp_path):
    path = tmp_path / "d.npz"
    np.savez(path, inputs=small[0], targets=small[1])
    v, y = open_arrays(path)
    assert isinstance(v, np.memmap) and np.array_equal(v, small[0])
    arch = Architecture(4, 2, (5,))
    ref = train(*small, architecture=arch, settings=FAST)
    mm = train(path, architecture=arch, settings=replace(FAST, chunk_rows=128))  # several chunks per epoch
    assert all(np.allclose(ref.state[k], mm.state[k], rtol=1e-5, atol=1e-7) for k in ref.state)

    class DataSet:
        inputs, targets = v, y

    assert train(DataSet(), architecture=arch, settings=FAST).mse_test == ref.mse_test


def test_bad_training_input(small):
    v, y = small
    arch = Architecture(4, 2, (4,))
    bad = v.copy()
    bad[7, 3] = np.nan
    with pytest.raises(NotFiniteError, match="rows"):
        train(bad, y, architecture=arch, settings=FAST)
    with pytest.raises(DimensionError, match="widths"):
        train(v, y, architecture=Architecture(3, 3, (4,)), settings=FAST)
    with pytest.raises(DimensionError, match="targets"):
        train(v, y[:-1], architecture=arch, settings=FAST)
    with pytest.raises(DimensionError, match="enough rows"):
        train(v[:3], y[:3], architecture=arch, settings=FAST)
    with pytest.raises(ConfigurationError, match="epochs"):
        TrainSettings(epochs=0)
    with pytest.raises(ConfigurationError, match="lr_schedule"):
        TrainSettings(lr_schedule="linear")  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="device"):
        TrainSettings(device="no-such-device")


# --------------------------------------------------------------------------------------
# sweep
# --------------------------------------------------------------------------------------
FAKE_VAL = {5: 3e-6, 10: 1e-6, 15: 2e-6}
FAKE_TEST = {5: 3e-6, 10: 2e-6, 15: 0.5e-6}  # lowest test is NOT the lowest validation


def fake_trainer(inputs, targets, *, architecture, settings):
    n, layers = architecture.hidden[0], len(architecture.hidden)
    val = FAKE_VAL[n] * layers
    return TrainResult(
        architecture=architecture,
        normalization=Normalization.identity(architecture),
        settings=settings,
        mse_train=val * 0.9,
        mse_val=val,
        mse_test=FAKE_TEST[n] * layers,
        best_epoch=0,
        epochs=settings.epochs,
        seconds=0.01,
        n_train=int(inputs.shape[0] * 0.8),
        n_test=int(inputs.shape[0] * 0.2),
        history=(),
        state={},
    )


def test_sweep_selects_the_lowest_validation_loss(small):
    with ThreadPoolExecutor(2) as ex:
        res = sweep(*small, settings=FAST, executor=ex, trainer=fake_trainer, progress=False)
    assert isinstance(res, SweepResult) and len(res.rows) == 9
    assert [(r.neurons, r.layers) for r in res.rows] == [(n, layers) for layers in (1, 2, 3) for n in (5, 10, 15)]
    assert res.selected_index == 2 and [r.index for r in res.rows if r.selected] == [2]  # 10 x 1
    assert min(res.rows, key=lambda r: r.mse_test).index == 3  # the test set did not choose
    table = res.format_table(compare_paper=True)
    assert "MSE_train" in table and "*  2" in table and "2.174e-06" in table
    loaded = json.loads(res.to_json())
    assert loaded["selected"] == 2 and loaded["criterion"] == "mse_val" and len(loaded["rows"]) == 9


def test_sweep_on_local_processes(small):
    res = sweep(*small, grid=[(4,), (3, 3)], settings=replace(FAST, epochs=2), max_workers=2, progress=False)
    assert [r.hidden for r in res.rows] == [(4,), (3, 3)]
    assert sum(r.selected for r in res.rows) == 1
    sel = min(res.rows, key=lambda r: r.mse_val)
    assert sel.selected and res.selected.architecture.hidden == sel.hidden
    assert all(np.isfinite(r.mse_test) for r in res.rows)


def test_sweep_on_a_dask_cluster(small):
    distributed = pytest.importorskip("distributed")
    grid = paper_grid(layers=(1,))
    settings = replace(FAST, epochs=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        fake = sweep(
            *small, grid=grid, settings=settings, address=cluster.scheduler_address, trainer=fake_trainer, progress=False
        )
        real = sweep(*small, grid=grid, settings=settings, address=cluster.scheduler_address, progress=False)
    assert fake.selected_index == 2
    with ThreadPoolExecutor(1) as ex:
        local = sweep(*small, grid=grid, settings=settings, executor=ex, progress=False)
    assert [r.mse_test for r in real.rows] == [r.mse_test for r in local.rows]  # same data and seed: same networks


def test_sweep_without_distributed_says_what_to_install(small, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ConfigurationError, match="pip install distributed"):
        sweep(*small, settings=FAST, address="tcp://127.0.0.1:1", trainer=fake_trainer, progress=False)


# --------------------------------------------------------------------------------------
# artifacts
# --------------------------------------------------------------------------------------
FP = "QuadrupleTank(Table 1, rk4x1)"


@pytest.fixture
def saved(trained, data, tmp_path):
    paths = save_network(
        tmp_path / "fnn", trained.network(), dt=5.0, plant_fingerprint=FP, data_hash=hash_arrays(*data), result=trained
    )
    return paths


def test_artifact_round_trip(saved, trained, data):
    assert saved.card.name == "fnn.json" and saved.weights.name == "fnn.safetensors"
    net, card = load_network(saved.card, plant_fingerprint=FP, dt=5.0, nx=4, nu=2, architecture=trained.architecture)
    v = torch.from_numpy(data[0][:100])
    with torch.no_grad():
        assert torch.equal(net(v), trained.network()(v))
    assert card.metrics["mse_test"] == trained.mse_test and card.training["batch_size"] == 128
    assert card.normalization == trained.normalization and card.data_hash.startswith("sha256:")
    assert {"torch", "numpy", "python"} <= set(card.versions) and card.created
    assert json.loads(saved.card.read_text())["architecture"]["residual"] is True


def test_artifact_refuses_mismatches(saved):
    with pytest.raises(ArtifactError, match="plant_fingerprint"):
        load_network(saved.card, plant_fingerprint="FineTank", dt=5.0)
    with pytest.raises(ArtifactError, match="dt"):
        load_network(saved.card, plant_fingerprint=FP, dt=1.0)
    with pytest.raises(ArtifactError, match="nx"):
        load_network(saved.card, plant_fingerprint=FP, dt=5.0, nx=3)
    with pytest.raises(ArtifactError, match="architecture"):
        load_network(saved.card, plant_fingerprint=FP, dt=5.0, architecture=Architecture(4, 2, (10, 10, 10)))
    assert isinstance(ArtifactError("x"), ConfigurationError)


def test_artifact_refuses_damaged_files(saved):
    good = saved.weights.read_bytes()
    flipped = bytearray(good)
    flipped[-3] ^= 0xFF
    saved.weights.write_bytes(bytes(flipped))
    with pytest.raises(ArtifactError, match="sha256"):
        load_network(saved.card, plant_fingerprint=FP, dt=5.0)
    saved.weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(ArtifactError, match="sha256"):
        load_network(saved.card, plant_fingerprint=FP, dt=5.0)
    saved.weights.write_bytes(good)
    text = saved.card.read_text()
    saved.card.write_text(text[: len(text) // 2])
    with pytest.raises(ArtifactError, match="truncated or corrupt"):
        load_network(saved.card, plant_fingerprint=FP, dt=5.0)
    card = json.loads(text)
    card["tensor_shapes"]["layers.0.weight"] = [3, 6]
    saved.card.write_text(json.dumps(card))
    with pytest.raises(ArtifactError, match="tensor shapes"):
        load_network(saved.card, plant_fingerprint=FP, dt=5.0)
    saved.card.write_text(text)
    saved.weights.unlink()
    with pytest.raises(ArtifactError, match="missing"):
        load_network(saved.card, plant_fingerprint=FP, dt=5.0)


def test_artifact_does_not_overwrite_silently(saved, trained):
    before = saved.card.read_text()
    with pytest.raises(ConfigurationError, match="exists"):
        save_network(saved.card, trained.network(), dt=5.0, plant_fingerprint=FP, data_hash="h")
    assert saved.card.read_text() == before
    save_network(saved.card, trained.network(), dt=5.0, plant_fingerprint=FP, data_hash="h", overwrite=True)
    assert read_card(saved.card).data_hash == "h"
    with pytest.raises(ConfigurationError, match="dt"):
        save_network(saved.card.with_name("x"), trained.network(), dt=-1.0, plant_fingerprint=FP, data_hash="h")


# --------------------------------------------------------------------------------------
# the network as a model
# --------------------------------------------------------------------------------------
def model_points(n: int, seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(PLANT.x_min, PLANT.x_max, (n, 4)), rng.uniform(PLANT.u_min, PLANT.u_max, (n, 2))


@pytest.mark.parametrize("path", ["compiled", "numpy"])
@pytest.mark.parametrize("residual", [True, False])
def test_analytic_jacobians_equal_autograd_and_finite_differences(residual, path):
    model = NetworkModel.like(PLANT, random_network(residual), jacobians=path)
    x, u = model_points(5)
    y, a, b = model.step_and_jacobians(x, u)
    y2, a2, b2 = model.step_and_jacobians_autograd(x, u)
    assert np.abs(y - y2).max() < 1e-12
    assert np.abs(a - a2).max() < 1e-8 and np.abs(b - b2).max() < 1e-8
    h = 1e-6
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        fd = (model.step(x + e, u) - model.step(x - e, u)) / (2 * h)
        assert np.abs(fd - a[:, :, i]).max() < 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (model.step(x, u + e) - model.step(x, u - e)) / (2 * h)
        assert np.abs(fd - b[:, :, j]).max() < 1e-6
    auto = NetworkModel.like(PLANT, random_network(residual), jacobians="autograd")
    assert np.abs(auto.jacobians(x, u)[0] - a).max() < 1e-8


@pytest.mark.parametrize(("hidden", "residual"), [((9,), True), ((7, 5), False), ((7, 5, 6), False), ((6, 8, 5, 7), True)])
def test_compiled_path_equals_numpy_on_every_evaluation(hidden, residual):
    numpy_model = NetworkModel.like(PLANT, random_network(residual, hidden), jacobians="numpy")
    compiled = numpy_model.with_jacobians("compiled")
    assert compiled.jacobian_path == "compiled" and numpy_model.jacobian_path == "numpy"
    x, u = model_points(7, seed=8)
    w = np.random.default_rng(9).normal(size=(7, 4))
    np.testing.assert_allclose(compiled.step(x, u), numpy_model.step(x, u), rtol=0, atol=1e-14)
    for got, ref in zip(compiled.step_and_jacobians(x, u), numpy_model.step_and_jacobians(x, u), strict=True):
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)
    hessians = compiled.weighted_hessians(x, u, w)
    for got, ref in zip(hessians, numpy_model.weighted_hessians(x, u, w), strict=True):
        assert np.abs(ref).max() > 1e-6
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    full = np.block([[hessians[0], hessians[1]], [np.swapaxes(hessians[1], -1, -2), hessians[2]]])
    assert np.array_equal(full, np.swapaxes(full, -1, -2))  # mirrored, not symmetric to rounding
    # batch shapes and broadcasting as the numpy path
    a, b = compiled.jacobians(x[:6].reshape(2, 3, 4), u[:6].reshape(2, 3, 2))
    assert a.shape == (2, 3, 4, 4) and b.shape == (2, 3, 4, 2)
    np.testing.assert_allclose(compiled.step(x, u[0]), numpy_model.step(x, u[0]), rtol=0, atol=1e-14)
    assert compiled.step(x[0], u[0]).shape == (4,)
    assert compiled.weighted_hessians(x[0], u[0], w[0])[0].shape == (4, 4)
    with pytest.raises(NotFiniteError):
        compiled.step_and_jacobians(np.array([0.5, np.inf, 0.5, 0.5]), np.ones(2))
    assert np.array_equal(compiled.step(x, u), compiled.step_and_jacobians(x, u)[0])  # the same bits
    kernels = compiled._kernels
    signatures = len(kernels.step_and_jacobians.signatures)
    for got, ref in zip(
        compiled.step_and_jacobians(np.asfortranarray(x[:5].T).T, np.asfortranarray(u[:5].T).T),
        compiled.step_and_jacobians(x[:5], u[:5]),
        strict=True,
    ):
        assert np.array_equal(got, ref)
    assert len(kernels.step_and_jacobians.signatures) == signatures  # Fortran-ordered inputs: no new compilation


@pytest.mark.parametrize("hidden", [(), (1,), (9,), (7, 5), (3, 20, 2), (15, 15, 15), (6, 8, 5, 7)])
def test_compiled_jacobians_and_hessians_of_a_batch_are_those_of_each_point_bitwise(hidden):
    """The batched kernels (points side by side in every layer) sum in the per-point kernels' order."""
    kernels = pytest.importorskip("nn.kernels")
    numba = pytest.importorskip("numba")
    if numba.config.USING_SVML:  # pragma: no cover - a vectorised exp may round otherwise
        pytest.skip("numba uses SVML: the batched kernels' exp may round otherwise")
    rng = np.random.default_rng(len(hidden) + sum(hidden))
    sizes = [6, *hidden, 4]
    weights = [rng.normal(size=(sizes[i + 1], sizes[i])) for i in range(len(sizes) - 1)]
    biases = [rng.normal(size=sizes[i + 1]) for i in range(len(sizes) - 1)]
    params, layout = kernels.pack(weights, biases)
    for n in (2, 3, 5, 7, 9):
        v = rng.normal(size=(n, 6)) * (30.0 if n == 7 else 1.0)  # n = 7: saturated activations
        for residual in (True, False):
            batched = kernels.step_and_jacobians(v, params, layout, residual)
            each = kernels._step_and_jacobians_each(v, params, layout, residual)
            for got, ref in zip(batched, each, strict=True):
                assert got.shape == ref.shape and np.array_equal(got, ref)
            one = kernels.step_and_jacobians(v[1:2], params, layout, residual)  # a single point: the per-point kernel
            for got, ref in zip(one, each, strict=True):
                assert np.array_equal(got[0], ref[1])
        w = rng.normal(size=(n, 4))
        w[0] = 0.0  # a point without curvature: its terms are skipped
        batched_h = kernels.weighted_hessians(v, w, params, layout)
        each_h = kernels._weighted_hessians_each(v, w, params, layout)
        assert batched_h.shape == each_h.shape == (n, 6, 6)
        assert np.array_equal(batched_h, each_h) and np.array_equal(np.signbit(batched_h), np.signbit(each_h))


@pytest.mark.parametrize("path", ["compiled", "numpy"])
def test_network_model_and_nnmpc_pickle_on_every_path(path):
    """A process pool receives controllers pickled: the compiled kernels (a module) are loaded again."""
    import pickle

    from convexmpc import NNMPC

    model = NetworkModel.like(PLANT, random_network(True), jacobians=path)
    again = pickle.loads(pickle.dumps(model))
    assert again.jacobian_path == path
    x, u = model_points(4, seed=11)
    for got, ref in zip(again.step_and_jacobians(x, u), model.step_and_jacobians(x, u), strict=True):
        assert np.array_equal(got, ref)
    ctrl = NNMPC(model)
    copy = pickle.loads(pickle.dumps(ctrl))
    x_ss, u_ss = PLANT.steady_state(0.5, 0.75)
    assert np.array_equal(copy.step(PLANT.nominal_state, x_ss, u_ss).u, ctrl.step(PLANT.nominal_state, x_ss, u_ss).u)


def test_a_numba_that_fails_leaves_the_default_on_numpy(monkeypatch):
    """numba found but unusable (refusing the numpy, no cache location): the default path is numpy, an explicit one says why."""
    import pickle

    import nn.model

    model = NetworkModel.like(PLANT, random_network(True))
    assert model.jacobian_path == "compiled"
    pickled = pickle.dumps(model)

    def broken() -> None:
        raise RuntimeError("cannot cache function '_width': no locator available")

    monkeypatch.setattr(nn.model, "_import_kernels", broken)
    fallback = NetworkModel.like(PLANT, random_network(True))
    assert fallback.jacobian_path == "numpy"
    x, u = model_points(3)
    np.testing.assert_allclose(fallback.step(x, u), model.step(x, u), rtol=0, atol=1e-14)
    with pytest.raises(MissingDependencyError, match="cannot cache"):
        NetworkModel.like(PLANT, random_network(True), jacobians="compiled")
    assert pickle.loads(pickled).jacobian_path == "numpy"  # unpickled in a worker where numba fails
    monkeypatch.undo()
    monkeypatch.setitem(sys.modules, "numba", None)  # ... or where it is missing
    monkeypatch.delitem(sys.modules, "nn.kernels", raising=False)
    assert pickle.loads(pickled).jacobian_path == "numpy"


def test_default_path_is_compiled_with_numba_else_numpy(monkeypatch):
    import nn.model

    assert NetworkModel.like(PLANT, random_network(True)).jacobian_path == "compiled"
    monkeypatch.setattr(nn.model, "compiled_available", lambda: False)
    assert NetworkModel.like(PLANT, random_network(True)).jacobian_path == "numpy"
    monkeypatch.setitem(sys.modules, "numba", None)  # numba not installed: asking for the path says which extra
    monkeypatch.delitem(sys.modules, "nn.kernels", raising=False)
    with pytest.raises(MissingDependencyError, match="numba"):
        NetworkModel.like(PLANT, random_network(True), jacobians="compiled")


def test_model_step_matches_the_torch_network_and_batches(trained):
    net = trained.network()
    model = NetworkModel.like(PLANT, net)
    x, u = model_points(6)
    with torch.no_grad():
        ref = net.double()(torch.from_numpy(np.concatenate([u, x], 1))).numpy()
    assert np.abs(model.step(x, u) - ref).max() < 1e-12
    rows = np.stack([model.step(x[i], u[i]) for i in range(6)])
    np.testing.assert_allclose(model.step(x, u), rows, rtol=0, atol=1e-14)  # BLAS gemm vs gemv: last bits only
    a, b = model.jacobians(x.reshape(2, 3, 4), u.reshape(2, 3, 2))
    assert a.shape == (2, 3, 4, 4) and b.shape == (2, 3, 4, 2)
    assert np.allclose(a.reshape(6, 4, 4)[4], model.jacobians(x[4], u[4])[0], rtol=0, atol=1e-14)
    assert model.step(x, u[0]).shape == (6, 4)  # broadcast of one input over states
    assert model.step(x[0], u[0]).shape == (4,)


def test_model_rejects_bad_input(trained):
    model = NetworkModel.like(PLANT, trained.network())
    with pytest.raises(DimensionError, match="x"):
        model.step(np.zeros(3), np.zeros(2))
    with pytest.raises(DimensionError, match="u"):
        model.jacobians(np.zeros(4), np.zeros(3))
    with pytest.raises(NotFiniteError):
        model.step(np.array([0.5, np.nan, 0.5, 0.5]), np.ones(2))
    with pytest.raises(ConfigurationError, match="jacobians"):
        NetworkModel.like(PLANT, trained.network(), jacobians="fd")  # type: ignore[arg-type]
    with pytest.raises(DimensionError, match="x_min"):
        NetworkModel(trained.network(), dt=5.0, x_min=np.zeros(3), x_max=np.ones(4), u_min=np.zeros(2), u_max=np.ones(2))
    assert not issubclass(DimensionError, BoundsError)


def test_network_model_drives_the_sqp_controller(trained):
    model = NetworkModel.like(PLANT, trained.network())
    assert isinstance(model, Model)
    x_ss, u_ss = PLANT.steady_state(0.5, 0.75)
    ctrl = SQPController(model, horizon=5)
    sol = ctrl.step(PLANT.nominal_state, x_ss, u_ss)
    assert sol.u.shape == (2,) and np.isfinite(sol.u).all()
    assert np.all(sol.u >= PLANT.u_min - 1e-9) and np.all(sol.u <= PLANT.u_max + 1e-9)
    assert sol.X.shape == (6, 4)
