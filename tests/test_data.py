"""Excitation signals (paper Table 2), data sets and their cards, the identify workflow."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from convexmpc.errors import ConfigurationError
from convexmpc.study.cli import main
from nn.dataset import generate_dataset, load_dataset
from nn.evaluate import prediction_errors
from nn.excitation import ExcitationSettings, excitation, prbs_bits
from plants import BatchSimulator, FineEffects, QuadrupleTank

U_MIN = np.array([0.0, 0.0])
U_MAX = np.array([3.26, 4.0])


@pytest.mark.parametrize("register", [7, 9, 10, 11])
def test_prbs_is_a_maximum_length_sequence(register: int) -> None:
    period = (1 << register) - 1
    bits = prbs_bits(2 * period, register, state=5)
    one = bits[:period]
    assert one.sum() == (period + 1) // 2  # an m-sequence has 2^(n-1) ones per period
    assert np.array_equal(bits[period:], one)  # and repeats exactly
    # two-valued autocorrelation of the +-1 sequence: N at lag 0, -1 elsewhere
    s = 2.0 * one - 1.0
    for lag in (1, 2, 3, period // 2):
        assert np.dot(s, np.roll(s, lag)) == -1.0


def test_prbs_phase_levels_and_switching_period() -> None:
    s = ExcitationSettings(prbs_days=1.0, constant_days=0.0)
    u = excitation(s, U_MIN, U_MAX, runs=2, seed=3)
    assert u.shape == (8640, 2, 2)  # one day split across the two runs
    for p in range(2):
        levels = np.unique(u[:, :, p])
        assert np.allclose(levels, [U_MIN[p], U_MAX[p]])
        # the level may only change at multiples of the switching period (500 s = 100 samples)
        changes = np.flatnonzero(np.diff(u[:, 0, p]) != 0) + 1
        assert changes.size > 10 and (changes % 100 == 0).all()
    assert not np.array_equal(u[:, 0, 0], u[:, 0, 1]), "the two pumps are decorrelated"
    assert abs(np.corrcoef(u[:, 0, 0], u[:, 0, 1])[0, 1]) < 0.2


def test_random_constant_phase_statistics() -> None:
    s = ExcitationSettings(prbs_days=0.0, constant_days=30.0)
    u = excitation(s, U_MIN, U_MAX, runs=1, seed=7)[:, 0, :]
    holds = u[::240]  # 1200 s = 240 samples per level
    assert np.array_equal(np.repeat(holds, 240, axis=0)[: u.shape[0]], u)
    assert (u >= U_MIN).all() and (u <= U_MAX).all()
    # uniform on [q_min, q_max]: mean and variance within sampling error (2160 levels)
    n = holds.shape[0]
    mean, var = holds.mean(axis=0), holds.var(axis=0)
    width = U_MAX - U_MIN
    assert np.all(np.abs(mean - (U_MIN + U_MAX) / 2) < 4 * width / np.sqrt(12 * n))
    assert np.all(np.abs(var / (width**2 / 12) - 1) < 0.15)


def test_prbs_then_constant_and_seeds() -> None:
    s = ExcitationSettings(prbs_days=0.25, constant_days=0.5)
    u = excitation(s, U_MIN, U_MAX, runs=3, seed=1)
    n_prbs = -(-s.prbs_samples // 3)
    assert set(np.unique(u[:n_prbs, :, 0])) <= {U_MIN[0], U_MAX[0]}
    assert len(np.unique(u[n_prbs:, 0, 0])) > 2
    assert np.array_equal(u, excitation(s, U_MIN, U_MAX, runs=3, seed=1))
    assert not np.array_equal(u, excitation(s, U_MIN, U_MAX, runs=3, seed=2))


def test_settings_validation() -> None:
    with pytest.raises(ConfigurationError, match="prbs_period"):
        ExcitationSettings(prbs_period=502.0)  # not a multiple of dt
    with pytest.raises(ConfigurationError, match="register"):
        ExcitationSettings(register=8)
    with pytest.raises(ConfigurationError, match="prbs_days"):
        ExcitationSettings(prbs_days=-1.0)
    paper = ExcitationSettings.paper()
    assert (paper.prbs_days, paper.constant_days, paper.prbs_period, paper.hold_period) == (30.0, 450.0, 500.0, 1200.0)
    assert paper.samples == 480 * 17280


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    sim = BatchSimulator(effects=FineEffects.all_on())
    out = tmp_path_factory.mktemp("data") / "set"
    return generate_dataset(sim, out, ExcitationSettings(prbs_days=0.05, constant_days=0.1), runs=4, seed=5, progress=False)


def test_dataset_rows_are_measured_one_step_pairs(dataset) -> None:  # type: ignore[no-untyped-def]
    card = dataset.card
    runs, steps = card["runs"], card["steps_per_run"]
    assert dataset.rows == runs * steps == card["rows"]
    # row t*runs + b: target of (t, b) is the measured level that is the state input of (t+1, b)
    t, b = 17, 2
    assert np.array_equal(dataset.targets[t * runs + b], dataset.inputs[(t + 1) * runs + b, 2:])
    # measured levels are quantised to 1 mm (1 mm resolution of the fine plant's sensors)
    y = np.asarray(dataset.targets[:200], dtype=np.float64)
    assert np.allclose(np.round(y * 1000.0), y * 1000.0, atol=2e-3)
    # replaying the inputs of run b on a fresh simulator reproduces its records
    sim = BatchSimulator(effects=FineEffects.all_on())
    rng = np.random.default_rng([5, 1])
    sim.reset(rng.uniform(0.3, 1.0, size=(runs, 4)), seed=5)
    u = np.asarray(dataset.inputs[: 30 * runs, :2], dtype=np.float64).reshape(30, runs, 2)
    _, meas = sim.run(u)
    assert np.allclose(meas.reshape(30 * runs, 4), dataset.targets[: 30 * runs], atol=1e-6)


def test_card_round_trip_and_refusals(dataset, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    again = load_dataset(dataset.path, plant_fingerprint=dataset.card["plant_fingerprint"])
    assert again.card == dataset.card
    assert again.card["excitation"] == ExcitationSettings(prbs_days=0.05, constant_days=0.1).to_dict()
    assert again.card["levels"] == "measured"
    with pytest.raises(ConfigurationError, match="plant_fingerprint"):
        load_dataset(dataset.path, plant_fingerprint="0123456789abcdef")
    # no silent overwrite
    sim = BatchSimulator(effects=FineEffects.all_on())
    with pytest.raises(ConfigurationError, match="exists"):
        generate_dataset(sim, dataset.path, ExcitationSettings(prbs_days=0.01, constant_days=0.0), runs=1, progress=False)
    # a modified array is caught by the hash; a truncated array and a corrupt card are rejected
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("inputs.npy", "targets.npy", "card.json"):
        (copy / name).write_bytes((dataset.path / name).read_bytes())
    tgt = np.load(copy / "targets.npy")
    tgt[3, 1] += 0.5
    np.save(copy / "targets.npy", tgt)
    with pytest.raises(ConfigurationError, match="data_hash"):
        load_dataset(copy)
    raw = (dataset.path / "inputs.npy").read_bytes()
    (copy / "inputs.npy").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ConfigurationError):
        load_dataset(copy)
    (copy / "card.json").write_text(json.dumps(dataset.card)[:40])
    with pytest.raises(ConfigurationError, match=r"card\.json"):
        load_dataset(copy)


def test_open_loop_errors_of_the_exact_model_are_the_noise(tmp_path: Path) -> None:
    """On data from an exact plant without noise, the plant's own model predicts perfectly."""
    sim = BatchSimulator(effects=FineEffects.all_off(), substeps=1)
    ds = generate_dataset(sim, tmp_path / "exact", ExcitationSettings(prbs_days=0.05, constant_days=0.05), runs=2, progress=False)
    err = prediction_errors(QuadrupleTank(), ds, horizon=5, starts=500)
    assert max(err.mse_by_step) < 1e-12  # float32 storage only
    noisy = BatchSimulator(effects=FineEffects.only("sensor_noise"), substeps=1)
    ds2 = generate_dataset(
        noisy, tmp_path / "noisy", ExcitationSettings(prbs_days=0.05, constant_days=0.05), runs=2, progress=False
    )
    e2 = prediction_errors(QuadrupleTank(), ds2, horizon=1, starts=2000)
    var = noisy.params.noise_variance
    assert 1.3 * var < e2.one_step < 3.0 * var  # noise on the start and on the target


