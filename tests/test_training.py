"""Training runs: run directory contents, save/load, resume, evaluation of a perfect policy."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import threading
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
import torch

from assemblerl.env import AssemblyEnv
from assemblerl.errors import ArgumentError, NoUpdateWarning, UnknownFurnitureError
from assemblerl.evaluation import evaluate_policy, run_episode
from assemblerl.oracle import correct_sequences
from assemblerl.provenance import float_fingerprint
from assemblerl.training import (
    BEST_MODEL,
    CHECKPOINTS,
    FINAL_MODEL,
    EvaluationCallback,
    RunDirectoryError,
    TrainConfig,
    TrainConfigError,
    TrainingInterrupted,
    _vec_env,
    check_policy_fits,
    load_model,
    make_env_fn,
    read_metrics,
    resume,
    train,
    with_library,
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
    assert not list(run_dir.glob("**/.*"))  # nothing half-written left behind
    (record,) = json.loads((run_dir / "environment.json").read_text())
    assert record["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert record["packages"]["torch"] == metadata.version("torch")
    assert record["packages"]["stable-baselines3"] == metadata.version("stable-baselines3")
    assert record["torch_threads"] == TrainConfig().torch_threads and record["cpu"]
    threads = torch.get_num_threads()
    torch.set_num_threads(record["torch_threads"])  # made where the run had set them
    try:
        assert record["float_fingerprint"] == float_fingerprint()
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads /proc")
def test_parallel_envs_run_one_kdtree_thread_each(monkeypatch):
    """n_envs > 1: the env workers (spawned) get OMP_NUM_THREADS=1, as the grid's workers
    do, unless it is set; the parent's environment is left as it was."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    vec = _vec_env(TrainConfig(**TINY, n_envs=2))
    try:
        assert "OMP_NUM_THREADS" not in os.environ
        assert len(vec.reset()["action_mask"]) == 2
        for process in vec.processes:
            environ = Path(f"/proc/{process.pid}/environ").read_bytes().split(b"\0")
            assert b"OMP_NUM_THREADS=1" in environ
    finally:
        vec.close()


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
    # one environment record per start: the first training and the resume
    assert len(json.loads((copy / "environment.json").read_text())) == 2


