"""Bad input to ``assemblerl encoder``: typed one-line errors naming the file, exit code 2,
no traceback, and nothing half-written or overwritten.

The ``pretrain`` path checks must come before any training: ``_fit`` is replaced by a
function that fails the test if it is reached, so these tests train nothing.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import assemblerl.features.pretrain as pretrain_mod
from assemblerl.cli import app
from assemblerl.errors import AssemblerlError
from assemblerl.features import load_encoder_weights
from assemblerl.features.encoders import default_weights_path
from assemblerl.features.pointnet2 import EncoderWeightsError, PointNet2
from assemblerl.features.pretrain import (
    EpochStats,
    PretrainConfig,
    PretrainFileError,
    check_output_path,
    pretrain,
    read_record,
    record_path,
)
from assemblerl.features.shapes import SHAPE_CLASSES
from assemblerl.files import shared_mode

runner = CliRunner()
QUICK = ["--epochs", "1", "--n-train", "8", "--n-val", "8", "--n-points", "48"]
QUICK += ["--batch-size", "4", "--eval-points", "0", "--bn-points", "0", "--no-progress"]


def _one_line_error(res, *names: str) -> str:
    """Assert a clean exit-2 failure with one ``error: ...`` line naming ``names``."""
    out = res.output
    assert res.exit_code == 2, out
    assert "Traceback" not in out and not isinstance(res.exception, AssertionError), out
    line = out.strip().splitlines()[-1]
    assert line.startswith("error: "), out
    for name in names:
        assert name in line, out
    return line


@pytest.fixture
def no_training(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("training started before the output path was checked")

    monkeypatch.setattr(pretrain_mod, "_fit", fail)


@pytest.fixture
def weights(tmp_path) -> Path:
    """A copy of the shipped weights (the original is never touched)."""
    path = tmp_path / "good.pt"
    shutil.copyfile(default_weights_path(), path)
    return path


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# ----------------------------------------------------------------------------- pretrain -o


@pytest.mark.parametrize("name", ["w.json", "W.JSON"])
def test_pretrain_refuses_a_json_weights_name_before_training(tmp_path, no_training, name):
    out = tmp_path / name
    out.write_bytes(b"keep me")
    res = runner.invoke(app, ["encoder", "pretrain", "-o", str(out), *QUICK])
    line = _one_line_error(res, str(out))
    assert "record" in line and "overwrite the weights" in line
    assert _files(tmp_path) == {name: b"keep me"}
    with pytest.raises(PretrainFileError, match=r"suffix"):
        pretrain(PretrainConfig(), out)


def test_pretrain_refuses_an_existing_folder_before_training(tmp_path, no_training):
    out = tmp_path / "adir.pt"
    out.mkdir()
    (out / "inside.txt").write_text("keep")
    res = runner.invoke(app, ["encoder", "pretrain", "-o", str(out), *QUICK])
    line = _one_line_error(res, str(out))
    assert "folder" in line
    assert _files(tmp_path) == {"adir.pt/inside.txt": b"keep"}


@pytest.mark.parametrize("arg", ["", ".", "/"])
def test_pretrain_refuses_a_folder_name(tmp_path, no_training, monkeypatch, arg):
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["encoder", "pretrain", "-o", arg, *QUICK])
    assert "folder" in _one_line_error(res)
    assert _files(tmp_path) == {}


@pytest.mark.parametrize("sub", ["x.pt", "sub/x.pt"])
def test_pretrain_refuses_a_parent_that_is_a_file(tmp_path, no_training, sub):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    out = afile / sub
    res = runner.invoke(app, ["encoder", "pretrain", "-o", str(out), *QUICK])
    line = _one_line_error(res, str(afile))
    assert "not a folder" in line
    assert _files(tmp_path) == {"afile": b"keep"}


def test_pretrain_refuses_a_record_path_that_is_a_folder(tmp_path, no_training):
    out = tmp_path / "enc.pt"
    record_path(out).mkdir()
    res = runner.invoke(app, ["encoder", "pretrain", "-o", str(out), *QUICK])
    _one_line_error(res, str(record_path(out)))
    assert not out.exists()


def test_pretrain_refuses_to_replace_a_json_that_is_not_its_record(tmp_path, no_training):
    """``-o run/config.pt`` would have replaced the run's config.json by the record."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"furniture": "proc_table_s0"}')
    res = runner.invoke(app, ["encoder", "pretrain", "-o", str(run / "config.pt"), *QUICK])
    assert "is not a pretraining record" in _one_line_error(res, str(run / "config.json"))
    assert _files(tmp_path) == {"run/config.json": b'{"furniture": "proc_table_s0"}'}


def test_check_output_path_accepts_new_folders_and_existing_weights(tmp_path):
    assert check_output_path(tmp_path / "a" / "b" / "enc.pt") == tmp_path / "a" / "b" / "enc.pt"
    assert not (tmp_path / "a").exists()  # nothing created by the check
    (tmp_path / "old.pt").write_bytes(b"old")
    assert check_output_path(tmp_path / "old.pt") == tmp_path / "old.pt"


