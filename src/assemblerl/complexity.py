"""Combinatorial complexity of an assembly problem (the paper's Eq. 3 and Table I).

The number of all action sequences of an N-part furniture with S sites per part is
``prod_{i=1}^{N-1} i (N - i) S^2``: at step i the assembly holds i parts, N - i are out,
and any site pair may be chosen (5184 for N = 3, 967,458,816 for N = 5 with S = 6).

The number of correct sequences is counted exhaustively with the geometric ground truth:
a depth-first search over valid attaching actions that only follows correct steps, with
memoisation on the reached state (parts, their poses and used sites), so identical
sub-problems reached by different orders are counted once and multiplied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from assemblerl.assembly.actions import decode
from assemblerl.assembly.state import AssemblyState
from assemblerl.furniture.model import Furniture
from assemblerl.groundtruth import GroundTruth


def n_sequences(n_parts: int, sites_per_part: int = 6) -> int:
    """All action sequences (the paper's Eq. 3, with i running 1..N-1)."""
    total = 1
    for i in range(1, n_parts):
        total *= i * (n_parts - i) * sites_per_part * sites_per_part
    return total


@dataclass(frozen=True)
class Complexity:
    """Counts of one furniture: correct sequences, all sequences, and how many states the
    search visited."""

    name: str
    n_parts: int
    correct: int
    total: int
    states: int

    @property
    def ratio(self) -> float:
        return self.correct / self.total


def _state_key(state: AssemblyState, decimals: int = 6) -> tuple:
    parts = state.assembled_parts
    rel = np.linalg.solve(state.poses[state.seed], state.poses[parts])
    return (
        tuple(parts),
        np.round(rel, decimals).tobytes(),
        np.packbits(state.site_used).tobytes(),
    )


def count_correct_sequences(furniture: Furniture, truth: GroundTruth | None = None) -> Complexity:
    """Count every action sequence that assembles ``furniture`` correctly."""
    truth = truth or GroundTruth(furniture)
    n, s = furniture.n_parts, furniture.sites_per_part
    site_poses = [[site.pose for site in part.sites] for part in furniture.parts]
    site_inv = [[np.linalg.inv(p) for p in row] for row in site_poses]
    memo: dict[tuple, int] = {}

    def placement_ok(state: AssemblyState, action) -> bool:
        # cheap pre-check on the memoised placement before building the next state
        fixed, k, free, l = (  # noqa: E741
            (action.i, action.k, action.j, action.l)
            if state.in_assembly[action.i]
            else (action.j, action.l, action.i, action.k)
        )
        pose = state.poses[fixed] @ site_poses[fixed][k] @ site_inv[free][l]
        rel = np.linalg.solve(state.poses[state.seed], pose)
        err, _ = truth.placement_error(free, rel)
        return err <= truth.tolerance(free)

    def count(state: AssemblyState) -> int:
        if state.complete:
            return 1
        key = _state_key(state)
        if key in memo:
            return memo[key]
        total = 0
        for index in np.flatnonzero(state.valid_mask(n, s)):
            action = decode(int(index), n, s)
            if not placement_ok(state, action):
                continue
            nxt, _ = state.apply(furniture, action)
            if truth.last_step_correct(nxt):
                total += count(nxt)
        memo[key] = total
        return total

    correct = count(AssemblyState.initial(furniture))
    return Complexity(furniture.name, n, correct, n_sequences(n, s), len(memo))
