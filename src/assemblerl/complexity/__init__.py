"""Combinatorial complexity of an assembly problem (the paper's Eq. 3 and Table I).

The number of all action sequences of an N-part furniture with S sites per part is
``prod_{i=1}^{N-1} i (N - i) S^2``: at step i the assembly holds i parts, N - i are out,
and any site pair may be chosen (5184 for N = 3, 967,458,816 for N = 5 with S = 6). This
is the paper's count, and an upper bound of what the environment allows: a site that is
already used cannot be chosen again there (4320 complete sequences for N = 3, S = 6), so
the ratio of Table I is correct sequences over Eq. 3, as in the paper.

The number of correct sequences is counted exhaustively: a depth-first search over the
valid attaching actions that only follows correct steps, memoised on the reached state
(the placed parts with their poses and the used sites), so identical sub-problems reached
by different orders are counted once. What "correct step" means is the ``rule``:

``geometric`` (default, what SR_con / SR_a use)
    :meth:`GroundTruth.last_step_correct`: the attached part lies, relative to the seed,
    where an equivalent part lies in the target (any seed symmetry), and not on top of an
    earlier attached part of the same shape.
``label``
    every connection is label-correct (two real sites whose groups are each other's
    reverse, ``table-leg`` with ``leg-table``); no geometry at all.
``geometric+label``
    both at every step.
``real-sites``
    geometric, but only real (non-``fake``) sites may be used.

Two searches give the same numbers: ``method="plain"`` steps through
:class:`AssemblyState` and asks :class:`GroundTruth` at every action (the reference, slow),
``method="fast"`` (default) builds the placements reachable by correct steps once, as a
graph of (part, pose) nodes: a candidate pose is first rejected by a vectorised lower
bound of the placement error (distances to the target parts' bounding boxes, exact as a
bound) and only the survivors get the exact :func:`cloud_distance` test of the ground
truth; the overlap test between two same-shape placements is cached per pair. The search
then runs on integer states. Nothing about the parts is assumed (no symmetry of identical
parts is used to skip work), so the count is the plain one, only reached faster.
"""

from assemblerl.complexity.counts import (
    Complexity,
    SitePair,
    correct_site_pairs,
    count_correct_sequences,
    n_sequences,
)
from assemblerl.complexity.graph import CountTimeLimitError
from assemblerl.complexity.rules import RULES, site_allowed

__all__ = [
    "RULES",
    "Complexity",
    "CountTimeLimitError",
    "SitePair",
    "correct_site_pairs",
    "count_correct_sequences",
    "n_sequences",
    "site_allowed",
]
