"""Tests of the encoder pretraining: generated shape data, training, weights, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from assemblerl.cli_encoder import encoder_app
from assemblerl.features import (
    EncoderWeightsError,
    PointNet2Encoder,
    default_weights_path,
    load_encoder_weights,
    make_encoder,
)
from assemblerl.features.pretrain import (
    PretrainConfig,
    predict,
    pretrain,
    recalibrate_batchnorm,
    record_path,
)
from assemblerl.features.shapes import (
    FURNITURE_SEEDS,
    SHAPE_CLASSES,
    Augmentation,
    classify_part,
    furniture_pool,
    make_dataset,
)
from assemblerl.furniture.procedural import from_name

TINY = {
    "n_points": 64,
    "max_points": 80,
    "n_train": 30,
    "n_val": 15,
    "epochs": 1,
    "batch_size": 8,
    "bn_points": 96,
    "n_bn": 16,
    "eval_points": 96,
}


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pretrain") / "tiny.pt"
    config = PretrainConfig(**TINY, seed=5)
    return config, pretrain(config, out, command="tiny", progress=False)


# ----------------------------------------------------------------------------- data


def test_dataset_is_deterministic_and_class_balanced():
    a = make_dataset(47, 64, seed=3)
    b = make_dataset(47, 64, seed=3)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert a.points.shape == (47, 64, 3) and a.points.dtype == np.float32
    assert a.labels.dtype == np.int64 and a.classes == SHAPE_CLASSES
    counts = np.bincount(a.labels, minlength=len(SHAPE_CLASSES))
    assert counts.max() - counts.min() <= 1 and counts.sum() == 47
    # clouds are normalised as the encoder does (cube mode): centred, max |coord| ~ 1
    np.testing.assert_allclose(a.points.mean(axis=1), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.abs(a.points).max(axis=(1, 2)), 0.999999, atol=1e-5)
    for other in (
        make_dataset(47, 64, seed=4),
        make_dataset(47, 64, seed=3, split="val"),
        make_dataset(47, 64, seed=3, epoch=1),
    ):
        assert not np.array_equal(a.points, other.points)


def test_dataset_samples_do_not_depend_on_the_set_size():
    small, large = make_dataset(15, 32, seed=1), make_dataset(30, 32, seed=1)
    assert np.bincount(small.labels).tolist() == [1] * 15
    same = [i for i in range(15) if small.labels[i] == large.labels[i]]
    for i in same:  # sample i has its own generator
        np.testing.assert_array_equal(small.points[i], large.points[i])


def test_class_subset_and_bad_arguments():
    data = make_dataset(6, 16, classes=("rod", "disc"))
    assert data.classes == ("rod", "disc") and np.bincount(data.labels).tolist() == [3, 3]
    with pytest.raises(ValueError, match="classes"):
        make_dataset(4, 16, classes=("rod", "teapot"))
    with pytest.raises(ValueError, match="split"):
        make_dataset(4, 16, split="holdout")
    with pytest.raises(ValueError, match="scale_range"):
        Augmentation(scale_range=(1.2, 1.0))
    with pytest.raises(ValueError, match="n_train"):
        PretrainConfig(n_train=0)
    for lr in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lr must be a finite number > 0"):
            PretrainConfig(lr=lr)


def test_furniture_parts_are_classified_by_shape():
    table = {p.name: classify_part(p.mesh) for p in from_name("proc_table_s0").parts}
    assert table == {"top": "plank", "leg1": "bar", "leg2": "bar", "leg3": "bar", "leg4": "bar"}
    stool = {classify_part(p.mesh) for p in from_name("proc_stool_s1").parts}
    assert "rod" in stool
    pool = furniture_pool("train")
    assert {"plank", "strip", "bar", "rod", "disc"} <= set(pool)
    assert set(FURNITURE_SEEDS["train"]).isdisjoint(FURNITURE_SEEDS["test"])


# ----------------------------------------------------------------------------- training


def test_tiny_pretrain_writes_loadable_weights(tiny_run):
    _, result = tiny_run
    assert result.weights.is_file() and result.record == record_path(result.weights)
    loaded = load_encoder_weights(result.weights)
    assert loaded.num_classes == len(SHAPE_CLASSES) and loaded.layout == "mlp"
    for key, value in result.model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key]), key
    record = json.loads(result.record.read_text())
    assert record["command"] == "tiny" and record["config"]["n_train"] == 30
    assert record["classes"] == list(SHAPE_CLASSES)
    assert record["val_accuracy"] == result.val_accuracy and len(record["history"]) == 1
    assert record["val_accuracy_at_eval_points"] == result.eval_points_accuracy
    assert 0.0 <= result.eval_points_accuracy <= 1.0
    assert not list(result.weights.parent.glob(".*"))  # atomic writes left no temp file

    # PointNet2Encoder(weights=path) gives the in-memory model's 256-d features
    parts = [p.mesh.sample(200, seed=0) for p in from_name("proc_chair_s0").parts[:3]]
    encoder = PointNet2Encoder(weights=result.weights, n_points=64)
    clouds = [encoder.prepare(p) for p in parts]
    pos = torch.from_numpy(np.concatenate(clouds))
    batch = torch.arange(len(clouds)).repeat_interleave(64)
    with torch.no_grad():
        expected = result.model.eval().embed(pos, batch).numpy()
    np.testing.assert_allclose(encoder.encode(parts), expected, rtol=1e-5, atol=1e-5)


def test_pretrain_is_deterministic_for_a_seed(tiny_run, tmp_path):
    config, result = tiny_run
    again = pretrain(config, tmp_path / "again.pt", progress=False)
    assert again.history[0].loss == result.history[0].loss
    for key, value in result.model.state_dict().items():
        assert torch.equal(value, again.model.state_dict()[key]), key


# ----------------------------------------------------------------------------- shipped


def test_shipped_weights_give_a_256d_feature():
    path = default_weights_path()
    assert path.is_file() and path.stat().st_size < 10_000_000
    record = json.loads(record_path(path).read_text())
    assert record["command"].startswith("assemblerl encoder pretrain")
    encoder = make_encoder("pointnet2", weights="default")
    assert encoder.pretrained and encoder.weights == path
    parts = [p.mesh.sample(2048, seed=0) for p in from_name("proc_table_s0").parts[:2]]
    feats = encoder.encode(parts)
    assert feats.shape == (2, 256) and feats.dtype == np.float32
    assert np.isfinite(feats).all() and feats.std(axis=1).min() > 1e-3
    assert not np.allclose(feats[0], feats[1], atol=1e-3)  # top and leg differ
    np.testing.assert_array_equal(feats, encoder.encode(parts))


def test_shipped_encoder_classifies_held_out_shapes():
    """A fresh draw of the test split (unseen furniture seeds, new seed), at the 1024
    points the encoder is used with: far above chance (1/15)."""
    model = load_encoder_weights(default_weights_path())
    classes = json.loads(record_path(default_weights_path()).read_text())["classes"]
    data = make_dataset(4 * len(classes), 1024, seed=987_654, split="test", classes=classes)
    accuracy = float(np.mean(predict(model, data.points) == data.labels))
    assert accuracy >= 0.5, accuracy


# ----------------------------------------------------------------------------- CLI


def test_cli_pretrain_writes_weights(tmp_path):
    out = tmp_path / "cli" / "enc.pt"
    args = ["pretrain", "--out", str(out), "--epochs", "1", "--n-train", "16", "--n-val", "8"]
    args += ["--n-points", "48", "--batch-size", "8", "--eval-points", "0", "--bn-points", "0"]
    args += ["--no-progress"]
    res = CliRunner().invoke(encoder_app, args)
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output
    assert load_encoder_weights(out).num_classes == len(SHAPE_CLASSES)
    record = json.loads(record_path(out).read_text())
    assert record["command"].startswith("assemblerl encoder pretrain --out ")
    assert "--n-points 48" in record["command"] and record["config"]["eval_points"] is None
    assert record["config"]["bn_points"] is None

    info = CliRunner().invoke(encoder_app, ["info", "--weights", str(out)])
    assert info.exit_code == 0, info.output
    assert "15 classes" in info.output


def test_cli_rejects_bad_options(tmp_path):
    res = CliRunner().invoke(
        encoder_app, ["pretrain", "--out", str(tmp_path / "x.pt"), "--epochs", "0"]
    )
    assert res.exit_code == 2 and "epochs" in res.output


def test_corrupt_weights_file_raises_naming_the_file(tmp_path):
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"this is not a torch file")
    with pytest.raises(EncoderWeightsError, match=r"corrupt\.pt") as info:
        PointNet2Encoder(weights=bad)
    assert info.value.path == str(bad)
    res = CliRunner().invoke(encoder_app, ["info", "--weights", str(bad)])
    assert res.exit_code == 2 and "corrupt.pt" in res.output


def test_batchnorm_recalibration_only_changes_running_statistics(tiny_run):
    _, result = tiny_run
    model = load_encoder_weights(result.weights)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    recalibrate_batchnorm(model, make_dataset(8, 128, seed=1).points, batch_size=4)
    assert not model.training
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all("running_" in k or "num_batches" in k for k in changed)
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert all(m.momentum == 0.1 for m in norms)


def test_a_diverged_pretraining_writes_nothing(tmp_path):
    out = tmp_path / "w.pt"
    with pytest.raises(EncoderWeightsError, match=r"training diverged: .* NaN or inf") as info:
        pretrain(PretrainConfig(**{**TINY, "lr": 1e30}, seed=5), out, progress=False)
    assert info.value.path == str(out)
    assert list(tmp_path.iterdir()) == []


def test_weights_holding_nan_are_refused_naming_the_entry(tiny_run, tmp_path):
    state = torch.load(tiny_run[1].weights, weights_only=True)
    key = next(k for k, v in state.items() if v.is_floating_point())
    state[key] = torch.full_like(state[key], float("nan"))
    bad = tmp_path / "nan.pt"
    torch.save(state, bad)
    with pytest.raises(EncoderWeightsError, match=f"entry '{key}' holds NaN or inf"):
        PointNet2Encoder(weights=bad)
