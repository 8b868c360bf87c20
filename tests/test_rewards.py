"""Rewards on constructed cases: every branch of Alg. 1, the ablations and baselines."""

from __future__ import annotations

import numpy as np
import pytest

from assemblerl.assembly.state import Outcome
from assemblerl.geometry.measures import Measures
from assemblerl.presets import PAPER_PRESETS, Preset
from assemblerl.reward import REWARDS, StepContext, make_reward, reward_names
from assemblerl.reward.scoring import Score


def score(incompleteness, incorrectness=0, chamfer=0.1, parts=None, points=None):
    """A Score with given measures; ``parts`` maps part -> point distances."""
    parts = parts or {0: [0.0] * 10}
    labels = np.concatenate([[p] * len(d) for p, d in parts.items()]).astype(np.int16)
    dist = np.concatenate([np.asarray(d, float) for d in parts.values()]).astype(np.float32)
    if points is None:  # parts spread along x, 1 m apart: no overlap
        points = np.zeros((len(dist), 3), np.float32)
        points[:, 0] = labels
        points[:, 1] = np.arange(len(dist)) * 1e-3
    m = Measures(incompleteness, incorrectness, chamfer, chamfer / 2, len(dist), 100)
    return Score(m, np.eye(4), dist, labels, 1, np.asarray(points, np.float32))


def attach(prev: Score, now: Score, **kw) -> StepContext:
    return StepContext(Outcome.ATTACHED, prev, now, attached=1, **kw)


def test_registry_lists_every_variant_and_rejects_unknown():
    expected = {"assemblerl", "assemblerl-plus", "cd", "delta-cd", "cor", "cmp", "sparse"}
    assert expected | {"bl1", "bl2"} == set(reward_names())
    with pytest.raises(ValueError, match=r"valid: .*assemblerl"):
        make_reward("chamfer")
    with pytest.raises(ValueError, match="no settings"):
        make_reward("assemblerl", tolerance=0.1)


def test_preset_fills_n_th():
    reward = make_reward("assemblerl", PAPER_PRESETS["desk_mikael_1064"])
    assert reward.config.n_th == 155
    assert make_reward("assemblerl", Preset(None, 7, 5000), n_th=3).config.n_th == 3


@pytest.mark.parametrize("name", sorted(REWARDS))
def test_invalid_actions_same_for_every_reward(name):
    reward = make_reward(name)
    prev = score(0.1)
    reward.reset(prev)
    neither = reward.step(StepContext(Outcome.NEITHER_ASSEMBLED, prev))
    assert (neither.reward, neither.terminated) == (-10.0, True)
    for outcome in (Outcome.BOTH_ASSEMBLED, Outcome.SITE_TAKEN):
        both = reward.step(StepContext(outcome, prev))
        assert (both.reward, both.terminated) == (-1.0, False)
        assert sum(both.terms.values()) == both.reward


def test_algorithm_1_branches():
    reward = make_reward("assemblerl", n_th=10)
    prev = score(0.05)
    reward.reset(prev)
    # incompleteness did not decrease (equal counts as not decreasing): -10, end
    for inc in (0.05, 0.06):
        r = reward.step(attach(prev, score(inc, 0)))
        assert (r.reward, r.terminated) == (-10.0, True)
    # decreased, incorrectness within n_th (inclusive): +5
    r = reward.step(attach(prev, score(0.04, 10)))
    assert (r.reward, r.terminated, r.terms) == (5.0, False, {"reward_incorrectness": 5.0})
    # decreased, too many far points: -5
    r = reward.step(attach(prev, score(0.04, 11)))
    assert (r.reward, r.terminated) == (-5.0, False)


