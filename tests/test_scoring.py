"""CloudScorer: cache, determinism, and Alg. 1 decisions of the fast registration
against the exact full-resolution reference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from assemblerl.assembly.actions import decode
from assemblerl.assembly.state import AssemblyState
from assemblerl.env.assembly_env import scatter_poses
from assemblerl.furniture.library import load_furniture
from assemblerl.furniture.model import Furniture
from assemblerl.groundtruth import GroundTruth
from assemblerl.oracle import correct_sequences, split_actions
from assemblerl.presets import preset_for
from assemblerl.reward.scoring import CloudScorer, Score, ScorerConfig, decisions
from conftest import needs_shared


@pytest.fixture(scope="module")
def table() -> Furniture:
    return load_furniture("proc_table_s0")


def _states(furniture: Furniture, n_wrong: int = 1) -> list[AssemblyState]:
    """The seed alone, a correct order's states and wrong children along it (scattered
    initial poses, fixed seeds)."""
    gt = GroundTruth(furniture)
    poses = scatter_poses(furniture, np.random.default_rng(0))
    state = AssemblyState.initial(furniture, poses)
    order = next(correct_sequences(gt, state, np.random.default_rng(0), 1))
    n, s = furniture.n_parts, furniture.sites_per_part
    out, rng = [state], np.random.default_rng(1)
    for action in order:
        wrong = split_actions(gt, state)[1]
        for w in rng.choice(wrong, min(n_wrong, len(wrong)), replace=False):
            out.append(state.apply(furniture, decode(int(w), n, s))[0])
        state = state.apply(furniture, decode(action, n, s))[0]
        out.append(state)
    return out


def _assert_same(a: Score, b: Score) -> None:
    assert a.measures == b.measures
    assert a.n_iterations == b.n_iterations
    for name in ("transformation", "distances", "labels"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("mode", ["official", "robust"])
def test_cached_score_equals_uncached(table: Furniture, mode: str) -> None:
    config = ScorerConfig(n_points=2000, registration=mode)
    cached = CloudScorer(table, config)
    uncached = CloudScorer(table, dataclasses.replace(config, cache_size=0))
    for state in _states(table)[:4]:
        first = cached.score(state)
        assert cached.score(state) is first  # a hit is the very object
        _assert_same(first, uncached.score(state))
        cached.evict(state)
        _assert_same(first, cached.score(state))  # recomputed: the same again
    assert cached.stats.hits == 4 and cached.stats.misses == 8
    # the cloud of a state depends on its connections (and in official mode its pose)
    # only: a copy of the state hits the cache
    copy = dataclasses.replace(state, poses=state.poses.copy())
    assert cached.score(copy) is cached.score(state)


@pytest.mark.parametrize("mode", ["official", "robust", "global"])
def test_two_scorers_agree_exactly(table: Furniture, mode: str) -> None:
    config = ScorerConfig(n_points=2000, registration=mode, cache_size=0)
    a, b = CloudScorer(table, config), CloudScorer(table, config)
    states = _states(table)[:3]
    for state in states:
        _assert_same(a.score(state), b.score(state))
    # the order of the states does not matter either (robust: anchors from the seed)
    for state in reversed(states):
        _assert_same(a.score(state), b.score(state))


@pytest.mark.parametrize("mode", ["official", "robust"])
def test_score_without_clouds_keeps_the_same_measures(table: Furniture, mode: str) -> None:
    config = ScorerConfig(n_points=2000, registration=mode)
    full = CloudScorer(table, config)
    lean = CloudScorer(table, dataclasses.replace(config, keep_clouds=False))
    for state in _states(table)[:3]:
        a, b = full.score(state), lean.score(state)
        assert a.measures == b.measures and a.n_iterations == b.n_iterations
        np.testing.assert_array_equal(a.transformation, b.transformation)
        assert a.points.shape == (2000, 3) and a.distances.shape == a.labels.shape == (2000,)
        assert b.points is None and b.distances is None and b.labels is None
        np.testing.assert_array_equal(b.target, full.target)
        with pytest.raises(ValueError, match="reads_clouds"):
            b.part_distances(0)
    with pytest.raises(ValueError, match="keep_clouds"):
        ScorerConfig(keep_clouds="no")


def _decision_pairs(furniture: Furniture, fast: CloudScorer, ref: CloudScorer, n_th: int):
    """(fast, reference) decisions of Alg. 1 on every audit step; in official mode the
    assembly follows the reference's registration after a step within n_th."""
    gt = GroundTruth(furniture)
    n, s = furniture.n_parts, furniture.sites_per_part
    state = AssemblyState.initial(furniture, scatter_poses(furniture, np.random.default_rng(0)))
    order = next(correct_sequences(gt, state, np.random.default_rng(0), 1))
    parents, rng, out = (fast.score(state), ref.score(state)), np.random.default_rng(1), []
    for action in order:
        wrong = [int(w) for w in rng.choice(split_actions(gt, state)[1], 2, replace=False)]
        for a in [action, *wrong]:
            child = state.apply(furniture, decode(a, n, s))[0]
            scores = fast.score(child), ref.score(child)
            out.append(
                (decisions(parents[0], scores[0], n_th), decisions(parents[1], scores[1], n_th))
            )
            if a == action:  # measures of correct steps: within the documented tolerance
                m, r = scores[0].measures, scores[1].measures
                assert abs(m.incompleteness - r.incompleteness) < 3e-4
                assert abs(m.incorrectness - r.incorrectness) <= max(5, 0.02 * r.incorrectness)
        state = state.apply(furniture, decode(action, n, s))[0]
        parents = fast.score(state), ref.score(state)
        if parents[1].measures.incorrectness <= n_th:
            poses = state.poses.copy()
            poses[state.in_assembly] = parents[1].transformation @ poses[state.in_assembly]
            state = dataclasses.replace(state, poses=poses)
    return out


