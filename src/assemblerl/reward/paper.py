"""The paper's reward (Alg. 1) and its ablations (Table II)."""

from __future__ import annotations

from dataclasses import dataclass, field

from assemblerl.errors import ArgumentError
from assemblerl.reward.base import (
    EpisodicReward,
    InvalidConfig,
    Reward,
    RewardResult,
    StepContext,
    register_reward,
)
from assemblerl.reward.scoring import Score


@dataclass(frozen=True)
class AlgorithmConfig:
    """Constants of Alg. 1."""

    n_th: int = 10
    """A step is correct when at most this many points of P^t are farther than d_th
    from P^T (the paper's text: "more than n_th" points give the negative reward; Alg. 1
    writes ``< n_th``, which differs only at equality)."""
    correct: float = 5.0
    wrong: float = -5.0
    incomplete: float = -10.0
    """Incompleteness did not decrease (the episode ends)."""
    invalid: InvalidConfig = field(default_factory=InvalidConfig)

    def __post_init__(self) -> None:
        if self.n_th < 0:
            raise ArgumentError(f"n_th must be >= 0 (a count of points), got {self.n_th}")


def _incompleteness_failed(ctx: StepContext) -> bool:
    assert ctx.score is not None
    return ctx.score.measures.incompleteness >= ctx.previous.measures.incompleteness


@register_reward
class AssembleRLReward(Reward):
    """Alg. 1: -10 and end when incompleteness did not decrease, otherwise +5 when
    incorrectness <= n_th, else -5 (``<=`` as the paper's text has it; Alg. 1 writes
    ``<``, see :attr:`AlgorithmConfig.n_th`)."""

    name = "assemblerl"
    reads_clouds = False
    Config = AlgorithmConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        cfg = self.config
        assert ctx.score is not None
        if _incompleteness_failed(ctx):
            return RewardResult(cfg.incomplete, True, {"reward_incompleteness": cfg.incomplete})
        ok = ctx.score.measures.incorrectness <= cfg.n_th
        value = cfg.correct if ok else cfg.wrong
        return RewardResult(value, False, {"reward_incorrectness": value})


@register_reward
class IncorrectnessReward(Reward):
    """Ablation ``cor``: incorrectness only (+5 / -5), incompleteness ignored."""

    name = "cor"
    reads_clouds = False
    Config = AlgorithmConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        cfg = self.config
        assert ctx.score is not None
        value = cfg.correct if ctx.score.measures.incorrectness <= cfg.n_th else cfg.wrong
        return RewardResult(value, False, {"reward_incorrectness": value})


@register_reward
class IncompletenessReward(Reward):
    """Ablation ``cmp``: incompleteness only (-10 and end when it did not decrease, else
    +5)."""

    name = "cmp"
    reads_clouds = False
    Config = AlgorithmConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        cfg = self.config
        if _incompleteness_failed(ctx):
            return RewardResult(cfg.incomplete, True, {"reward_incompleteness": cfg.incomplete})
        return RewardResult(cfg.correct, False, {"reward_incompleteness": cfg.correct})


@register_reward
class SparseReward(EpisodicReward):
    """Ablation ``sparse``: both measures, reward at the episode's end only.

    Every attaching step is judged as by Alg. 1 but rewarded 0; an incompleteness that
    did not decrease still ends the episode (with ``wrong``). At the end (complete assembly or
    step budget) the reward is ``correct`` when the assembly is complete and every step
    passed, else ``wrong``. Invalid actions are penalised as in Alg. 1.
    """

    name = "sparse"
    reads_clouds = False
    Config = AlgorithmConfig

    def reset(self, initial: Score) -> None:
        self._all_passed = True

    def attach(self, ctx: StepContext) -> RewardResult:
        cfg = self.config
        assert ctx.score is not None
        if _incompleteness_failed(ctx):
            return RewardResult(cfg.wrong, True, {"reward_episode": cfg.wrong})
        self._all_passed &= ctx.score.measures.incorrectness <= cfg.n_th
        if not ctx.last_step:
            return RewardResult(0.0, False, {"reward_episode": 0.0})
        value = cfg.correct if ctx.complete and self._all_passed else cfg.wrong
        return RewardResult(value, False, {"reward_episode": value})


@dataclass(frozen=True)
class ChamferConfig:
    """Constants of the Chamfer-distance ablations."""

    scale: float = 100.0
    """Reward per metre of Chamfer distance (100: one point per centimetre)."""
    invalid: InvalidConfig = field(default_factory=InvalidConfig)

    def __post_init__(self) -> None:
        if not self.scale > 0:  # a negative scale rewards moving away from P^T
            raise ArgumentError(f"scale must be > 0 (reward per metre), got {self.scale!r}")


@register_reward
class ChamferReward(Reward):
    """Ablation ``cd``: dense ``-scale * CD(P^t, P^T)`` after every attaching step."""

    name = "cd"
    reads_clouds = False
    Config = ChamferConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        assert ctx.score is not None
        value = -self.config.scale * ctx.score.measures.chamfer
        return RewardResult(value, False, {"reward_chamfer": value})


@register_reward
class DeltaChamferReward(Reward):
    """Ablation ``delta-cd``: ``scale * (CD before - CD after)`` of every attaching step
    (Chamfer distance is computed at the start of the episode and after each step, the
    paper's footnote)."""

    name = "delta-cd"
    reads_clouds = False
    Config = ChamferConfig

    def attach(self, ctx: StepContext) -> RewardResult:
        assert ctx.score is not None
        before = ctx.previous.measures.chamfer
        value = self.config.scale * (before - ctx.score.measures.chamfer)
        return RewardResult(value, False, {"reward_delta_chamfer": value})
