"""Rewards on constructed cases: every branch of Alg. 1, the ablations and baselines."""

from __future__ import annotations

import numpy as np
import pytest

from assemblerl.assembly.state import Outcome
from assemblerl.geometry.measures import Measures
from assemblerl.presets import PAPER_PRESETS, Preset
from assemblerl.reward import REWARDS, StepContext, make_reward, reward_names
from assemblerl.reward.scoring import Score
from conftest import PAPER, needs_shared


def score(incompleteness, incorrectness=0, chamfer=0.1, parts=None, points=None, target=None):
    """A Score with given measures; ``parts`` maps part -> point distances; the target
    cloud is P^t itself unless given."""
    parts = parts or {0: [0.0] * 10}
    labels = np.concatenate([[p] * len(d) for p, d in parts.items()]).astype(np.int16)
    dist = np.concatenate([np.asarray(d, float) for d in parts.values()]).astype(np.float32)
    if points is None:  # parts spread along x, 1 m apart: no overlap
        points = np.zeros((len(dist), 3), np.float32)
        points[:, 0] = labels
        points[:, 1] = np.arange(len(dist)) * 1e-3
    points = np.asarray(points, np.float32)
    target = points.astype(float) if target is None else np.asarray(target, float)
    m = Measures(incompleteness, incorrectness, chamfer, chamfer / 2, len(dist), 100)
    return Score(m, np.eye(4), dist, labels, 1, points, target)


def attach(prev: Score, now: Score, **kw) -> StepContext:
    return StepContext(Outcome.ATTACHED, prev, now, attached=1, **kw)


def test_registry_lists_every_variant_and_rejects_unknown():
    expected = {"assemblerl", "assemblerl-plus", "cd", "delta-cd", "cor", "cmp", "sparse"}
    assert expected | {"bl1", "bl2"} == set(reward_names())
    with pytest.raises(ValueError, match=r"valid: .*assemblerl"):
        make_reward("chamfer")
    with pytest.raises(ValueError, match="no settings"):
        make_reward("assemblerl", tolerance=0.1)


@pytest.mark.parametrize(
    ("name", "settings", "message"),
    [
        ("assemblerl-plus", {"tolerance": -1.0}, "tolerance=-1.0 out of range"),
        ("assemblerl-plus", {"far": 0.0}, "far=0.0 out of range"),
        ("assemblerl-plus", {"min_gain": 5.0}, "min_gain=5.0 out of range"),
        ("assemblerl-plus", {"max_far_earlier": -0.1}, "max_far_earlier=-0.1 out of range"),
        ("cd", {"scale": -100.0}, "scale must be > 0"),
        ("delta-cd", {"scale": 0.0}, "scale must be > 0"),
        ("assemblerl", {"n_th": -1}, "n_th must be >= 0"),
    ],
)
def test_settings_out_of_range_are_refused(name, settings, message):
    # a check that passes every step (or none), or a reward that grows with the distance
    with pytest.raises(ValueError, match=message):
        make_reward(name, **settings)


def test_sparse_ends_on_an_incompleteness_that_did_not_decrease():
    reward = make_reward("sparse", n_th=10)
    s0 = score(0.05)
    reward.reset(s0)
    same = reward.step(attach(s0, score(0.05)))  # as Alg. 1: not decreased, not "increased"
    assert same.reward == -5.0 and same.terminated


def test_only_the_rewards_that_read_clouds_have_them_kept():
    # the scorer keeps 18 bytes a point per cached score for these alone
    builtin = {n: cls for n, cls in REWARDS.items() if cls.__module__.startswith("assemblerl.")}
    assert {n for n, cls in builtin.items() if cls.reads_clouds} == {"assemblerl-plus"}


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
    # a part on top of an identical one (a leg stacked on a leg): on the target surface,
    # but the target has one layer there, so the new part explains no new surface
    on_top = score(0.04, 0, parts={0: [0.001] * 100, 1: [0.001] * 100})
    stacked = np.asarray(on_top.points).copy()
    stacked[on_top.labels == 1] = stacked[on_top.labels == 0]
    one_layer = stacked[on_top.labels == 0]
    parts = {0: [0.001] * 100, 1: [0.001] * 100}
    duplicate = score(0.04, 0, parts=parts, points=stacked, target=one_layer)
    assert reward.step(attach(prev, duplicate, scale=1.0)).reward == -5.0
    # no incompleteness test: a step that does not lower it is judged on its parts only
    r = reward.step(attach(prev, score(0.06, 0, parts={0: [0.001] * 10, 1: [0.001] * 10})))
    assert (r.reward, r.terminated) == (5.0, False)


