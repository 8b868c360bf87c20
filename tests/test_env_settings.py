"""The env's settings: preset overrides, argument types, the library variable, the part
features' cache, official mode's registration following, and rgb_array rendering."""

from __future__ import annotations

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import assemblerl.env  # noqa: F401  (registers the ids)
from assemblerl.assembly.actions import decode
from assemblerl.env import AssemblyEnv
from assemblerl.env.assembly_env import LIBRARY_ENV
from assemblerl.errors import ArgumentError, VacuousThresholdWarning
from assemblerl.features import parts as part_cache
from assemblerl.features.encoders import make_encoder
from assemblerl.furniture.export import export_mjcf
from assemblerl.furniture.library import load_furniture
from assemblerl.furniture.model import Furniture, Part
from assemblerl.oracle import correct_sequences
from assemblerl.presets import Preset, preset_for, sampling_noise
from assemblerl.reward.scoring import CloudScorer

FAST = dict(furniture="proc_table_s0", encoder="descriptor", n_points=2000)


def _correct_sequence(env: AssemblyEnv) -> list[int]:
    return next(correct_sequences(env.ground_truth, env.state, np.random.default_rng(0)))


def test_a_file_of_ones_own_named_like_a_paper_furniture_gets_a_derived_preset(tmp_path):
    # lack.xml in one's library is that file, not the paper's Lack (resolve_name), and
    # so is its preset: the paper's seed part 4_part4 is no part of it
    own = load_furniture("proc_table_s0")
    export_mjcf(Furniture("lack", own.parts, own.seed), tmp_path)
    mine = load_furniture("lack", tmp_path)
    assert mine.name == "lack"
    assert preset_for(mine) == preset_for(own)  # derived from the same parts
    assert preset_for("lack").seed_part == "4_part4"  # the name alone is the paper's
    env = AssemblyEnv(furniture="lack", library=str(tmp_path), n_points=500)
    assert env.furniture.seed_part.name == own.seed_part.name
    assert env.preset.seed_part is None


def test_derived_n_th_follows_d_th():
    table = load_furniture("proc_table_s0")
    default = preset_for(table, n_points=5000)
    with pytest.warns(VacuousThresholdWarning, match=r"n_th \(7632\)"):  # >= 5000 points
        tight = preset_for(table, n_points=5000, d_th=0.005)
    assert default.n_th == max(10, 2 * sampling_noise(table, 5000, 0.015))
    assert tight.d_th == 0.005 and tight.n_th == max(10, 2 * sampling_noise(table, 5000, 0.005))
    # at 5 mm a perfect table already has far more far points than at 1.5 cm
    assert tight.n_th > 2 * default.n_th
    # the env's perfect assembly passes Alg. 1's count at the tighter distance too (as
    # would any: the count cannot exceed that n_th)
    with pytest.warns(VacuousThresholdWarning):
        env = AssemblyEnv(**{**FAST, "n_points": 5000}, d_th=0.005)
    env.reset(seed=0)
    rewards = [env.step(a)[1] for a in _correct_sequence(env)]
    assert rewards == [5.0] * 4


def test_a_derived_n_th_that_can_reject_nothing_is_warned_about():
    table = load_furniture("proc_table_s0")
    with pytest.warns(VacuousThresholdWarning, match=r"proc_table_s0: at 1000 points .* \(1168\)"):
        assert preset_for(table, n_points=1000).n_th == 1168  # >= 1000: never rejects
    with warnings.catch_warnings():
        warnings.simplefilter("error", VacuousThresholdWarning)
        assert preset_for(table, n_points=2000).n_th < 2000


