"""Geometric and label ground truth, SR_con / SR_a, and Table I counts."""

from __future__ import annotations

import numpy as np
import pytest

from assemblerl.assembly.actions import make_action
from assemblerl.assembly.state import AssemblyState
from assemblerl.complexity import count_correct_sequences, n_sequences
from assemblerl.furniture.library import load_furniture
from assemblerl.geometry.transforms import random_pose
from assemblerl.groundtruth import GroundTruth
from conftest import PAPER, needs_shared


def label_sequence(furniture):
    """A label-correct sequence found greedily: join real sites with matching labels."""
    state = AssemblyState.initial(furniture)
    actions = []
    while not state.complete:
        for fixed in state.assembled_parts:
            found = False
            for free in range(furniture.n_parts):
                if state.in_assembly[free]:
                    continue
                for k, sa in enumerate(furniture.parts[fixed].sites):
                    for m, sb in enumerate(furniture.parts[free].sites):
                        if not state.site_used[fixed, k] and sa.label_matches(sb):
                            actions.append(make_action(fixed, k, free, m))
                            state, _ = state.apply(furniture, actions[-1])
                            found = True
                            break
                    if found:
                        break
                if found:
                    break
            if found:
                break
        else:
            raise AssertionError("no label-correct step left")
    return actions, state


def test_eq3_totals():
    assert n_sequences(3) == 5184
    assert n_sequences(5) == 967_458_816
    assert n_sequences(4) == 1_679_616


def test_correct_sequence_gives_sr_a_one(lack):
    truth = GroundTruth(lack)
    actions, state = label_sequence(lack)
    result = truth.evaluate(state)
    assert result.sr_a and result.sr_con == 1.0
    assert result.label_sr_a
    # the same sequence from scattered initial poses: ground truth is relative to the seed
    rng = np.random.default_rng(3)
    poses = np.stack([random_pose(rng, 1.0) for _ in range(lack.n_parts)])
    state = AssemblyState.initial(lack, poses)
    for action in actions:
        state, _ = state.apply(lack, action)
    assert truth.evaluate(state).sr_a


def test_wrong_attachment_is_flagged(lack):
    truth = GroundTruth(lack)
    seed = lack.seed
    leg = 1
    fake_side = next(i for i, s in enumerate(lack.parts[leg].sites) if s.name.endswith("fake3"))
    state, _ = AssemblyState.initial(lack).apply(lack, make_action(seed, 0, leg, fake_side))
    result = truth.evaluate(state)
    assert result.correct == 0 and not result.sr_a
    assert result.sr_con == 0.0
    # a leg on the table's fake (centre) site is wrong too
    fake_top = next(i for i, s in enumerate(lack.seed_part.sites) if s.is_fake)
    state, _ = AssemblyState.initial(lack).apply(lack, make_action(seed, fake_top, leg, 0))
    assert truth.evaluate(state).correct == 0


def test_leg_stacked_on_identical_leg_is_wrong(lack):
    truth = GroundTruth(lack)
    state, _ = AssemblyState.initial(lack).apply(lack, make_action(lack.seed, 0, 1, 0))
    # joining leg 2 to leg 1 through the same distractor coincides with leg 1
    state, _ = state.apply(lack, make_action(1, 2, 2, 2))
    verdicts = truth.judge(state)
    assert verdicts[0].correct and not verdicts[1].correct


def test_lack_neighbouring_corner_is_correct_by_geometry(lack):
    """Leg 0 at the corner meant for leg 1: labels agree, geometry too (identical legs)."""
    truth = GroundTruth(lack)
    top = lack.seed_part
    # table site 2 is conn_site2, leg 1's corner in the file; put leg 0 (part 1) there
    state, _ = AssemblyState.initial(lack).apply(lack, make_action(lack.seed, 1, 1, 0))
    assert top.sites[1].label_matches(lack.parts[1].sites[0])
    assert truth.evaluate(state).correct == 1


def test_procedural_default_counts():
    furniture = load_furniture()
    result = count_correct_sequences(furniture)
    # 4 identical legs onto 4 corners, one real site per leg: 4! * 4!
    assert result.correct == 576
    assert result.total == 967_458_816


@needs_shared
@pytest.mark.parametrize(
    ("name", "expected"), [("swivel_chair_0700", 1), ("chair_bernhard_0146", 2)]
)
def test_small_paper_counts(name, expected):
    from assemblerl.furniture.mjcf import load_mjcf

    furniture = load_mjcf(PAPER / f"{name}.xml")
    assert count_correct_sequences(furniture).correct == expected


@pytest.mark.slow
def test_lack_table_i_count(lack):
    result = count_correct_sequences(lack)
    assert (result.correct, result.total) == (9216, 967_458_816)