# ----------------------------------------------------------------------------- writing


@pytest.fixture
def fake_training(monkeypatch):
    """Replace training and evaluation by an untrained network (writing is what is tested)."""

    def fit(config, progress):
        torch.manual_seed(0)
        model = PointNet2(num_classes=len(config.classes), layout="mlp").eval()
        return model, [EpochStats(1, 1.0, 0.5, 0.5, 0.1)]

    monkeypatch.setattr(pretrain_mod, "_fit", fit)
    monkeypatch.setattr(pretrain_mod, "_finish", lambda config, model: (0.5, None))


def test_pretrain_writes_both_files_without_leaving_temp_files(tmp_path, fake_training):
    out = tmp_path / "new" / "enc.pt"
    res = runner.invoke(app, ["encoder", "pretrain", "-o", str(out), *QUICK])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.parent.iterdir()) == ["enc.json", "enc.pt"]
    assert load_encoder_weights(out).num_classes == len(SHAPE_CLASSES)
    record = json.loads(record_path(out).read_text())
    assert record["bytes"] == out.stat().st_size
    assert out.stat().st_mode & 0o777 == shared_mode()  # not mkstemp's 0600
    assert record_path(out).stat().st_mode & 0o777 == shared_mode()


def test_failed_write_leaves_old_outputs_and_no_temp_files(tmp_path, fake_training, monkeypatch):
    out = tmp_path / "enc.pt"
    out.write_bytes(b"old weights")
    old_record = b'{"config": {}, "classes": [], "history": []}'  # an earlier pretraining's
    record_path(out).write_bytes(old_record)

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pretrain_mod, "_record", broken)
    res = runner.invoke(app, ["encoder", "pretrain", "-o", str(out), *QUICK])
    assert "no space left on the device to write" in _one_line_error(res, str(out))
    assert _files(tmp_path) == {"enc.pt": b"old weights", "enc.json": old_record}


# ----------------------------------------------------------------------------- info: record


@pytest.mark.parametrize(
    ("content", "why"),
    [
        (b"{{{\n", "not valid JSON"),
        (b"\xff\xfe{}", "not UTF-8"),
        (b"[1, 2]", "JSON object"),
        (b'{"classes": 3}', "classes"),
    ],
)
def test_info_with_a_bad_record_names_the_record(weights, content, why):
    rec = record_path(weights)
    rec.write_bytes(content)
    res = runner.invoke(app, ["encoder", "info", "-w", str(weights)])
    line = _one_line_error(res, str(rec), why)
    assert line.startswith(f"error: {rec}: ")
    assert "15 classes" in res.output  # the weights' own summary is still shown first
    assert rec.read_bytes() == content
    with pytest.raises(PretrainFileError, match=why) as info:
        read_record(weights)
    assert info.value.path == str(rec)


def test_info_with_a_good_record(weights):
    record_path(weights).write_text(json.dumps({"classes": ["box", "[red]x[/red]"]}))
    res = runner.invoke(app, ["encoder", "info", "-w", str(weights)])
    assert res.exit_code == 0, res.output
    assert "classes: box, [red]x[/red]" in res.output  # no rich markup from the record
    assert read_record(weights) == {"classes": ["box", "[red]x[/red]"]}
    assert read_record(weights.with_name("none.pt")) is None


# ----------------------------------------------------------------------------- info: weights


def _pickled_module(path: Path) -> None:
    torch.save(torch.nn.Linear(2, 2), path)


def _truncated_zip(path: Path) -> None:
    data = default_weights_path().read_bytes()
    path.write_bytes(data[: len(data) // 3])


@pytest.mark.parametrize(
    ("make", "why"),
    [
        (lambda p: p.write_bytes(bytes(range(232, 256)) * 100), "not a torch weights file"),
        (lambda p: p.write_text('{"a": 1}\n'), "is a JSON file"),
        (lambda p: p.write_text("hello\n"), "is a text file"),
        (lambda p: p.write_bytes(b""), "empty"),
        (_truncated_zip, "corrupt or truncated"),
        (_pickled_module, "pickled torch.nn.modules.linear.Linear"),
    ],
)
def test_info_on_unreadable_weights_is_one_line(tmp_path, make, why):
    # a long folder name: the message must not be wrapped onto several lines either
    path = tmp_path / ("long_folder_name_" * 4) / "bad.pt"
    path.parent.mkdir()
    make(path)
    before = path.read_bytes()
    res = runner.invoke(app, ["encoder", "info", "-w", str(path)])
    line = _one_line_error(res, str(path), why)
    assert res.output.strip() == line and "weights_only` argument" not in line
    assert path.read_bytes() == before
    with pytest.raises(EncoderWeightsError) as info:
        load_encoder_weights(path)
    assert isinstance(info.value, AssemblerlError) and info.value.path == str(path)
    assert "\n" not in str(info.value) and len(str(info.value)) < len(str(path)) + 200
    assert info.value.__cause__ is not None  # torch's own error stays chained