def test_overrides_apply_to_a_given_preset():
    preset = Preset(seed_part=None, n_th=10, n_points=5000)
    env = AssemblyEnv(**{**FAST, "n_points": None}, preset=preset, n_th=99, d_th=0.05, max_steps=3)
    assert env.preset == Preset(seed_part=None, n_th=99, n_points=5000, d_th=0.05, max_steps=3)
    env = AssemblyEnv(**FAST, preset=preset)
    assert env.preset.n_points == 2000 and env.preset.n_th == 10


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"sites_per_part": 6.5}, "sites_per_part must be an integer, got 6.5"),
        ({"sites_per_part": "6"}, "sites_per_part must be an integer, got '6'"),
        ({"sites_per_part": True}, "sites_per_part must be an integer, got True"),
        ({"sites_per_part": 0}, "sites_per_part must be >= 1, got 0"),
        ({"sample_seed": -1}, "sample_seed must be >= 0, got -1"),
        ({"pose_seed": -3}, "pose_seed must be >= 0, got -3"),
        ({"pose_seed": 1.5}, "pose_seed must be an integer"),
        ({"cache_size": -1}, "cache_size must be >= 0"),
        ({"n_th": 2.5}, "n_th must be an integer, got 2.5"),
        ({"max_steps": 2.5}, "max_steps must be an integer, got 2.5"),
        ({"n_points": 3000.0}, "n_points must be an integer"),
        ({"d_th": "1cm"}, "d_th must be a number of metres"),
        ({"d_th": 0.0}, "needs n_points >= 10 and d_th > 0"),
        ({"d_th": -1.0}, "needs n_points >= 10 and d_th > 0"),
        ({"d_th": float("nan")}, "d_th must be a finite number of metres, got nan"),
        ({"d_th": float("inf")}, "d_th must be a finite number of metres, got inf"),
        ({"n_points": 0}, "needs n_points >= 10 and d_th > 0, got n_points=0"),
        ({"n_points": -5}, "needs n_points >= 10 and d_th > 0, got n_points=-5"),
        ({"sites_per_part": 10**6}, "sites_per_part=1000000: at most 128"),  # at once
        ({"sites_per_part": 60}, "5 parts x 60 sites do not fit the 256-d"),
        ({"reward": None}, "reward must be a name (str), got None"),
        ({"reward_kwargs": {"n_th": "x"}}, "setting 'n_th' must be a whole number, got 'x'"),
        ({"encoder": None}, "encoder must be a name (str) or a PartEncoder, got None"),
        ({"encoder": 5}, "encoder must be a name (str) or a PartEncoder, got 5"),
        ({"encoder_weights": "w.pt"}, "encoder 'descriptor' takes no weights"),
        ({"library": 123}, "library must be a folder path, got 123"),
        ({"seed_part": True}, "seed_part must be a part name or index, got True"),
        ({"seed_part": 1.0}, "seed_part must be a part name or index, got 1.0"),
        ({"seed_part": [0]}, "seed_part must be a part name or index, got [0]"),
        (
            {"render_mode": "human"},
            "render_mode 'human' is not supported; valid: None, 'rgb_array'",
        ),
    ],
)
def test_bad_settings_are_argument_errors_naming_them(kwargs, message):
    with pytest.raises(ArgumentError, match=re.escape(message)):
        AssemblyEnv(**{**FAST, **kwargs})


def test_numpy_integers_are_accepted():
    env = AssemblyEnv(**FAST, sites_per_part=np.int64(6), pose_seed=np.int32(3))
    assert env.furniture.sites_per_part == 6 and env.pose_seed == 3
    first, _ = env.reset(seed=np.int64(4))  # Gymnasium alone refuses numpy integers
    again, _ = env.reset(seed=4)
    assert all(np.array_equal(first[k], again[k]) for k in first)


def test_scatter_settings_are_finite_and_not_negative():
    from assemblerl.env.assembly_env import ScatterConfig

    for field in ("seed_rotation_deg", "seed_offset", "spread"):
        for value in (float("nan"), float("inf"), -1.0, "far", True):
            with pytest.raises(ArgumentError, match=f"ScatterConfig.{field} must be a finite"):
                ScatterConfig(**{field: value})
    assert ScatterConfig(spread=0, seed_offset=np.float32(0.1)).spread == 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seed": -1}, "reset seed must be a whole number >= 0 or None, got -1"),
        ({"seed": 1.5}, "reset seed must be a whole number >= 0 or None, got 1.5"),
        ({"seed": True}, "reset seed must be a whole number >= 0 or None, got True"),
        ({"options": 5}, "reset options must be a dict or None, got 5"),
    ],
)
def test_bad_reset_arguments_are_argument_errors(kwargs, message):
    with pytest.raises(ArgumentError, match=re.escape(message)):
        AssemblyEnv(**FAST).reset(**kwargs)


def test_library_variable_does_not_hide_procedural_names(tmp_path, monkeypatch):
    """ASSEMBLERL_LIBRARY pointing at a folder without the procedural XMLs (here: one
    other furniture) still lets the embedded default load; a copy in the folder wins."""
    export_mjcf(load_furniture("proc_chair_s0"), tmp_path)
    monkeypatch.setenv(LIBRARY_ENV, str(tmp_path))
    env = gym.make("assemblerl/ProcTable-v0", encoder="descriptor", n_points=2000).unwrapped
    assert env.furniture.name == "proc_table_s0" and env.furniture.source is None
    assert AssemblyEnv(**FAST).furniture.source is None
    chair = AssemblyEnv(**{**FAST, "furniture": "proc_chair_s0"}).furniture
    assert chair.source is not None and str(tmp_path) in str(chair.source)


def _scaled(furniture: Furniture, factor: float) -> Furniture:
    parts = []
    for p in furniture.parts:
        mesh = p.mesh.copy()
        mesh.apply_scale(factor)
        parts.append(Part(p.name, mesh, p.target_pose, p.sites))
    return Furniture(furniture.name, tuple(parts), furniture.seed, furniture.source)


def test_feature_cache_keys_on_the_meshes():
    """A furniture built in code under a name already used (same part names, other
    meshes) gets features of its own, not the cached ones of the first."""
    table = load_furniture("proc_table_s0")
    big = _scaled(table, 2.0)
    encoder = make_encoder("descriptor")
    first = part_cache.part_features(table, encoder)
    scaled = part_cache.part_features(big, encoder)
    fresh = np.asarray(encoder.encode(part_cache.part_clouds(big)), np.float32)
    assert not np.array_equal(first, scaled)
    np.testing.assert_array_equal(scaled, fresh)
    # the same content loaded again is a cache hit (the same read-only array)
    assert part_cache.part_features(load_furniture("proc_table_s0"), encoder) is first


