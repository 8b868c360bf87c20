"""Training runs: run directory contents, save/load, resume, evaluation of a perfect policy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from assemblerl.env import AssemblyEnv
from assemblerl.evaluation import evaluate_policy, run_episode
from assemblerl.oracle import correct_sequences
from assemblerl.training import (
    BEST_MODEL,
    CHECKPOINTS,
    FINAL_MODEL,
    RunDirectoryError,
    TrainConfig,
    load_model,
    make_env_fn,
    read_metrics,
    resume,
    train,
)

TINY = dict(
    furniture="proc_stool_s1",
    encoder="descriptor",
    n_points=2000,
    n_steps=32,
    batch_size=32,
    n_epochs=2,
    eval_every=32,
    checkpoint_every=64,
)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    config = TrainConfig(steps=96, masked=True, **TINY)
    return train(config, out=tmp_path_factory.mktemp("runs"), progress_bar=False)


@pytest.mark.slow
def test_run_directory_has_every_file(run_dir):
    names = {p.name for p in run_dir.iterdir()}
    assert {"config.json", "metrics.csv", "summary.json", BEST_MODEL, FINAL_MODEL, "tb"} <= names
    assert (run_dir / CHECKPOINTS / "state.json").is_file()
    rows = read_metrics(run_dir)
    assert [r["timesteps"] for r in rows] == [32, 64, 96]
    config = TrainConfig.load(run_dir / "config.json")
    assert config.steps == 96 and config.masked
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["timesteps"] == 96 and summary["n_parts"] == 4
    assert not list(run_dir.glob("**/.*.tmp*"))  # nothing half-written left behind


@pytest.mark.slow
def test_save_load_predict_identical(run_dir):
    config = TrainConfig.load(run_dir / "config.json")
    env = make_env_fn(config)()
    obs, _ = env.reset(seed=config.seed)
    a = load_model(run_dir / FINAL_MODEL, masked=True)
    b = load_model(run_dir / FINAL_MODEL)
    mask = env.action_masks()
    pa = a.predict(obs, deterministic=True, action_masks=mask)[0]
    pb = b.predict(obs, deterministic=True, action_masks=mask)[0]
    assert pa == pb and mask[int(pa)]


@pytest.mark.slow
def test_resume_continues_the_step_count(run_dir, tmp_path):
    import shutil

    copy = tmp_path / run_dir.name
    shutil.copytree(run_dir, copy)
    config = TrainConfig.load(copy / "config.json")
    config.steps = 160
    config.save(copy / "config.json")
    # simulate a kill after the checkpoint at 64: the evaluation at 96 is dropped
    resume(copy, progress_bar=False)
    rows = read_metrics(copy)
    assert [r["timesteps"] for r in rows] == [32, 64, 96, 128, 160]
    assert json.loads((copy / "summary.json").read_text())["timesteps"] == 160


def test_corrupt_run_files_raise_typed_errors(tmp_path):
    with pytest.raises(RunDirectoryError, match="config"):
        resume(tmp_path)
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(RunDirectoryError, match=r"model\.zip"):
        load_model(bad)
    (tmp_path / "config.json").write_text('{"furniture": "x", "colour": 1}')
    with pytest.raises(RunDirectoryError, match="colour"):
        TrainConfig.load(tmp_path / "config.json")


def test_perfect_policy_evaluates_to_sr_a_one():
    env = AssemblyEnv(furniture="proc_stool_s1", encoder="descriptor", n_points=2000)
    env.reset(seed=0)
    plan = next(correct_sequences(env.ground_truth, env.state, np.random.default_rng(0)))

    def perfect(env, obs):
        return plan[len(env.state.connections)]

    result = run_episode(perfect, env)
    assert result.sr_a and result.sr_con == 1.0 and result.length == len(plan)
    rows = evaluate_policy(_Predictor(perfect, env), env, episodes=3)
    assert [r.sr_a for r in rows] == [1.0, 1.0]


class _Predictor:
    """An SB3-like wrapper of a function policy."""

    def __init__(self, fn, env):
        self.fn, self.env = fn, env

    def predict(self, obs, deterministic=True, **_):
        return self.fn(self.env, obs), None


def test_with_overrides_reads_json_values_and_names_bad_fields():
    config = TrainConfig(**TINY).with_overrides(
        ["learning_rate=1e-3", "ent-coef=0", "masked=true", "furniture=lack"]
    )
    assert config.learning_rate == 1e-3 and config.ent_coef == 0 and config.masked is True
    assert config.furniture == "lack" and config.n_steps == TINY["n_steps"]
    with pytest.raises(ValueError, match=r"unknown config field 'lr'.*learning_rate"):
        TrainConfig().with_overrides(["lr=1e-3"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        TrainConfig().with_overrides(["learning_rate"])


@pytest.mark.slow
def test_cli_repeats_a_run_from_its_config_with_overrides(run_dir, tmp_path):
    from typer.testing import CliRunner

    from assemblerl.cli import app

    runner = CliRunner()
    config_file = str(run_dir / "config.json")
    args = ["train", "--config", config_file, "--set", "steps=32", "--set", "seed=3"]
    result = runner.invoke(app, [*args, "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    (new_dir,) = tmp_path.iterdir()
    expected = TrainConfig.load(run_dir / "config.json").with_overrides(["steps=32", "seed=3"])
    assert TrainConfig.load(new_dir / "config.json") == expected
    assert [r["timesteps"] for r in read_metrics(new_dir)] == [32]
    both = runner.invoke(
        app, ["train", "--config", config_file, "--seed", "1", "--out", str(tmp_path)]
    )
    assert both.exit_code == 2 and "--set" in both.output
    bad = runner.invoke(
        app, ["train", "--config", config_file, "--set", "nope=1", "--out", str(tmp_path)]
    )
    assert bad.exit_code == 2 and "unknown config field 'nope'" in bad.output
