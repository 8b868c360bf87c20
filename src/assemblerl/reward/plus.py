"""``assemblerl-plus``: the paper's reward with measures that survive what the audit
(``benchmarks/reward_audit.py``) exposes, still from the target cloud alone.

The paper's incorrectness counts the points of the whole P^t farther than a fixed
1.5 cm from P^T against a fixed per-furniture ``n_th``, and its incompleteness must drop
at every step. The audit shows three ways this fails:

* joining parts by their site frames leaves correctly attached parts up to ~2 cm from
  their target poses in some furniture (Agne, Mikael, Klubbo): hundreds of points of a
  correct step exceed 1.5 cm, and a fixed ``n_th`` either rejects correct steps or
  accepts wrong ones, depending on the furniture;
* a small part (Liden's brackets) gets few of the fixed number of points: even
  entirely misplaced it adds fewer far points than ``n_th``, and attached correctly it
  barely lowers the incompleteness;
* a part attached on top of a part already there (two parts in one place) lies on the
  target surface: only the incompleteness notices, by a margin smaller than the noise
  of resampling.

So every attached part is judged on its own points, with tolerances relative to the
furniture's size (diagonal ``D`` of the target's bounding box):

1. *placement*: the median distance of the new part's points to P^T is at most
   ``tolerance * D``, and at most ``max_far`` of them are farther than ``far * D``;
2. *registration*: no earlier part has more than ``max_far_earlier`` of its points
   farther than ``far * D`` (a wrong part that drags the registration shows here);
3. *no overlap*: at most ``max_overlap`` of the new part's points lie within
   ``overlap * D`` of another part's points.

A step passing all three is rewarded +5, else -5; there is no incompleteness test and
no early termination on valid actions. One set of constants serves every furniture
(chosen on the audit of the paper's 11 furniture; see the README).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from assemblerl.reward.base import (
    InvalidConfig,
    Reward,
    RewardResult,
    StepContext,
    register_reward,
)
from assemblerl.reward.scoring import Score


@dataclass(frozen=True)
class PlusConfig:
    """Constants of ``assemblerl-plus`` (one set for all furniture; lengths are fractions
    of the furniture's bounding-box diagonal)."""

    tolerance: float = 0.0125
    """Largest median distance to P^T of the new part's points."""
    far: float = 0.03
    """A point farther than this from P^T is far."""
    max_far: float = 0.15
    """Largest share of far points of the new part (0.3 let a leg joined through the table
    top, a quarter of it sticking out above, pass in training)."""
    max_far_earlier: float = 0.3
    """Largest share of far points of any earlier part."""
    overlap: float = 0.0125
    """A point of the new part this close to another part's point overlaps it."""
    max_overlap: float = 0.6
    """Largest share of overlapping points of the new part."""
    correct: float = 5.0
    wrong: float = -5.0
    invalid: InvalidConfig = field(default_factory=InvalidConfig)


@dataclass(frozen=True)
class PartCheck:
    """The three checks of one step (fractions; ``median`` in metres)."""

    median: float
    far_share: float
    worst_earlier_far_share: float
    overlap_share: float


def check_part(score: Score, part: int, scale: float, config: PlusConfig) -> PartCheck:
    """Measure ``part`` of ``score`` for the three checks (see the module docstring)."""
    dist = score.part_distances(part)
    if len(dist) == 0:  # too small to get a point: nothing to judge it by
        return PartCheck(0.0, 0.0, 0.0, 0.0)
    far = config.far * scale
    earlier = [
        float(np.mean(score.part_distances(int(q)) > far))
        for q in np.unique(score.labels)
        if q != part
    ]
    mine = score.labels == part
    others = score.points[~mine]
    overlap = 0.0
    if len(others):
        near = cKDTree(others).query(score.points[mine], k=1, workers=1)[0]
        overlap = float(np.mean(near < config.overlap * scale))
    return PartCheck(
        median=float(np.median(dist)),
        far_share=float(np.mean(dist > far)),
        worst_earlier_far_share=max(earlier, default=0.0),
        overlap_share=overlap,
    )


@register_reward
class AssembleRLPlusReward(Reward):
    """Per-part, scale-relative placement, registration and overlap checks."""

    name = "assemblerl-plus"
    Config = PlusConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        cfg = self.config
        assert ctx.score is not None and ctx.attached is not None
        c = check_part(ctx.score, ctx.attached, ctx.scale, cfg)
        ok = (
            c.median <= cfg.tolerance * ctx.scale
            and c.far_share <= cfg.max_far
            and c.worst_earlier_far_share <= cfg.max_far_earlier
            and c.overlap_share <= cfg.max_overlap
        )
        value = cfg.correct if ok else cfg.wrong
        return RewardResult(value, False, {"reward_part_checks": value})
