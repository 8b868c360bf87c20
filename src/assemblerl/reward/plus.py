"""``assemblerl-plus``: the paper's reward with measures that survive what the audit
(``benchmarks/reward_audit.py``) exposes, still from the target cloud alone.

The paper's incorrectness counts the points of the whole P^t farther than a fixed
1.5 cm from P^T against a fixed per-furniture ``n_th``. Two things break it:

* joining parts by their site frames leaves correctly attached parts up to ~2 cm from
  their target poses in some furniture (Agne, Mikael, Klubbo): hundreds of points of a
  correct step exceed 1.5 cm;
* a small part (Liden's brackets) gets few of the fixed number of points, so even when
  it is entirely misplaced it adds fewer points than ``n_th``.

Here every attached part is judged on its own points: a part is misplaced when the
``quantile`` of its points' distances to P^T exceeds ``tolerance`` times the furniture's
size (diagonal of the target's bounding box). A step is rewarded +5 when no attached
part is misplaced, else -5. The incompleteness test of Alg. 1 stays (-10 and end when
incompleteness does not decrease by at least ``min_progress`` of its previous value).
One set of constants serves every furniture.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
    """Constants of ``assemblerl-plus`` (one set for all furniture)."""

    tolerance: float = 0.02
    """Allowed distance to P^T of an attached part's points, as a fraction of the
    furniture's bounding-box diagonal."""
    quantile: float = 0.5
    """Which quantile of a part's point distances is compared with the tolerance."""
    min_progress: float = 0.0
    """Incompleteness must drop by more than this fraction of its previous value."""
    correct: float = 5.0
    wrong: float = -5.0
    incomplete: float = -10.0
    invalid: InvalidConfig = field(default_factory=InvalidConfig)


def part_errors(score: Score, quantile: float) -> dict[int, float]:
    """The ``quantile`` of point distances to P^T of every part sampled in ``score``."""
    errors = {}
    for part in np.unique(score.labels):
        errors[int(part)] = float(np.quantile(score.part_distances(int(part)), quantile))
    return errors


@register_reward
class AssembleRLPlusReward(Reward):
    """Per-part, scale-relative incorrectness (see the module docstring)."""

    name = "assemblerl-plus"
    Config = PlusConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        cfg = self.config
        assert ctx.score is not None
        before = ctx.previous.measures.incompleteness
        if ctx.score.measures.incompleteness >= before * (1.0 - cfg.min_progress):
            return RewardResult(cfg.incomplete, True, {"reward_incompleteness": cfg.incomplete})
        limit = cfg.tolerance * ctx.scale
        worst = max(part_errors(ctx.score, cfg.quantile).values())
        value = cfg.correct if worst <= limit else cfg.wrong
        return RewardResult(value, False, {"reward_part_error": value})