def test_feature_cache_keys_on_every_encoder_setting(tmp_path):
    """Encoders that differ only in the ReLU, the resampling seed or the content of
    their weights file get features of their own, not the first one's from the cache."""
    from assemblerl.features.encoders import PointNet2Encoder
    from assemblerl.features.pointnet2 import PointNet2

    table = load_furniture("proc_table_s0")
    plain = part_cache.part_features(table, PointNet2Encoder(n_points=64), n_points=128)
    relu = part_cache.part_features(table, PointNet2Encoder(n_points=64, relu=True), n_points=128)
    assert relu is not plain and relu.min() >= 0.0 and plain.min() < 0.0
    path = tmp_path / "w.pt"
    torch.save(PointNet2().state_dict(), path)
    first = part_cache.part_features(table, PointNet2Encoder(path, n_points=64, seed=0))
    other_seed = part_cache.part_features(table, PointNet2Encoder(path, n_points=64, seed=1))
    assert not np.array_equal(first, other_seed)
    torch.manual_seed(1)
    torch.save(PointNet2().state_dict(), path)  # the same path, other weights
    again = part_cache.part_features(table, PointNet2Encoder(path, n_points=64, seed=0))
    assert not np.array_equal(first, again)


def test_official_mode_follows_the_rewards_own_n_th():
    """reward_kwargs n_th=0 rejects the first correct leg (its sampling noise alone is
    more far points): the assembly must then stay where it was, as after any -5."""
    env = AssemblyEnv(**FAST, registration="official", reward_kwargs={"n_th": 0})
    env.reset(seed=0)
    seed = env.furniture.seed
    before = env.state.poses[seed].copy()
    action = _correct_sequence(env)[0]
    _, reward, _, _, info = env.step(action)
    assert info["incorrectness"] > 0 and reward == -5.0
    np.testing.assert_array_equal(env.state.poses[seed], before)
    # with the preset's n_th the same step is +5 and the assembly follows the ICP
    env = AssemblyEnv(**FAST, registration="official")
    env.reset(seed=0)
    _, reward, _, _, _ = env.step(action)
    assert reward == 5.0 and not np.allclose(env.state.poses[seed], before)


def test_official_mode_follows_only_steps_passing_both_tests():
    """A step whose incorrectness is within n_th but whose incompleteness did not
    decrease fails Alg. 1 (the paper's reward ends there): the assembly must not follow
    its ICP, whatever the reward (here `cor`, which ignores incompleteness, with an n_th
    that every step passes). A correct step, which passes both, is followed."""
    env = AssemblyEnv(**FAST, registration="official", reward="cor", reward_kwargs={"n_th": 10**6})
    _, info = env.reset(seed=0)
    seed, start = env.furniture.seed, info["incompleteness"]
    before = env.state.poses[seed].copy()
    followed = {}
    for action in map(int, np.flatnonzero(env.action_masks())):
        env.reset(seed=0)
        _, reward, _, _, info = env.step(action)
        assert reward == 5.0  # every step passes cor's n_th
        moved = not np.array_equal(env.state.poses[seed], before)
        followed.setdefault((info["incompleteness"] < start, moved), action)
    # steps of both kinds occur; each is followed exactly when incompleteness decreased
    assert set(followed) == {(True, True), (False, False)}


def test_icp_fast_false_scores_with_the_exact_reference():
    """icp_fast=False: the env's official mode scores each state with the plain
    full-resolution ICP loop (ScorerConfig(fast=None)), the same score a scorer of that
    config gives the same state; the default refines coarse to fine."""
    exact = AssemblyEnv(**FAST, registration="official", icp_fast=False, cache_size=0)
    assert exact.scorer.config.fast is None
    assert AssemblyEnv(**FAST, registration="official").scorer.config.fast is not None
    reference = CloudScorer(exact.furniture, exact.scorer.config)
    exact.reset(seed=0)
    for action in _correct_sequence(exact)[:2]:
        state = exact.state
        _, _, _, _, info = exact.step(action)
        furniture = exact.furniture
        act = decode(action, furniture.n_parts, furniture.sites_per_part)
        want = reference.score(state.apply(furniture, act)[0])
        assert info["incompleteness"] == want.measures.incompleteness
        assert info["incorrectness"] == want.measures.incorrectness


def test_rgb_array_frames():
    env = AssemblyEnv(**FAST, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (480, 480, 3) and first.dtype == np.uint8
    env.step(_correct_sequence(env)[0])
    second = env.render()
    assert second.shape == first.shape and not np.array_equal(first, second)
    assert AssemblyEnv(**FAST).render() is None
    made = gym.make(
        "assemblerl/ProcTable-v0", encoder="descriptor", n_points=2000, render_mode="rgb_array"
    )
    made.reset(seed=0)
    assert made.render().shape == (480, 480, 3)


def test_checker_passes_with_its_render_check():
    env = gym.make(
        "assemblerl/ProcTable-v0", encoder="descriptor", n_points=2000, render_mode="rgb_array"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
