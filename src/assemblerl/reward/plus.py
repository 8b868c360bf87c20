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

An overlap test (share of the new part's points close to other parts) catches exact
duplicates, but a part lying flat on another part's face where the target has that
face only (a leg on a table top, a backrest on a seat) overlaps it by just 35-50%, as
much as a correct part touching its neighbours along a face does; and a part 2 cm
beside an identical one (Bernhard's side frames) overlaps it by 13 %. What tells them
apart is how much target surface the new part alone explains (check 3).

So every attached part is judged on its own points, with tolerances relative to the
furniture's size (diagonal ``D`` of the target's bounding box):

1. *placement*: the median distance of the new part's points to P^T is at most
   ``tolerance * D``, and at most ``max_far`` of them are farther than ``far * D``;
2. *registration*: no earlier part has more than ``max_far_earlier`` of its points
   farther than ``far * D`` (a wrong part that drags the registration shows here);
3. *new surface*: of the target points within ``cover * D`` of the new part, the share
   that no other part comes within ``cover * D`` of (the target surface only the new
   part explains) is at least ``min_gain``. A duplicate explains nothing new (the target
   has one layer where the assembly has two), a part lying on or just beside another
   little; a correct part touching its neighbours explains its free faces.

A step passing all three is rewarded +5, else -5; there is no incompleteness test and
no early termination on valid actions. One set of constants serves every furniture
(chosen on the audit of the paper's 11 furniture and the procedural table, with every
wrong first leg of the table; the other procedural furniture were held out: see the
README).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from assemblerl.errors import ArgumentError
from assemblerl.geometry.kdtree import Tree
from assemblerl.geometry.measures import build_tree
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

    tolerance: float = 0.015
    """Largest median distance to P^T of the new part's points (correct parts reach 1.4 %
    on Tvunit and Liden, whose site frames leave parts off their targets)."""
    far: float = 0.03
    """A point farther than this from P^T is far."""
    max_far: float = 0.02
    """Largest share of far points of the new part: its 98th-percentile distance to P^T is
    within ``far``. Correct parts of the audit reach 2.8 % (Klubbo) at that percentile.
    Earlier versions allowed 30 % and then 15 %; training found legs joined by side
    distractor sites so that a tenth of the leg sticks out above the table top, which
    passes 15 % but not 2 %."""
    max_far_earlier: float = 0.02
    """Largest share of far points of any earlier part (correct steps of the audit: at
    most 1.4 %, Ivar shelf; a wrong shelf that drags the side panel along its length by a
    shelf spacing pushes 2-40 % of the panel out)."""
    cover: float = 0.015
    """A target point this close to a point of P^t is explained by that point's part
    (about twice the median distance of a correctly placed part's points to P^T, the
    sampling noise of two 5000-10000 point clouds)."""
    min_gain: float = 0.25
    """Smallest share of new surface of a new part. In the audits (the 11 paper
    furniture and the 12 procedural ones, robust registration) correct parts explain at
    least 34 % (Klubbo), except Liden's small
    brackets (2-18 %: they clamp the boards, so nearly all the surface they cover is the
    boards' too; rejected); wrong parts lying on another part explain 0-20 %, among them
    Bernhard's side frame joined 2 cm beside the other one (20 %). Earlier versions
    asked 10 % of parts whose points overlap others by at most 40 % (within 1.25 % of D),
    25 % of the others; that Bernhard frame overlapped by 13 % and passed."""
    correct: float = 5.0
    wrong: float = -5.0
    invalid: InvalidConfig = field(default_factory=InvalidConfig)

    def __post_init__(self) -> None:
        lengths = {n: getattr(self, n) for n in ("tolerance", "far", "cover")}
        shares = {n: getattr(self, n) for n in ("max_far", "max_far_earlier", "min_gain")}
        bad = [f"{n}={v!r}" for n, v in lengths.items() if not v > 0]
        bad += [f"{n}={v!r}" for n, v in shares.items() if not 0 <= v <= 1]
        if bad:  # else a check that passes every step, or none (e.g. min_gain=5)
            raise ArgumentError(
                "assemblerl-plus: " + ", ".join(bad) + " out of range (tolerance, far and "
                "cover are lengths > 0, fractions of the diagonal; max_far, "
                "max_far_earlier and min_gain shares in [0, 1])"
            )


@dataclass(frozen=True)
class PartCheck:
    """The measures of the three checks of one step (fractions; ``median`` in metres)."""

    median: float
    far_share: float
    worst_earlier_far_share: float
    gain_share: float
    """Share of the target points near the new part that only it explains (1 when
    no target point is near, or the score carries no target)."""

    def placed_well(self, scale: float, config: PlusConfig) -> bool:
        """Whether the step passes checks 1 (placement) and 2 (registration)."""
        return (
            self.median <= config.tolerance * scale
            and self.far_share <= config.max_far
            and self.worst_earlier_far_share <= config.max_far_earlier
        )

    def passes(self, scale: float, config: PlusConfig) -> bool:
        """Whether the step passes all three checks (check 3: new surface)."""
        return self.placed_well(scale, config) and self.gain_share >= config.min_gain


def check_part(score: Score, part: int, scale: float, config: PlusConfig) -> PartCheck:
    """Measure ``part`` of ``score`` for the three checks (see the module docstring)."""
    dist = score.part_distances(part)
    if len(dist) == 0:  # too small to get a point: nothing to judge it by
        return PartCheck(0.0, 0.0, 0.0, 1.0)
    far = config.far * scale
    earlier = [
        float(np.mean(score.part_distances(int(q)) > far))
        for q in np.unique(score.labels)
        if q != part
    ]
    mine = score.labels == part
    others = score.points[~mine]
    gain = 1.0
    if len(others) and score.target is not None:
        gain = new_surface_share(
            score.points[mine], build_tree(others), score.target, config.cover * scale
        )
    return PartCheck(
        median=float(np.median(dist)),
        far_share=float(np.mean(dist > far)),
        worst_earlier_far_share=max(earlier, default=0.0),
        gain_share=gain,
    )


def new_surface_share(part: np.ndarray, others: Tree, target: np.ndarray, radius: float) -> float:
    """Share of the target points within ``radius`` of ``part`` (k, 3) that are farther
    than ``radius`` from every point of ``others`` (1 when none is near ``part``)."""
    box = np.all(
        (target >= part.min(axis=0) - radius) & (target <= part.max(axis=0) + radius), axis=1
    )
    candidates = target[box]
    if len(candidates) == 0:
        return 1.0
    to_part = build_tree(part).query(candidates, k=1, workers=1, distance_upper_bound=radius)[0]
    covered = candidates[to_part < radius]
    if len(covered) == 0:
        return 1.0
    to_others = others.query(covered, k=1, workers=1, distance_upper_bound=radius)[0]
    return float(np.mean(to_others >= radius))


@register_reward
class AssembleRLPlusReward(Reward):
    """Per-part, scale-relative placement, registration and new-surface checks."""

    name = "assemblerl-plus"
    reads_clouds = True  # per-part checks read the points of P^t
    Config = PlusConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        cfg = self.config
        assert ctx.score is not None and ctx.attached is not None
        check = check_part(ctx.score, ctx.attached, ctx.scale, cfg)
        value = cfg.correct if check.passes(ctx.scale, cfg) else cfg.wrong
        return RewardResult(value, False, {"reward_part_checks": value})