def _policy(model):
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def _equal(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
@pytest.mark.parametrize("steps", [96, 80])
def test_the_final_model_is_the_policy_the_last_evaluation_saw(steps, tmp_path, monkeypatch):
    """The run stops at its last step, before PPO's update on that rollout (SB3's learn()
    ends with one that no evaluation sees: final_model.zip was a policy never
    evaluated), and takes exactly its steps when they are no multiple of the rollout's
    32 (it ran on to 96). TensorBoard gets the last evaluation."""
    seen = []
    evaluate = EvaluationCallback.evaluate

    def recording(self):
        seen.append((self.num_timesteps, _policy(self.model)))
        return evaluate(self)

    monkeypatch.setattr(EvaluationCallback, "evaluate", recording)
    run = train(TrainConfig(steps=steps, masked=True, **TINY), out=tmp_path, progress_bar=False)
    rows = [int(r["timesteps"]) for r in read_metrics(run)]
    assert rows == [32, 64, 96][: steps // 32] + ([steps] if steps % 32 else [])
    assert json.loads((run / "summary.json").read_text())["timesteps"] == steps
    assert seen[-1][0] == steps and _equal(_params(run / FINAL_MODEL), seen[-1][1])
    assert _tensorboard_steps(run)["eval/sr_con"] == rows


def _rig_rows(monkeypatch, overrides):
    """Evaluation rows with the fields ``overrides(step)`` gives put in."""
    from assemblerl import training

    row = training._row

    def rigged(results, steps, seconds, env):
        return {**row(results, steps, seconds, env), **overrides(steps)}

    monkeypatch.setattr(training, "_row", rigged)


def _rewards_by_step(monkeypatch, sign):
    """Evaluation rows whose reward is +-step: each row is the best so far (+1), or
    only the first (-1)."""
    _rig_rows(
        monkeypatch, lambda steps: {"sr_a": 0.0, "sr_con": 0.0, "episode_reward": sign * steps}
    )


@pytest.mark.slow
def test_a_final_model_that_is_the_best_is_the_same_file(tmp_path, monkeypatch):
    _rewards_by_step(monkeypatch, +1)
    run = train(TrainConfig(steps=96, masked=True, **TINY), out=tmp_path, progress_bar=False)
    assert os.path.samefile(run / BEST_MODEL, run / FINAL_MODEL)
    assert not list(run.glob(".*"))  # no temporary name left
    # extended (from its checkpoint at 64), the run saves new best and final models
    kept = run / "kept.zip"
    os.link(run / FINAL_MODEL, kept)
    config = TrainConfig.load(run / "config.json")
    config.steps = 128
    config.save(run / "config.json")
    resume(run, progress_bar=False)
    assert os.path.samefile(run / BEST_MODEL, run / FINAL_MODEL)
    assert not os.path.samefile(kept, run / FINAL_MODEL)
    assert not _equal(_params(run / FINAL_MODEL), _params(kept))


@pytest.mark.slow
def test_a_run_stopped_when_solved_logs_its_solving_evaluation(tmp_path, monkeypatch):
    """learn() writes TensorBoard logs at the end of a whole rollout: the evaluation that
    stops a run mid-rollout was left out. Its policy is the best and the final one."""
    _rig_rows(monkeypatch, lambda steps: {"sr_a": float(steps >= 64)})  # solved at 64
    config = TrainConfig(steps=160, masked=True, stop_when_solved=True, **TINY)
    run = train(config, out=tmp_path, progress_bar=False)
    assert [r["timesteps"] for r in read_metrics(run)] == [32, 64]
    steps = _tensorboard_steps(run)
    assert steps["eval/sr_a"] == [32, 64] and steps["time/fps"] == [32, 64]
    assert os.path.samefile(run / BEST_MODEL, run / FINAL_MODEL)


@pytest.mark.slow
@pytest.mark.parametrize("links", [True, False])
def test_a_final_model_that_is_not_the_best_or_cannot_be_linked_is_a_copy(
    links, tmp_path, monkeypatch
):
    """An earlier best (rewards falling), or a file system without hard links."""
    _rewards_by_step(monkeypatch, -1 if links else +1)
    if not links:

        def no_links(src, dst):
            raise PermissionError(errno.EPERM, "Operation not permitted", str(dst))

        monkeypatch.setattr(os, "link", no_links)
    run = train(TrainConfig(steps=64, masked=True, **TINY), out=tmp_path, progress_bar=False)
    best, final = _params(run / BEST_MODEL), _params(run / FINAL_MODEL)
    assert not os.path.samefile(run / BEST_MODEL, run / FINAL_MODEL)
    assert _equal(best, final) is not links  # the best is step 32's policy when rewards fall


@pytest.mark.slow
def test_a_run_killed_after_a_checkpoint_at_its_last_step_finishes_without_learning(
    run_dir, tmp_path
):
    """Its steps lowered to its checkpoint's (64), a killed run has nothing left to
    learn: it keeps the rows up to the checkpoint and saves the checkpoint's policy."""
    copy = _copy(run_dir, tmp_path)
    config = TrainConfig.load(copy / "config.json")
    config.steps = 64
    config.save(copy / "config.json")
    (copy / FINAL_MODEL).unlink()
    resume(copy, progress_bar=False)
    assert [r["timesteps"] for r in read_metrics(copy)] == [32, 64]
    assert _equal(_params(copy / FINAL_MODEL), _params(copy / CHECKPOINTS / "step_64.zip"))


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


def test_config_fields_are_checked_by_type_and_range():
    # numbers of the right kind are taken (numpy scalars and ints for floats included)
    config = TrainConfig(seed=np.int64(3), learning_rate=1, masked=np.bool_(True))
    assert (config.seed, config.learning_rate, config.masked) == (3, 1.0, True)
    assert type(config.seed) is int and type(config.learning_rate) is float
    bad = [
        ({"steps": 1.5}, "'steps' must be an integer"),
        ({"steps": True}, "'steps' must be an integer"),
        ({"seed": "abc"}, "'seed' must be an integer"),
        ({"furniture": 5}, "'furniture' must be str"),
        ({"learning_rate": "abc"}, "'learning_rate' must be a finite number"),
        ({"gamma": float("nan")}, "'gamma' must be a finite number"),
        ({"masked": 1}, "'masked' must be true or false"),
        ({"env_kwargs": 5}, "'env_kwargs' must be dict"),
        ({"n_points": "many"}, "'n_points' must be an integer"),
        ({"torch_threads": 0}, "torch_threads=0"),
        ({"n_steps": 0}, "n_steps=0"),
        ({"batch_size": 1}, r"batch_size \(1\)"),
        ({"gamma": 1.5}, "gamma=1.5"),
        ({"learning_rate": 0}, "learning_rate=0"),
        # both crashed mid-run, after the run directory was made
        ({"clip_range": 1e308}, r"clip_range=1e\+308 .*within float32"),
        ({"torch_threads": 100000}, "torch_threads=100000 .*torch_threads <= 1024"),
        ({"env_kwargs": {"bogus": 1}}, r"unknown AssemblyEnv arguments \['bogus'\]"),
    ]
    for fields, message in bad:
        with pytest.raises(TrainConfigError, match=message):
            TrainConfig(**fields)
    # --set values are checked the same way (text that is not JSON stays text)
    with pytest.raises(TrainConfigError, match="'learning_rate' must be a finite number"):
        TrainConfig().with_overrides(["learning_rate=abc"])
    with pytest.raises(TrainConfigError, match=r"'steps' must be an integer, got 1\.5"):
        TrainConfig().with_overrides(["steps=1.5"])
    assert TrainConfig().with_overrides(["n_points=null"]).n_points is None


def test_config_file_contents_are_checked_and_the_file_named(tmp_path):
    path = tmp_path / "config.json"
    for text, message in [
        ("5", "must be a JSON object"),
        ("null", "must be a JSON object"),
        ('{"steps": "abc"}', "'steps' must be an integer"),
        ('{"env_kwargs": {"bogus": 1}}', "bogus"),
        ('{"torch_threads": 0}', "torch_threads=0"),
    ]:
        path.write_text(text)
        with pytest.raises(RunDirectoryError, match=message) as info:
            TrainConfig.load(path)
        assert str(path) in str(info.value)
    path.write_bytes(b"\xc8\x00{")
    with pytest.raises(RunDirectoryError, match="cannot read the run's config") as info:
        TrainConfig.load(path)
    assert str(path) in str(info.value)


def test_bad_metrics_and_checkpoint_state_name_their_file(tmp_path):
    (tmp_path / "metrics.csv").write_text("timesteps,wall_time\nabc,1\n")
    with pytest.raises(RunDirectoryError, match=r"metrics\.csv"):
        read_metrics(tmp_path)
    TrainConfig(**TINY).save(tmp_path / "config.json")
    state = tmp_path / CHECKPOINTS / "state.json"
    state.parent.mkdir()
    for text in (
        '{"timesteps": 64, "wall_time": 1.0}',
        "[1, 2]",
        '{"model": "a.zip", "timesteps": "abc", "wall_time": 1.0}',
        '{"model": "a.zip", "timesteps": true, "wall_time": 1.0}',
        '{"model": "a.zip", "timesteps": 64, "wall_time": 1.0, "best": "x"}',
        '{"model": "a.zip", "timesteps": 64, "wall_time": 1.0, "best": [1, 2, 3, 4, 5, 6]}',
        '{"model": "a.zip", "timesteps": 64, "wall_time": 1.0, "best": []}',
        '{"model": "a.zip", "timesteps": 64, "wall_time": 1.0, "best": [0, 0.5, NaN]}',
        '{"model": "a.zip", "timesteps": 64, "wall_time": 1.0, "rollout": 3}',
        '{"model": "a.zip", "timesteps": 64, "wall_time": 1.0, "next_eval": -1}',
    ):
        state.write_text(text)
        with pytest.raises(RunDirectoryError, match="not a checkpoint state") as info:
            resume(tmp_path, progress_bar=False)
        assert str(state) in str(info.value)


@pytest.mark.parametrize(
    ("env_kwargs", "message"),
    [
        ({"furniture": "proc_chair_s0"}, r"set furniture \(the field 'furniture'\) as config"),
        ({"reward": "cd", "pose_seed": 3}, r"pose_seed \(the field 'seed'\), reward"),
        ({"preset": 1}, r"\['preset'\] take Python objects"),
        ({"scatter_config": {}}, r"\['scatter_config'\] take Python objects"),
        ({"colour": 1}, r"unknown AssemblyEnv arguments \['colour'\]"),
        # config.json could not hold them (the run directory was made, then left empty)
        ({"sites_per_part": np.int64(6)}, r"env_kwargs\['sites_per_part'\]: .* not a JSON"),
        ({"reward_kwargs": {"n_th": (3,)}}, r"env_kwargs\['reward_kwargs'\]: .* not a JSON"),
    ],
)
def test_env_kwargs_cannot_replace_config_fields(env_kwargs, message):
    """env_kwargs used to replace the config's own fields silently (a run named after
    proc_table_s0 trained proc_chair_s0)."""
    with pytest.raises(TrainConfigError, match=message):
        TrainConfig(**TINY, env_kwargs=env_kwargs)


def test_bad_env_values_write_nothing(tmp_path):
    for env_kwargs in (
        {"reward_kwargs": [1]},
        {"d_th": "far"},
        {"sites_per_part": 6.5},
        # reward settings are checked when the reward is built, not at the first step
        {"reward_kwargs": {"n_th": "x"}},
        {"reward_kwargs": {"correct": "x"}},
        {"reward_kwargs": {"invalid": 5}},
        {"reward_kwargs": {"n_th": -5}},
    ):
        with pytest.raises(ArgumentError):
            train(TrainConfig(**TINY, env_kwargs=env_kwargs), out=tmp_path, progress_bar=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_cache_hit_rate_is_the_training_envs_and_no_writer_is_left_open(tmp_path, monkeypatch):
    """metrics.csv's cache_hit_rate was the evaluation env's (whose deterministic
    episodes repeat their states), and SB3's TensorBoard writer thread stayed open after
    every run (one more per grid cell run in-process)."""
    made: list[AssemblyEnv] = []
    init = AssemblyEnv.__init__

    def recording_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        made.append(self)

    monkeypatch.setattr(AssemblyEnv, "__init__", recording_init)
    threads = set(threading.enumerate())
    config = TrainConfig(steps=64, masked=True, **{**TINY, "eval_episodes": 2})
    run = train(config, out=tmp_path, progress_bar=False)
    assert not [t for t in set(threading.enumerate()) - threads if t.is_alive()]
    evaluation, training = made  # train() builds the evaluation env first
    rate = training.cache_stats()["hit_rate"]  # the run ends at its last evaluation
    assert read_metrics(run)[-1]["cache_hit_rate"] == pytest.approx(rate, abs=1e-5)  # as written
    assert rate != evaluation.cache_stats()["hit_rate"]


@pytest.mark.slow
def test_the_library_variable_is_saved_as_the_runs_library(tmp_path, monkeypatch):
    """A config without a library saved None, so a resume (or a Ray worker) read
    whatever ASSEMBLERL_LIBRARY said there, silently another folder or none."""
    library = tmp_path / "lib"  # empty: the procedural name still comes from the generator
    library.mkdir()
    monkeypatch.setenv("ASSEMBLERL_LIBRARY", str(library))
    config = TrainConfig(steps=64, **TINY)
    assert with_library(config).library == str(library) and config.library is None
    run = train(config, out=tmp_path / "runs", progress_bar=False)
    assert TrainConfig.load(run / "config.json").library == str(library)
    monkeypatch.delenv("ASSEMBLERL_LIBRARY")
    assert with_library(config) is config
    with pytest.raises(RunDirectoryError, match=r"differs in \['library'\]"):
        train(config, out=tmp_path / "runs", progress_bar=False)
    monkeypatch.setenv("ASSEMBLERL_LIBRARY", str(library))
    before = (run / FINAL_MODEL).stat().st_mtime_ns
    assert train(config, out=tmp_path / "runs", progress_bar=False) == run  # finished
    assert (run / FINAL_MODEL).stat().st_mtime_ns == before


def test_a_run_within_one_rollout_warns_that_it_makes_no_update(tmp_path):
    message = r"steps=32 fit in one rollout .* = 32\): .* so this run makes no update"
    with pytest.warns(NoUpdateWarning, match=message):
        run = train(TrainConfig(steps=32, **TINY), out=tmp_path, progress_bar=False)
    assert [r["timesteps"] for r in read_metrics(run)] == [32]


def test_a_metrics_file_without_its_header_is_refused(tmp_path):
    """A header of other columns and no rows used to read as an empty file, so a resume
    silently dropped the run's evaluations."""
    (tmp_path / "metrics.csv").write_text("garbage\n")
    with pytest.raises(RunDirectoryError, match=r"metrics\.csv: .*no column"):
        read_metrics(tmp_path)


def test_a_failing_train_writes_nothing(tmp_path):
    with pytest.raises(UnknownFurnitureError):
        train(TrainConfig(**{**TINY, "furniture": "nosuch"}), out=tmp_path, progress_bar=False)
    with pytest.raises(ValueError, match="bogus"):
        train(TrainConfig(**{**TINY, "registration": "bogus"}), out=tmp_path, progress_bar=False)
    assert list(tmp_path.iterdir()) == []
    # a folder that is not a run directory is not trained into
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(RunDirectoryError, match="not a run directory"):
        train(TrainConfig(**TINY), run_dir=tmp_path / "mine", progress_bar=False)
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def _copy(run_dir, tmp_path):
    import shutil

    copy = tmp_path / "runs" / run_dir.name
    shutil.copytree(run_dir, copy)
    return copy


def _contents(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_a_finished_run_is_left_as_it_is(run_dir, tmp_path):
    copy = _copy(run_dir, tmp_path)
    before = _contents(copy)
    config = TrainConfig.load(copy / "config.json")
    # another config with the same run name (registration is not in the name): refused,
    # the finished run untouched
    other = TrainConfig(**{**json.loads((copy / "config.json").read_text()), "n_points": 2500})
    with pytest.raises(RunDirectoryError, match=r"another config \(differs in \['n_points'\]\)"):
        train(other, out=copy.parent, progress_bar=False)
    # the same config again, and a resume, have nothing to do
    assert train(config, out=copy.parent, progress_bar=False) == copy
    assert resume(copy, progress_bar=False) == copy
    assert _contents(copy) == before


@pytest.mark.slow
@pytest.mark.parametrize("metrics", ["kept", "empty"])
def test_resume_after_a_kill_at_the_last_checkpoint_finishes_the_run(run_dir, tmp_path, metrics):
    # the run ends at its checkpoint (step 64) but was killed before the final model
    copy = _copy(run_dir, tmp_path)
    config = TrainConfig.load(copy / "config.json")
    config.steps = 64
    config.save(copy / "config.json")
    (copy / FINAL_MODEL).unlink()
    lines = (copy / "metrics.csv").read_text().splitlines(keepends=True)
    kept = lines[:3] if metrics == "kept" else []  # the header and the rows at 32 and 64
    (copy / "metrics.csv").write_text("".join(kept))
    resume(copy, progress_bar=False)
    assert (copy / FINAL_MODEL).is_file()
    expected = [32, 64] if metrics == "kept" else [64]  # evaluated again when none is left
    assert [r["timesteps"] for r in read_metrics(copy)] == expected
    assert json.loads((copy / "summary.json").read_text())["timesteps"] == 64


@pytest.mark.slow
def test_a_model_of_another_env_is_named_before_any_episode(run_dir):
    policy = load_model(run_dir / FINAL_MODEL)
    other = AssemblyEnv("proc_table_s0", encoder="descriptor", n_points=2000)
    with pytest.raises(RunDirectoryError, match=r"final_model\.zip: the policy takes"):
        check_policy_fits(policy, other, run_dir / FINAL_MODEL)
    check_policy_fits(policy, make_env_fn(TrainConfig.load(run_dir / "config.json"))(), run_dir)


@pytest.mark.slow
def test_resuming_a_finished_run_checks_its_summary_before_printing_it(run_dir, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from assemblerl.cli import app

    copy = tmp_path / run_dir.name
    shutil.copytree(run_dir, copy)
    summary = json.loads((copy / "summary.json").read_text())

    def resume(**changes):
        (copy / "summary.json").write_text(json.dumps({**summary, **changes}))
        return CliRunner().invoke(app, ["train", "--resume", str(copy)])

    done = resume(last_evaluation={**summary["last_evaluation"], "sr_a": 2 / 3})
    assert done.exit_code == 0, done.output
    assert "SR_a 0.67" in done.output  # a mean over episodes, not rounded to 1
    for changes, message in (
        ({"wall_time": "12"}, "'wall_time' must be a finite number >= 0, got '12'"),
        ({"last_evaluation": [1, 2]}, "'last_evaluation' must be a JSON object or null"),
    ):
        result = resume(**changes)
        assert result.exit_code == 2 and message in result.output, result.output


def test_resume_refuses_other_options_out_included(tmp_path):
    from typer.testing import CliRunner

    from assemblerl.cli import app

    result = CliRunner().invoke(app, ["train", "--resume", str(tmp_path), "--out", "elsewhere"])
    assert result.exit_code == 2 and "give no other options" in result.output
    assert not (tmp_path / "elsewhere").exists() and list(tmp_path.iterdir()) == []


def _params(path):
    return load_model(path).policy.state_dict()


def _same_run(a, b):
    """Same evaluations (wall time and cache hit rate aside) and the same final policy,
    bitwise."""
    keys = [k for k in read_metrics(a)[0] if k not in ("wall_time", "cache_hit_rate")]
    rows = [[[r[k] for k in keys] for r in read_metrics(d)] for d in (a, b)]
    return rows[0] == rows[1] and _equal(_params(a / FINAL_MODEL), _params(b / FINAL_MODEL))


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    """One env, checkpoint at 128 of 192 steps, mid-episode (two rollouts after it: the
    run stops before PPO's update on its last one, so the first makes the difference)."""
    config = TrainConfig(steps=192, masked=True, **TINY)
    return train(config, out=tmp_path_factory.mktemp("serial"), progress_bar=False)


@pytest.fixture(scope="module")
def parallel_run(tmp_path_factory):
    """Two env workers, initial poses drawn anew every episode (so the envs' own
    generators matter), checkpoint at 128 of 192 steps."""
    config = TrainConfig(
        steps=192, masked=True, **{**TINY, "n_steps": 16}, n_envs=2, scatter="episode"
    )
    return train(config, out=tmp_path_factory.mktemp("parallel"), progress_bar=False)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["serial_run", "parallel_run"])
def test_a_resumed_run_is_the_run_uninterrupted(which, request, tmp_path):
    """Killed after its last checkpoint and resumed, a run gives the evaluations and the
    final policy of the uninterrupted run, bitwise: the checkpoint, taken between two
    rollouts, keeps the random generators and every env's episode so far (it used to
    keep neither; the final policies then differ)."""
    run = request.getfixturevalue(which)
    copy = _copy(run, tmp_path)
    state = json.loads((copy / CHECKPOINTS / "state.json").read_text())
    rollout = json.loads((copy / CHECKPOINTS / state["rollout"]).read_text())
    # the checkpoint finds an episode under way (replayed on resume)
    assert any(record["actions"] for record in rollout["envs"])
    assert state["timesteps"] < TrainConfig.load(copy / "config.json").steps
    (copy / FINAL_MODEL).unlink()  # killed after the checkpoint
    events_before = list((copy / "tb").glob("*/events.out.tfevents.*"))
    resume(copy, progress_bar=False)
    assert _same_run(run, copy)
    # one events file more, the resumed writer's (no header-only file of SB3's writer)
    assert len(list((copy / "tb").glob("*/events.out.tfevents.*"))) == len(events_before) + 1
    # TensorBoard shows each step once: what the killed run logged after its checkpoint
    # is purged; train/* of the update before the checkpoint, written at the next step,
    # is not logged again
    steps, uninterrupted = _tensorboard_steps(copy), _tensorboard_steps(run)
    next_step = min(s for s in uninterrupted["time/fps"] if s > state["timesteps"])
    assert steps == {
        tag: [s for s in got if s != next_step or not tag.startswith("train/")]
        for tag, got in uninterrupted.items()
    }
    assert steps["time/fps"][-1] == TrainConfig.load(copy / "config.json").steps


def _tensorboard_steps(run_dir):
    """Steps of every scalar tag as TensorBoard shows them (restarts purged)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (folder,) = (run_dir / "tb").iterdir()
    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [e.step for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


@pytest.mark.slow
def test_without_its_rollout_state_a_resume_differs(serial_run, tmp_path, monkeypatch):
    """The test above can fail: resuming from the same checkpoint with the rollout state
    left out (as before it was kept) gives another final policy."""
    from assemblerl import rollout_state

    monkeypatch.setattr(rollout_state, "restore", lambda *args: None)
    copy = _copy(serial_run, tmp_path)
    (copy / FINAL_MODEL).unlink()
    resume(copy, progress_bar=False)
    assert not _same_run(serial_run, copy)


@pytest.mark.slow
def test_a_checkpoint_of_an_older_version_resumes_from_fresh_episodes(run_dir, tmp_path):
    copy = _copy(run_dir, tmp_path)
    state_file = copy / CHECKPOINTS / "state.json"
    state = json.loads(state_file.read_text())
    (copy / CHECKPOINTS / state.pop("rollout")).unlink()
    state.pop("next_eval")
    state_file.write_text(json.dumps(state))
    (copy / FINAL_MODEL).unlink()
    with pytest.warns(UserWarning, match="without a rollout state"):
        resume(copy, progress_bar=False)
    assert [r["timesteps"] for r in read_metrics(copy)] == [32, 64, 96]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ("missing", "rollout state is missing"),
        ("not json", "cannot read the checkpoint's rollout state"),
        ("keys", "not a rollout state: expected the keys"),
        ("envs", "envs, monitor_rewards and episode_starts of 1 envs"),
        ("poses", r"initial poses of shape \(2, 4, 4\)"),
        ("action", "out of range"),
        ("random", "not the random generators' states"),
        # these three were taken as they were (1.7 as action 1)
        ("float action", "actions must be whole numbers, got 1.7"),
        ("zero poses", "initial pose 0 is not a rigid transform"),
        ("nan reward", "monitor_rewards hold NaN or inf"),
    ],
)
def test_a_bad_rollout_state_is_named_and_nothing_is_written(serial_run, tmp_path, edit, message):
    copy = _copy(serial_run, tmp_path)
    state = json.loads((copy / CHECKPOINTS / "state.json").read_text())
    path = copy / CHECKPOINTS / state["rollout"]
    data = json.loads(path.read_text())
    if edit == "missing":
        path.unlink()
    elif edit == "not json":
        path.write_text("{")
    else:
        if edit == "keys":
            del data["eval_env"]
        elif edit == "envs":
            data["envs"] *= 2
        elif edit == "poses":
            data["envs"][0]["initial_poses"] = data["envs"][0]["initial_poses"][:2]
        elif edit == "action":
            data["envs"][0]["actions"] = [10**6]
        elif edit == "random":
            data["random"]["numpy"][1] = [1, 2]
        elif edit == "float action":
            data["envs"][0]["actions"] = [1.7]
        elif edit == "zero poses":
            data["envs"][0]["initial_poses"] = np.zeros_like(
                data["envs"][0]["initial_poses"]
            ).tolist()
        elif edit == "nan reward":
            data["monitor_rewards"] = [[float("nan")]]
        path.write_text(json.dumps(data))
    (copy / FINAL_MODEL).unlink()
    before = _contents(copy)
    with pytest.raises(RunDirectoryError, match=message) as info:
        resume(copy, progress_bar=False)
    assert str(path) in str(info.value)
    assert _contents(copy) == before


@pytest.mark.usefixtures("python_sigint")
def test_ctrl_c_stops_between_steps_and_the_run_resumes(tmp_path, monkeypatch):
    """The first SIGINT stops training after the step it came in (no traceback from
    wherever Python was), leaves what a kill leaves and puts the handler back."""
    evaluate = EvaluationCallback.evaluate

    def evaluate_then_ctrl_c(self):
        keep_going = evaluate(self)
        if self.num_timesteps == 96:  # after the checkpoint at step 64
            signal.raise_signal(signal.SIGINT)
        return keep_going

    monkeypatch.setattr(EvaluationCallback, "evaluate", evaluate_then_ctrl_c)
    config = TrainConfig(steps=160, masked=True, **TINY)
    with pytest.raises(TrainingInterrupted, match="continues from step 64") as info:
        train(config, out=tmp_path, progress_bar=False)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    run = info.value.run_dir
    assert (info.value.timesteps, info.value.checkpoint) == (97, 64)
    assert not (run / FINAL_MODEL).exists()
    monkeypatch.undo()
    resume(run, progress_bar=False)
    assert (run / FINAL_MODEL).is_file()
    assert [row["timesteps"] for row in read_metrics(run)] == [32, 64, 96, 128, 160]


@pytest.mark.usefixtures("ignored_sigint")
def test_ctrl_c_ignored_by_the_invoker_stays_ignored(tmp_path, monkeypatch):
    """A process started with Ctrl-C ignored (``nohup assemblerl train ... &`` from a
    script) trains on through a SIGINT, as Python does, and leaves it ignored."""
    evaluate = EvaluationCallback.evaluate

    def evaluate_then_ctrl_c(self):
        keep_going = evaluate(self)
        if self.num_timesteps == 32:
            signal.raise_signal(signal.SIGINT)
        return keep_going

    monkeypatch.setattr(EvaluationCallback, "evaluate", evaluate_then_ctrl_c)
    run = train(TrainConfig(steps=64, masked=True, **TINY), out=tmp_path, progress_bar=False)
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    assert (run / FINAL_MODEL).is_file()
    assert [row["timesteps"] for row in read_metrics(run)] == [32, 64]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"model": "../../elsewhere.zip"}, "'model' must name a file in checkpoints/"),
        ({"rollout": "/tmp/r.json"}, "'rollout' must name a file in checkpoints/"),
        ({"wall_time": float("nan")}, "'wall_time' must be a number of seconds >= 0"),
        ({"wall_time": -1e9}, "'wall_time' must be a number of seconds >= 0"),
        ({"timesteps": 32}, "'timesteps' is 32, but its model step_64.zip was saved at step 64"),
        ("tb", "TensorBoard's folder is a file"),
        ("metrics", "missing, so the rows up to the checkpoint at step 64 would be lost"),
    ],
)
def test_an_edited_or_damaged_checkpoint_is_refused_leaving_the_run(
    run_dir, tmp_path, edit, message
):
    # each was resumed before, e.g. 'timesteps' 32 trained on past the configured steps
    copy = _copy(run_dir, tmp_path)
    (copy / FINAL_MODEL).unlink()
    state_file = copy / CHECKPOINTS / "state.json"
    if edit == "tb":
        shutil.rmtree(copy / "tb")
        (copy / "tb").write_text("x")
    elif edit == "metrics":
        (copy / "metrics.csv").unlink()
    else:
        state_file.write_text(json.dumps({**json.loads(state_file.read_text()), **edit}))
    before = _contents(copy)
    with pytest.raises(RunDirectoryError, match=re.escape(message)):
        resume(copy, progress_bar=False)
    assert _contents(copy) == before