def test_ablations():
    prev, now = score(0.05, 0, chamfer=0.30), score(0.06, 50, chamfer=0.20)
    assert make_reward("cor", n_th=60).step(attach(prev, now)).reward == 5.0
    assert make_reward("cor", n_th=40).step(attach(prev, now)).reward == -5.0
    r = make_reward("cmp").step(attach(prev, now))
    assert (r.reward, r.terminated) == (-10.0, True)
    assert make_reward("cmp").step(attach(prev, score(0.01, 999))).reward == 5.0
    assert make_reward("cd").step(attach(prev, now)).reward == pytest.approx(-20.0)
    assert make_reward("delta-cd").step(attach(prev, now)).reward == pytest.approx(10.0)


def test_sparse_rewards_only_the_end():
    reward = make_reward("sparse", n_th=10)
    s0, s1, s2 = score(0.05), score(0.03, 5), score(0.01, 5)
    reward.reset(s0)
    assert reward.step(attach(s0, s1)).reward == 0.0
    end = reward.step(attach(s1, s2, complete=True, last_step=True))
    assert end.reward == 5.0
    reward.reset(s0)
    assert reward.step(attach(s0, score(0.03, 50))).reward == 0.0  # failed, not yet told
    assert reward.step(attach(s1, s2, complete=True, last_step=True)).reward == -5.0
    reward.reset(s0)  # budget runs out on an invalid action: -1 and the failed verdict
    r = reward.step(StepContext(Outcome.BOTH_ASSEMBLED, s0, last_step=True))
    assert r.reward == -6.0 and sum(r.terms.values()) == -6.0


def test_baselines_read_ground_truth():
    prev, now = score(0.05), score(0.06, 999)
    assert make_reward("bl1").step(attach(prev, now, correct=True)).reward == 5.0
    assert make_reward("bl1").step(attach(prev, now, correct=False)).reward == -5.0
    bl2 = make_reward("bl2")
    assert bl2.step(attach(prev, now, correct=True, all_correct=True)).reward == 0.0
    done = dict(complete=True, last_step=True)
    assert bl2.step(attach(prev, now, all_correct=True, **done)).reward == 5.0
    assert bl2.step(attach(prev, now, all_correct=False, **done)).reward == -5.0
    assert REWARDS["bl1"].uses_ground_truth and not REWARDS["assemblerl"].uses_ground_truth


def test_plus_judges_every_part_on_its_own_points():
    reward = make_reward("assemblerl-plus")  # 1 m furniture: median <= 12.5 mm, far 30 mm
    prev = score(0.05)
    good = score(0.04, 900, parts={0: [0.001] * 900, 1: [0.012] * 100})
    assert reward.step(attach(prev, good, scale=1.0)).reward == 5.0
    # a small part entirely misplaced: 3 points only, far below any global count
    bad = score(0.04, 3, parts={0: [0.001] * 997, 1: [0.1] * 3})
    assert reward.step(attach(prev, bad, scale=1.0)).reward == -5.0
    # the same offsets are too large for a furniture half the size (relative tolerance)
    assert reward.step(attach(prev, good, scale=0.5)).reward == -5.0
    # a wrong part dragging the registration: earlier parts end up far
    dragged = score(0.04, 0, parts={0: [0.05] * 500 + [0.0] * 500, 1: [0.001] * 100})
    assert reward.step(attach(prev, dragged, scale=1.0)).reward == -5.0
    # a part on top of another one: on the target surface, but overlapping
    on_top = score(0.04, 0, parts={0: [0.001] * 100, 1: [0.001] * 100})
    stacked = np.asarray(on_top.points).copy()
    stacked[on_top.labels == 1] = stacked[on_top.labels == 0]
    assert (
        reward.step(
            attach(
                prev,
                score(0.04, 0, parts={0: [0.001] * 100, 1: [0.001] * 100}, points=stacked),
                scale=1.0,
            )
        ).reward
        == -5.0
    )
    # no incompleteness test: a step that does not lower it is judged on its parts only
    r = reward.step(attach(prev, score(0.06, 0, parts={0: [0.001] * 10, 1: [0.001] * 10})))
    assert (r.reward, r.terminated) == (5.0, False)
