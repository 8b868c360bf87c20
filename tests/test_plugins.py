"""Rewards and part encoders of one's own, named ``MODULE:NAME``: resolved by importing
the module, in this process and in a grid's spawned workers; bad specs give typed errors
naming what failed. They are ``examples/my_rewards.py`` (the README's example) and
``examples/my_encoders.py``."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from assemblerl.audit import audit_furniture
from assemblerl.cli import app
from assemblerl.env import AssemblyEnv
from assemblerl.errors import ArgumentError
from assemblerl.experiments import Cell, make_grid, run_grid
from assemblerl.features.encoders import encoder_factory
from assemblerl.oracle import correct_sequences, split_actions
from assemblerl.report import write_report
from assemblerl.reward import REWARDS, Reward, make_reward, register_reward, reward_class
from assemblerl.training import TrainConfig, read_metrics

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SPEC = "my_rewards:part-median"


@pytest.fixture
def plugins(tmp_path, importable):
    """``examples/`` and ``tmp_path`` importable here and in child processes; the
    registries and the imported modules as they were afterwards."""
    importable(
        EXAMPLES,
        tmp_path,
        modules=("my_rewards", "my_encoders", "broken_rewards", "alias_encoders"),
    )
    return tmp_path


def test_a_module_spec_imports_the_module_and_finds_its_reward(plugins):
    assert "part-median" not in REWARDS
    cls = reward_class(SPEC)
    assert cls.name == "part-median" and cls.__module__ == "my_rewards"
    assert reward_class("part-median") is cls  # registered now, also by its plain name
    reward = make_reward(SPEC, tolerance=0.02)
    assert reward.config.tolerance == 0.02
    with pytest.raises(ArgumentError, match=r"no settings \['n_th'\]"):
        make_reward(SPEC, n_th=3)


@pytest.mark.parametrize("spec", ["my_rewards:", ":part-median", "a:b:part-median"])
def test_malformed_specs(plugins, spec):
    with pytest.raises(ArgumentError, match="NAME or MODULE:NAME"):
        reward_class(spec)


def test_a_missing_module_is_named_with_the_way_to_fix_it(plugins):
    with pytest.raises(ArgumentError, match=r"cannot import module 'no_such_rewards'.*PYTHONPATH"):
        reward_class("no_such_rewards:mine")
    with pytest.raises(ArgumentError, match=r"cannot import module 'my_rewards\.sub'"):
        reward_class("my_rewards.sub:mine")  # the package exists, the submodule does not


def test_a_module_without_that_reward_lists_the_valid_names(plugins):
    with pytest.raises(ArgumentError, match="module 'my_rewards' registered no reward 'nope'") as e:
        reward_class("my_rewards:nope")
    assert "'part-median'" in str(e.value) and "'assemblerl'" in str(e.value)


def test_a_module_spec_is_not_a_name_another_module_registered(plugins):
    """MODULE:NAME is what MODULE registered: a built-in name behind another module (or
    a plugin that registers a misspelt name) must not quietly give the built-in."""
    reward_class(SPEC)  # my_rewards imported and registered
    for spec in ("json:cd", "my_rewards:cd"):
        with pytest.raises(ArgumentError, match=r"module '\w+' registered no reward 'cd'"):
            reward_class(spec)
    with pytest.raises(ArgumentError, match="module 'json' registered no part encoder"):
        encoder_factory("json:pointnet2")
    assert reward_class("assemblerl.reward.paper:cd") is reward_class("cd")  # where it is


def test_a_module_registering_a_value_defined_elsewhere_is_its_own(plugins):
    # a factory made with functools.partial is neither defined in the module nor one
    # of its attributes: the names its import added are the module's
    (plugins / "alias_encoders.py").write_text(
        "import functools\n"
        "from assemblerl.features.encoders import ENCODERS, DescriptorEncoder\n"
        'ENCODERS["alias"] = functools.partial(DescriptorEncoder)\n'
    )
    factory = encoder_factory("alias_encoders:alias")
    assert factory is encoder_factory("alias_encoders:alias")  # imported once, still its own
    with pytest.raises(ArgumentError, match="registered no part encoder 'descriptor'"):
        encoder_factory("alias_encoders:descriptor")  # imported there, not registered


def test_a_missing_dependency_of_the_module_is_not_hidden(plugins):
    (plugins / "broken_rewards.py").write_text("import no_such_dependency_xyz\n")
    with pytest.raises(ModuleNotFoundError) as e:
        reward_class("broken_rewards:mine")
    assert not isinstance(e.value, ArgumentError) and e.value.name == "no_such_dependency_xyz"


def test_reimporting_a_module_replaces_its_rewards_but_a_name_stays_taken(plugins):
    first = reward_class(SPEC)
    importlib.reload(sys.modules["my_rewards"])
    assert reward_class(SPEC) is not first and reward_class(SPEC).__qualname__ == first.__qualname__

    class Another(Reward):
        name = "part-median"

    with pytest.raises(ValueError, match="taken"):
        register_reward(Another)


def test_the_example_rewards_correct_sequences_and_rejects_far_wrong_steps(plugins):
    env = AssemblyEnv("proc_table_s0", reward=SPEC, n_points=2000)
    env.reset(seed=0)
    sequence = next(correct_sequences(env.ground_truth, env.state, np.random.default_rng(0)))
    for depth, action in enumerate(sequence, 1):
        _, reward, terminated, _, info = env.step(action)
        assert reward == 5.0 and info["reward_terms"] == {"reward_part_median": 5.0}
        assert terminated == (depth == len(sequence))  # the assembly is complete
    assert info["sr_con"] == 1.0
    # a leg joined by a distractor site of the top lies off the target surface
    env.reset(seed=0)
    _, wrong = split_actions(env.ground_truth, env.state)
    rewards = [env.step(a)[1] for a in wrong[:1]]
    assert rewards == [-5.0]
    env.reset(seed=0)
    assert env.step(sequence[0])[1] == 5.0
    assert env.step(sequence[0])[1] == -1.0  # invalid: the base class's rule


def test_train_from_the_cli_names_the_run_by_the_reward_and_records_the_spec(plugins):
    out = plugins / "runs"
    args = ["train", "proc_stool_s1", "--reward", SPEC, "--steps", "32", "--eval-every", "32"]
    args += ["--encoder", "descriptor", "--n-points", "1000", "--out", str(out)]
    args += ["--set", "n_steps=32", "--set", "batch_size=32", "--set", "n_epochs=1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    (run_dir,) = out.iterdir()
    assert run_dir.name == "proc_stool_s1__part-median__ppo__s0"  # no colon in a path
    assert json.loads((run_dir / "config.json").read_text())["reward"] == SPEC
    result = CliRunner().invoke(app, ["evaluate", str(run_dir), "--episodes", "1"])
    assert result.exit_code == 0, result.output


def test_cli_errors_name_the_spec(plugins):
    result = CliRunner().invoke(app, ["train", "--reward", "no_such_rewards:mine", "--steps", "8"])
    assert result.exit_code == 2 and "no_such_rewards" in result.output


def test_benchmark_takes_rewards_in_place_of_the_tables(plugins, monkeypatch):
    import assemblerl.experiments

    seen = []
    monkeypatch.setattr(
        assemblerl.experiments, "run_grid", lambda cells, *a, **k: seen.extend(cells) or []
    )
    args = [
        "benchmark",
        "--furniture",
        "proc_stool_s1",
        "--seeds",
        "1",
        "--out",
        str(plugins / "g"),
    ]
    result = CliRunner().invoke(app, [*args, "--reward", "assemblerl", "--reward", SPEC])
    assert result.exit_code == 0, result.output
    assert seen == [Cell("proc_stool_s1", "assemblerl", 0), Cell("proc_stool_s1", SPEC, 0)]


@pytest.mark.slow
def test_a_grid_runs_the_reward_in_spawned_workers(plugins):
    base = TrainConfig(
        furniture="proc_stool_s1",
        encoder="descriptor",
        n_points=1000,
        steps=32,
        n_steps=32,
        batch_size=32,
        n_epochs=1,
        eval_every=32,
        checkpoint_every=32,
    )
    cells = make_grid([], seeds=2, furniture=["proc_stool_s1"], rewards=[SPEC])
    assert cells == [Cell("proc_stool_s1", SPEC, 0), Cell("proc_stool_s1", SPEC, 1)]
    results = run_grid(cells, plugins / "grid", base, workers=2)  # spawned: they import it
    for r in results:
        assert Path(r.run_dir).name.startswith("proc_stool_s1__part-median__")
        assert [row["timesteps"] for row in read_metrics(Path(r.run_dir))] == [32]
    assert f"| {SPEC} |" in write_report(plugins / "grid").read_text()  # "All rewards"


ENCODER = "my_encoders:extents"


def test_an_encoder_of_ones_own_gives_the_part_nodes_their_features(plugins):
    assert encoder_factory(ENCODER).__name__ == "ExtentsEncoder"
    env = AssemblyEnv("proc_table_s0", encoder=ENCODER, obs_layout="matrix", n_points=2000)
    obs, _ = env.reset(seed=0)
    top, leg = obs["node_features"][0], obs["node_features"][1]
    # principal extents of the 0.98 x 0.51 x 0.02 m top; a leg is 0.43 m long
    np.testing.assert_allclose(top[:3], [0.98, 0.51, 0.02], atol=0.01)
    assert abs(leg[0] - 0.43) < 0.01 and leg[1] < 0.1
    assert np.isclose(leg[3:19].sum(), 1.0) and not leg[19:].any()
    with pytest.raises(ArgumentError, match="module 'my_encoders' registered no part encoder"):
        AssemblyEnv("proc_table_s0", encoder="my_encoders:nope")
    with pytest.raises(ArgumentError, match="part encoder 'no_such_encoders:x': cannot import"):
        encoder_factory("no_such_encoders:x")


def test_train_takes_an_encoder_of_ones_own(plugins):
    out = plugins / "runs"
    args = ["train", "proc_stool_s1", "--encoder", ENCODER, "--steps", "32", "--eval-every", "32"]
    args += [
        "--n-points",
        "1000",
        "--out",
        str(out),
        "--set",
        "n_steps=32",
        "--set",
        "batch_size=32",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    (run_dir,) = out.iterdir()
    assert json.loads((run_dir / "config.json").read_text())["encoder"] == ENCODER


def test_features_of_an_encoder_without_a_repr_of_its_own_are_not_cached():
    """Its repr is its address, the same however its settings change (or for a new
    encoder at a freed address): a cache keyed by it would return stale features."""
    from assemblerl.features.parts import part_features
    from assemblerl.furniture.procedural import from_name

    class Constant:
        name = "constant"
        feature_dim = 256
        value = 1.0

        def encode(self, clouds):
            return np.full((len(clouds), 256), self.value, dtype=np.float32)

    table = from_name("proc_table_s0")
    encoder = Constant()
    assert part_features(table, encoder, n_points=64)[0, 0] == 1.0
    encoder.value = 2.0
    assert part_features(table, encoder, n_points=64)[0, 0] == 2.0


def test_audit_takes_a_reward_of_ones_own(plugins):
    args = ["audit", "proc_stool_s1", "--reward", SPEC, "--orders", "1", "--wrong", "2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert SPEC in result.output and "meet the goal" in result.output


def test_a_scorer_shared_by_rewards_keeps_the_clouds_one_of_them_reads(plugins):
    # the paper's reward reads the measures only, so its env's scorer keeps no clouds;
    # audited beside it, a reward of one's own (reads_clouds by default) still gets them
    assert not AssemblyEnv("proc_stool_s1", n_points=2000).scorer.config.keep_clouds
    steps = audit_furniture(
        "proc_stool_s1", ("assemblerl", SPEC), n_orders=1, n_wrong=2, n_points=2000
    )
    assert {s.reward_name for s in steps} == {"assemblerl", SPEC}
    assert all(s.score is None or s.score.points is not None for s in steps)
