"""Ground-truth oracles: the correct and the wrong attaching actions of a state.

For audits, tests and a perfect reference policy; learning never uses them (except the
strong-supervision baselines, through the env's ground truth).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from assemblerl.assembly.actions import decode
from assemblerl.assembly.state import AssemblyState
from assemblerl.groundtruth import GroundTruth


def split_actions(gt: GroundTruth, state: AssemblyState) -> tuple[list[int], list[int]]:
    """Flat indices of the attaching actions of ``state``: (correct, wrong) by geometry."""
    furniture = gt.furniture
    n, s = furniture.n_parts, furniture.sites_per_part
    correct, wrong = [], []
    for index in np.flatnonzero(state.valid_mask(n, s)):
        nxt, _ = state.apply(furniture, decode(int(index), n, s))
        (correct if gt.last_step_correct(nxt) else wrong).append(int(index))
    return correct, wrong


def correct_sequences(
    gt: GroundTruth, state: AssemblyState, rng: np.random.Generator, n_sequences: int = 1
) -> Iterator[list[int]]:
    """Up to ``n_sequences`` random complete sequences of correct actions from ``state``
    (depth-first with random choices, backtracking out of dead ends)."""
    furniture = gt.furniture
    n, s = furniture.n_parts, furniture.sites_per_part
    found: set[tuple[int, ...]] = set()
    attempts = 0
    while len(found) < n_sequences and attempts < 20 * n_sequences:
        attempts += 1
        seq = _random_descent(gt, state, rng, n, s)
        if seq is not None and tuple(seq) not in found:
            found.add(tuple(seq))
            yield seq


def _random_descent(
    gt: GroundTruth, state: AssemblyState, rng: np.random.Generator, n: int, s: int
) -> list[int] | None:
    if state.complete:
        return []
    correct, _ = split_actions(gt, state)
    for index in rng.permutation(correct):
        nxt, _ = state.apply(gt.furniture, decode(int(index), n, s))
        rest = _random_descent(gt, nxt, rng, n, s)
        if rest is not None:
            return [int(index), *rest]
    return None