def test_cli_generate_and_identify(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "d"
    short = ["--prbs-days", "0.05", "--constant-days", "0.1", "--runs", "4", "--no-progress"]
    assert main(["generate-data", "--out", str(data), *short]) == 0
    assert "one-step pairs" in capsys.readouterr().out
    card = json.loads((data / "card.json").read_text())
    assert card["excitation"]["prbs_days"] == 0.05 and card["runs"] == 4
    assert main(["generate-data", "--out", str(data), *short]) == 2  # exists, no --force
    assert "--force" in capsys.readouterr().err
    model = tmp_path / "m" / "net"
    argv = ["identify", "--data", str(data), "--out", str(model), "--epochs", "1", "--workers", "1", "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "MSE_test" in out and "2.174e-06" in out  # our Table 4 beside the paper's
    for suffix in (".json", ".safetensors", ".sweep.json"):
        assert (model.parent / f"net{suffix}").is_file()
    assert main(argv) == 2  # no silent overwrite


def test_cli_identify_one_architecture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--hidden restricts the sweep; --lr-schedule reaches the training settings recorded in the card."""
    data = tmp_path / "d"
    short = ["--prbs-days", "0.05", "--constant-days", "0.1", "--runs", "4", "--no-progress"]
    assert main(["generate-data", "--out", str(data), *short]) == 0
    stem = tmp_path / "net"
    argv = ["identify", "--data", str(data), "--out", str(stem), "--epochs", "1", "--workers", "1", "--no-progress"]
    assert main([*argv, "--hidden", "5,5", "--lr-schedule", "cosine"]) == 0
    capsys.readouterr()
    card = json.loads(stem.with_suffix(".json").read_text())
    assert card["architecture"]["hidden"] == [5, 5]
    sweep = json.loads((tmp_path / "net.sweep.json").read_text())
    assert sweep["train_settings"]["lr_schedule"] == "cosine"
    assert len(sweep["sweep"]["rows"]) == 1
    assert main([*argv, "--hidden", "5,x", "--force"]) == 2
    assert "--hidden" in capsys.readouterr().err