def _board_and_bracket(bracket_x: float, with_slot: bool):
    """A 0.5 x 0.5 m board (part 0, z = 0) and a 4 x 4 cm bracket (part 1) on it at
    ``bracket_x``: a face touching the board and one 3 cm above. The target holds the
    board and, if ``with_slot``, the bracket's faces at x = 0.2."""
    g = np.arange(0.0, 0.5, 0.01)
    board = np.array([(x, y, 0.0) for x in g for y in g])
    h = np.arange(0.0, 0.04, 0.004)
    face = np.array([(x, y) for x in h for y in h])

    def bracket(x0):
        low = np.column_stack([face[:, 0] + x0, face[:, 1] + 0.2, np.full(len(face), 0.002)])
        high = np.column_stack([face[:, 0] + x0, face[:, 1] + 0.2, np.full(len(face), 0.03)])
        return np.vstack([low, high])

    points = np.vstack([board, bracket(bracket_x)])
    target = np.vstack([board, bracket(0.2)]) if with_slot else board
    parts = {0: [0.001] * len(board), 1: [0.001] * (2 * len(face))}
    return score(0.04, 0, parts=parts, points=points, target=target)


def test_plus_accepts_a_bracket_on_a_board_but_not_a_part_in_no_slot():
    reward = make_reward("assemblerl-plus")
    prev = score(0.05)
    # half the bracket's points lie on the board (within 1.25 cm), yet its slot in the
    # target is new surface only it explains (scale 1 m: cover radius 1.5 cm)
    clamped = _board_and_bracket(0.2, with_slot=True)
    check = plus_check(clamped, 1, 1.0)
    assert check.gain_share > 0.25
    assert reward.step(attach(prev, clamped, scale=1.0)).reward == 5.0
    # the same bracket where the target has the board only: nothing new is explained
    misplaced = _board_and_bracket(0.2, with_slot=False)
    assert plus_check(misplaced, 1, 1.0).gain_share < 0.1
    assert reward.step(attach(prev, misplaced, scale=1.0)).reward == -5.0


def _boards(offset: float):
    """Target: two 0.5 x 0.5 m boards side by side (z = 0, x in [0, 0.5] and [0.5, 1]).
    Assembly: board 0 on the first slot, board 1 ``offset`` along x and 14 mm up (on the
    target surface within the 15 mm cover radius, yet no point within 12.5 mm of board
    0: it does not overlap board 0 by the earlier versions' overlap test)."""
    g = np.arange(0.0, 0.5, 0.01)
    board = np.array([(x, y, 0.0) for x in g for y in g])
    target = np.vstack([board, board + np.array([0.5, 0.0, 0.0])])
    points = np.vstack([board, board + np.array([offset, 0.0, 0.014])])
    parts = {0: [0.001] * len(board), 1: [0.001] * len(board)}
    return score(0.04, 0, parts=parts, points=points, target=target)


def test_plus_rejects_a_part_beside_an_identical_one():
    """Bernhard's wrong step of the audit: a side frame joined 2 cm beside the other one
    by a distractor site lies on the target surface and overlaps little, but explains
    only ~20 % of new surface (a correct part: >= 34 % in the audits)."""
    reward = make_reward("assemblerl-plus")
    prev = score(0.05)
    beside = _boards(0.1)  # 80 % of it on the first board's slot
    assert 0.1 < plus_check(beside, 1, 1.0).gain_share < 0.25
    assert reward.step(attach(prev, beside, scale=1.0)).reward == -5.0
    assert reward.step(attach(prev, _boards(0.5), scale=1.0)).reward == 5.0


def test_plus_rejects_a_leg_through_the_top():
    """A leg joined through the table top: a quarter of its points above the top are far
    from P^T (the reward hack of an earlier version of the reward)."""
    reward = make_reward("assemblerl-plus")
    prev = score(0.05)
    through = score(0.04, 0, parts={0: [0.001] * 900, 1: [0.001] * 75 + [0.1] * 25})
    assert reward.step(attach(prev, through, scale=1.0)).reward == -5.0


def test_plus_rejects_a_leg_shifted_a_tenth_of_its_length():
    """The hack training found in the previous constants: a leg joined by a side site so a
    tenth of it sticks out above the top (8 % of its points far, 15 % were allowed)."""
    reward = make_reward("assemblerl-plus")
    prev = score(0.05)
    shifted = score(0.04, 0, parts={0: [0.001] * 900, 1: [0.001] * 92 + [0.05] * 8})
    assert reward.step(attach(prev, shifted, scale=1.0)).reward == -5.0
    snug = score(0.04, 0, parts={0: [0.001] * 900, 1: [0.001] * 99 + [0.05] * 1})
    assert reward.step(attach(prev, snug, scale=1.0)).reward == 5.0


