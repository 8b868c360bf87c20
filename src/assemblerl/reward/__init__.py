"""Rewards by name: the paper's (``assemblerl``), its ablations (``cd``, ``delta-cd``,
``cor``, ``cmp``, ``sparse``), the strong-supervision baselines (``bl1``, ``bl2``) and
the improved ``assemblerl-plus``. ``make_reward(name, preset=..., **settings)``; a reward
of one's own is a :class:`Reward` subclass decorated with :func:`register_reward`, named
``MODULE:NAME`` wherever a reward name is asked for (see :func:`reward_class`)."""

from assemblerl.reward import baselines, paper, plus  # noqa: F401  (they register)
from assemblerl.reward.base import (
    REWARDS,
    InvalidConfig,
    Reward,
    RewardResult,
    StepContext,
    make_reward,
    register_reward,
    reward_class,
    reward_names,
)

__all__ = [
    "REWARDS",
    "InvalidConfig",
    "Reward",
    "RewardResult",
    "StepContext",
    "make_reward",
    "register_reward",
    "reward_class",
    "reward_names",
]