def _official_scorers(furniture: Furniture) -> tuple[CloudScorer, CloudScorer, int]:
    preset = preset_for(furniture)
    config = ScorerConfig(n_points=preset.n_points, d_th=preset.d_th, registration="official")
    exact = dataclasses.replace(config, fast=None)
    return CloudScorer(furniture, config), CloudScorer(furniture, exact), preset.n_th


@pytest.mark.slow
def test_official_decisions_equal_the_exact_reference(table: Furniture) -> None:
    fast, ref, n_th = _official_scorers(table)
    pairs = _decision_pairs(table, fast, ref, n_th)
    assert len(pairs) >= 3 * (table.n_parts - 1)
    assert all(f == r for f, r in pairs), pairs


@needs_shared
@pytest.mark.slow
def test_official_decisions_equal_the_exact_reference_on_lack(lack: Furniture) -> None:
    furniture = lack.with_seed(preset_for(lack).seed_part)  # as the env does
    fast, ref, n_th = _official_scorers(furniture)
    pairs = _decision_pairs(furniture, fast, ref, n_th)
    assert all(f == r for f, r in pairs), pairs


def test_fast_registration_meets_the_reference_stopping_rule(table: Furniture) -> None:
    # a plain full-resolution ICP step from the fast result changes fitness and rmse by
    # less than Open3D's thresholds: the reference would stop there too
    from assemblerl.geometry.registration import ICPConfig, icp

    fast = CloudScorer(table, ScorerConfig(n_points=3000, registration="official"))
    for state in _states(table)[1:4]:
        score = fast.score(state)
        source, _ = fast.sample_partial(state)
        args = (source, fast.target_tree, fast.target)
        here = icp(*args, ICPConfig(max_iterations=0), score.transformation)
        step = icp(*args, ICPConfig(max_iterations=1), score.transformation)
        assert abs(step.inlier_rmse - here.inlier_rmse) < ICPConfig().relative_rmse
        assert abs(step.fitness - here.fitness) < ICPConfig().relative_fitness
        np.testing.assert_allclose(score.distances, here.distances.astype(np.float32))


def test_decisions_helper() -> None:
    table = load_furniture("proc_table_s0")
    scorer = CloudScorer(table, ScorerConfig(n_points=1000, registration="official"))
    states = _states(table, n_wrong=0)
    a, b = scorer.score(states[0]), scorer.score(states[-1])
    assert decisions(a, b, 10**6) == (True, True)
    assert decisions(b, b, -1) == (False, False)


@needs_shared
@pytest.mark.slow
def test_robust_anchors_cover_every_place_the_seed_fits() -> None:
    """Liden's seed (a side panel) fits equally well where the identical middle panel
    is: the seed's best global poses were all there, so a correct assembly was
    registered with whole parts far off. The distinct anchors reach its right place."""
    from assemblerl.env.assembly_env import AssemblyEnv
    from conftest import PAPER

    env = AssemblyEnv(
        "shelf_liden_0922", library=PAPER, registration="robust", reward="assemblerl-plus"
    )
    env.reset(seed=0)
    state = env.state
    (order,) = correct_sequences(env.ground_truth, state, np.random.default_rng(0), 1)
    f = env.furniture
    # every state of the order, past where Alg. 1's -10 would end an episode (robust mode
    # moves nothing after a step, so the states are the env's)
    for action in order:
        state = state.apply(f, decode(action, f.n_parts, f.sites_per_part))[0]
        score = env.scorer.score(state)
        for part in state.assembled_parts:
            far = np.mean(score.part_distances(part) > 0.03 * env.scorer.scale)
            assert far < 0.05, (len(state.connections), part, far)


@pytest.mark.parametrize("mode", ["official", "robust"])
def test_numpy_and_compiled_backends_score_alike(table: Furniture, mode: str) -> None:
    # the numpy loops stay the reference of the compiled ones (the default): the same
    # iterations, poses to the last bits and the same measures and decisions
    pytest.importorskip("numba")
    config = ScorerConfig(n_points=2000, registration=mode)
    scores = {}
    for backend in ("numpy", "numba"):
        icp = dataclasses.replace(config.icp, backend=backend)
        scorer = CloudScorer(table, dataclasses.replace(config, icp=icp))
        scores[backend] = [scorer.score(state) for state in _states(table)]
    n_th = preset_for(table).n_th
    for i, (a, b) in enumerate(zip(scores["numpy"], scores["numba"], strict=True)):
        assert a.n_iterations == b.n_iterations
        np.testing.assert_allclose(a.transformation, b.transformation, atol=1e-9)
        assert a.measures.incorrectness == b.measures.incorrectness
        assert a.measures.incompleteness == pytest.approx(b.measures.incompleteness, abs=1e-9)
        if i:
            prev_a, prev_b = scores["numpy"][i - 1], scores["numba"][i - 1]
            assert decisions(prev_a, a, n_th) == decisions(prev_b, b, n_th)