@pytest.mark.slow
def test_plus_on_the_default_tables_first_leg():
    """Every way to join a leg to one corner of the default table, through the env (robust
    registration): the real site is rewarded, each of the five distractors rejected."""
    from assemblerl.assembly.actions import encode, make_action
    from assemblerl.env.assembly_env import AssemblyEnv

    env = AssemblyEnv(reward="assemblerl-plus")
    env.reset(seed=0)
    f = env.furniture
    for site in range(f.sites_per_part):
        env.reset()
        action = encode(make_action(f.seed, 1, 1, site), f.n_parts, f.sites_per_part)
        _, reward, _, _, info = env.step(action)
        assert info["correct"] == (site == 0)
        assert reward == (5.0 if site == 0 else -5.0), (site, info)


def plus_check(s, part, scale):
    from assemblerl.reward.plus import PlusConfig, check_part

    return check_part(s, part, scale, PlusConfig())


AUDIT = {
    "robust": {
        "agne": ((6, 6, 16, 16), (6, 6, 16, 16)),
        "bernhard": ((4, 4, 16, 16), (4, 4, 16, 16)),
        "bertil": ((1, 12, 32, 32), (12, 12, 32, 32)),
        "ivar_chair": ((12, 12, 30, 32), (12, 12, 30, 32)),
        "mikael": ((0, 9, 24, 24), (9, 9, 24, 24)),
        "ivar_shelf": ((5, 15, 40, 40), (15, 15, 39, 40)),
        "liden": ((2, 5, 16, 16), (24, 30, 77, 80)),
        "swivel": ((2, 2, 16, 16), (2, 2, 16, 16)),
        "klubbo": ((9, 12, 29, 32), (12, 12, 31, 32)),
        "lack": ((8, 12, 32, 32), (12, 12, 32, 32)),
        "tvunit": ((3, 12, 32, 32), (12, 12, 32, 32)),
    },
    "official": {
        "agne": ((6, 6, 16, 16), (6, 6, 16, 16)),
        "bernhard": ((4, 4, 16, 16), (4, 4, 16, 16)),
        "bertil": ((2, 12, 32, 32), (12, 12, 32, 32)),
        "ivar_chair": ((12, 12, 32, 32), (12, 12, 32, 32)),
        "mikael": ((0, 9, 24, 24), (9, 9, 24, 24)),
        "ivar_shelf": ((5, 15, 40, 40), (5, 15, 39, 40)),
        "liden": ((5, 17, 55, 56), (5, 30, 80, 80)),
        "swivel": ((2, 2, 16, 16), (2, 2, 16, 16)),
        "klubbo": ((9, 12, 30, 32), (10, 12, 31, 32)),
        "lack": ((8, 9, 32, 32), (8, 12, 32, 32)),
        "tvunit": ((0, 12, 32, 32), (5, 12, 32, 32)),
    },
}
"""The reward audit behind the README's tables and figures: per registration mode and
furniture, for the paper's reward and for ``assemblerl-plus``, (correct accepted,
correct, wrong rejected, wrong); ``python benchmarks/reward_audit.py --registration robust
official --rewards assemblerl assemblerl-plus``."""
PLUS_AUDIT_MEETS = {
    "robust": set(AUDIT["robust"]) - {"ivar_chair", "liden"},
    "official": {"agne", "bernhard", "bertil", "ivar_chair", "mikael", "swivel"},
}
"""Where ``assemblerl-plus`` meets the goal of issue 3 (95 % / 95 %; see the README)."""


@needs_shared
@pytest.mark.slow
@pytest.mark.parametrize(("mode", "name"), [(mode, name) for mode in AUDIT for name in AUDIT[mode]])
def test_audit_table(mode, name):
    """The reward audit gives the README's counts for both rewards, and
    ``assemblerl-plus`` with robust registration meets the goal of >= 95 % of the correct
    steps rewarded and >= 95 % of the wrong ones rejected on every furniture but the two
    known misses. (Mikael once missed it through the registration, correct steps in a
    wrong minimum; Swivel through parts lying flat on the target where another part is.)"""
    from assemblerl.audit import audit_furniture, summarize

    steps = audit_furniture(name, ["assemblerl", "assemblerl-plus"], mode, PAPER)
    paper, plus = summarize(name, mode, steps)
    assert all(0.0 < s.area_share < 1.0 for s in steps if s.attached is not None)
    assert (paper.reward_name, plus.reward_name) == ("assemblerl", "assemblerl-plus")
    for summary, expected in zip((paper, plus), AUDIT[mode][name], strict=True):
        counts = (summary.accepted, summary.n_correct, summary.rejected, summary.n_wrong)
        assert counts == expected, summary
    assert plus.meets_goal == (name in PLUS_AUDIT_MEETS[mode]), plus
