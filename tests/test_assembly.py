"""Action encoding and assembly mechanics."""

from __future__ import annotations

import numpy as np
import pytest

from assemblerl.assembly.actions import Action, decode, encode, make_action, n_actions
from assemblerl.assembly.state import AssemblyState, Outcome
from assemblerl.errors import InvalidActionError
from assemblerl.geometry.transforms import random_pose


@pytest.mark.parametrize("n", [2, 3, 5, 11])
def test_encoding_round_trips_for_all_indices(n):
    size = n_actions(n)
    assert size == n * (n - 1) // 2 * 36
    seen = set()
    for index in range(size):
        action = decode(index, n)
        assert 0 <= action.i < action.j < n
        assert encode(action, n) == index
        seen.add(action)
    assert len(seen) == size


def test_official_order():
    # pairs row by row, then site of i, then site of j (the official pair_dict)
    assert decode(0, 5) == Action(0, 1, 0, 0)
    assert decode(1, 5) == Action(0, 1, 0, 1)
    assert decode(6, 5) == Action(0, 1, 1, 0)
    assert decode(36, 5) == Action(0, 2, 0, 0)
    assert decode(4 * 36, 5) == Action(1, 2, 0, 0)
    assert decode(359, 5) == Action(3, 4, 5, 5)


@pytest.mark.parametrize("bad", [-1, 360, 10**9, 2.5, "3", None])
def test_out_of_range_index(bad):
    with pytest.raises(InvalidActionError):
        decode(bad, 5)


def test_encode_rejects_bad_tuples():
    with pytest.raises(InvalidActionError):
        encode(Action(2, 1, 0, 0), 5)
    with pytest.raises(InvalidActionError):
        encode(Action(0, 1, 6, 0), 5)


def test_attach_makes_site_frames_coincide(lack):
    rng = np.random.default_rng(0)
    poses = np.stack([random_pose(rng, 0.5) for _ in range(lack.n_parts)])
    state = AssemblyState.initial(lack, poses)
    seed = lack.seed
    new, outcome = state.apply(lack, make_action(seed, 2, 3, 1))
    assert outcome is Outcome.ATTACHED
    a = new.poses[seed] @ lack.parts[seed].sites[2].pose
    b = new.poses[3] @ lack.parts[3].sites[1].pose
    assert np.allclose(a, b, atol=1e-12)
    assert np.array_equal(new.poses[seed], poses[seed])  # the seed's assembly stays put
    assert new.in_assembly[3] and new.site_used[seed, 2] and new.site_used[3, 1]
    assert not state.in_assembly[3]  # the old state is untouched


def test_invalid_actions_change_nothing(lack):
    state = AssemblyState.initial(lack)
    seed = lack.seed
    others = [i for i in range(lack.n_parts) if i != seed]
    state, _ = state.apply(lack, make_action(seed, 0, others[0], 0))
    cases = {
        Outcome.NEITHER_ASSEMBLED: make_action(others[1], 0, others[2], 0),
        Outcome.BOTH_ASSEMBLED: make_action(seed, 1, others[0], 1),
        Outcome.SITE_TAKEN: make_action(seed, 0, others[1], 0),
    }
    for expected, action in cases.items():
        new, outcome = state.apply(lack, action)
        assert outcome is expected and not outcome.valid
        assert new is state
    # a site of the free part that was already used cannot happen, but the attached part's can
    new, outcome = state.apply(lack, make_action(others[0], 0, others[1], 0))
    assert outcome is Outcome.SITE_TAKEN


def test_valid_mask_matches_classify(lack):
    state = AssemblyState.initial(lack)
    state, _ = state.apply(lack, make_action(lack.seed, 0, 1, 0))
    mask = state.valid_mask(lack.n_parts, 6)
    for index in range(n_actions(lack.n_parts)):
        assert mask[index] == state.classify(decode(index, lack.n_parts)).valid
    # 2 assembled parts with 5 + 5 free sites, 3 parts out with 6 each
    assert mask.sum() == (5 + 5) * 3 * 6
