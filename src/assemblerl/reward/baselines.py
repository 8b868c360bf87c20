"""The strong-supervision baselines of Table III: they read the ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field

from assemblerl.reward.base import (
    EpisodicReward,
    InvalidConfig,
    Reward,
    RewardResult,
    StepContext,
    register_reward,
)


@dataclass(frozen=True)
class BaselineConfig:
    correct: float = 5.0
    wrong: float = -5.0
    invalid: InvalidConfig = field(default_factory=InvalidConfig)


@register_reward
class StepSupervisedReward(Reward):
    """BL1: +5 for every action connecting a correct pair, -5 otherwise."""

    name = "bl1"
    reads_clouds = False
    uses_ground_truth = True
    Config = BaselineConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        value = self.config.correct if ctx.correct else self.config.wrong
        return RewardResult(value, False, {"reward_supervised": value})


@register_reward
class EpisodeSupervisedReward(EpisodicReward):
    """BL2: +5 when the furniture is correctly assembled at the episode's end, -5
    otherwise; 0 before the end."""

    name = "bl2"
    reads_clouds = False
    uses_ground_truth = True
    verdict_term = "reward_supervised"
    Config = BaselineConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        if not ctx.last_step:
            return RewardResult(0.0, False, {"reward_supervised": 0.0})
        value = self.config.correct if ctx.complete and ctx.all_correct else self.config.wrong
        return RewardResult(value, False, {"reward_supervised": value})
