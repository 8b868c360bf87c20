"""A reward of one's own: the README's example, and what ``tests/test_plugins.py``
runs through the environment, ``assemblerl train`` and an experiment grid.

Use it by its module and name wherever a reward name is asked for, with this folder on
``PYTHONPATH`` (or the module installed)::

    PYTHONPATH=examples assemblerl train --reward my_rewards:part-median --masked
    env = AssemblyEnv("proc_table_s0", reward="my_rewards:part-median")
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from assemblerl.reward import InvalidConfig, Reward, RewardResult, StepContext, register_reward


@dataclass(frozen=True)
class PartMedianConfig:
    """Constants (``reward_kwargs`` of the env, e.g. ``{"tolerance": 0.02}``)."""

    tolerance: float = 0.015
    """Largest median distance of the new part's points to P^T, as a fraction of the
    diagonal of the target's bounding box."""
    correct: float = 5.0
    wrong: float = -5.0
    invalid: InvalidConfig = field(default_factory=InvalidConfig)
    """Invalid actions: -10 and end when neither part is assembled, -1 otherwise."""


@register_reward
class PartMedianReward(Reward):
    """+5 when the attached part's own points lie on the target cloud (their median
    distance to P^T at most ``tolerance`` of its diagonal), else -5: check 1 of
    ``assemblerl-plus`` alone. Invalid actions are judged by the base class."""

    name = "part-median"
    Config = PartMedianConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        mine = ctx.score.part_distances(ctx.attached)  # new part's points -> P^T
        # a part too small to get a point of P^t has nothing to judge it by
        ok = len(mine) == 0 or np.median(mine) <= self.config.tolerance * ctx.scale
        value = self.config.correct if ok else self.config.wrong
        # the terms sum to the reward and go into info["reward_terms"]
        return RewardResult(value, False, {"reward_part_median": value})
