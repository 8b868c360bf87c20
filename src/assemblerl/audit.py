"""Reward audit: how often a reward says +5 to correct steps and rejects wrong ones.

For one furniture, the ground truth (:mod:`assemblerl.oracle`) gives several complete
orders of correct steps and, at the states along the first order, wrong attaching
actions. Each is played through the environment (so registration, caching and, in
``official`` mode, the assembly following the ICP result behave exactly as in training)
and the reward's verdict is compared with the ground truth: a correct step is
*accepted* when rewarded positively, a wrong step *rejected* when rewarded negatively
(-5 or -10).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.errors import ArgumentError
from assemblerl.oracle import correct_sequences, split_actions
from assemblerl.reward.scoring import Score


@dataclass(frozen=True)
class AuditStep:
    """One audited step."""

    reward_name: str
    order: int
    """Index of the correct order the step belongs to, or of the prefix a wrong step follows."""
    depth: int
    """Parts attached before this step."""
    correct: bool
    reward: float
    incompleteness: float
    incorrectness: int
    score: Score | None = None
    """The step's score (registration, per-point distances), for offline analysis."""
    previous: Score | None = None
    """The score before the step."""
    attached: int | None = None
    scale: float = 1.0
    area_share: float | None = None
    """The attached part's share of the furniture's surface area (so of P^T's points)."""

    @property
    def agrees(self) -> bool:
        return (self.reward > 0) == self.correct


GOAL_SHARE = 0.95
"""Share of correct steps to reward and of wrong steps to reject (issue 3)."""


@dataclass(frozen=True)
class AuditSummary:
    furniture: str
    reward_name: str
    registration: str
    n_correct: int
    accepted: int
    n_wrong: int
    rejected: int

    @property
    def accepted_share(self) -> float:
        return self.accepted / self.n_correct if self.n_correct else float("nan")

    @property
    def rejected_share(self) -> float:
        return self.rejected / self.n_wrong if self.n_wrong else float("nan")

    @property
    def meets_goal(self) -> bool:
        """Issue 3's goal: at least ``GOAL_SHARE`` of the correct steps rewarded and of
        the wrong ones rejected."""
        return self.accepted_share >= GOAL_SHARE and self.rejected_share >= GOAL_SHARE


def _play(env: AssemblyEnv, actions: Sequence[int]) -> list[tuple[float, dict]]:
    env.reset()
    out = []
    for a in actions:
        previous = env._score
        _, reward, terminated, truncated, info = env.step(a)
        extra = {
            "score": env._score,
            "previous": previous,
            "attached": env.state.connections[-1].free if env.state.connections else None,
            "scale": env.scorer.scale,
        }
        if extra["attached"] is not None:
            areas = [part.area for part in env.furniture.parts]
            extra["area_share"] = areas[extra["attached"]] / sum(areas)
        out.append((reward, {**info, **extra}))
        if terminated or truncated:
            break
    return out


def audit_furniture(
    furniture: str,
    rewards: Sequence[str] = ("assemblerl", "assemblerl-plus"),
    registration: str = "robust",
    library: str | os.PathLike[str] | None = None,
    n_orders: int = 3,
    n_wrong: int = 8,
    seed: int = 0,
    **env_kwargs: object,
) -> list[AuditStep]:
    """Audit ``rewards`` on one furniture (see the module docstring).

    The environments of all rewards share one scorer, so every state is registered once.
    Wrong steps: up to ``n_wrong`` random wrong attaching actions at every state of the
    first correct order (the state before each of its steps).

    :raises ArgumentError: ``n_orders`` below 1 or ``n_wrong`` below 0, or a furniture
        whose ground truth finds no correct order from the seed (nothing to audit).
    """
    for label, value, low in (("n_orders", n_orders, 1), ("n_wrong", n_wrong, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ArgumentError(f"{label} must be a whole number >= {low}, got {value!r}")
    envs = {
        name: AssemblyEnv(
            furniture, reward=name, library=library, registration=registration, **env_kwargs
        )
        for name in rewards
    }
    first = next(iter(envs.values()))
    # the shared scorer keeps the clouds when any of the rewards reads them
    shared = next((e for e in envs.values() if e.scorer.config.keep_clouds), first).scorer
    for env in envs.values():
        env.scorer = shared
    first.reset(seed=seed)
    for env in envs.values():
        env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    gt = first.ground_truth
    orders = list(correct_sequences(gt, first.state, rng, n_orders))
    if not orders:
        raise ArgumentError(
            f"{first.furniture.name}: the ground truth finds no correct assembly order from "
            f"the seed {first.furniture.seed_part.name!r}: nothing to audit"
        )
    probes: list[tuple[int, list[int]]] = []  # (depth, actions): wrong step at the end
    state = first.state
    for depth, action in enumerate(orders[0]):
        _, wrong = split_actions(gt, state)
        for a in rng.permutation(wrong)[:n_wrong]:
            probes.append((depth, [*orders[0][:depth], int(a)]))
        state, _ = state.apply(first.furniture, _decode(first, action))
    steps = []
    for name, env in envs.items():
        for k, order in enumerate(orders):
            for depth, (reward, info) in enumerate(_play(env, order)):
                steps.append(_record(name, k, depth, True, reward, info))
        for depth, actions in probes:
            played = _play(env, actions)
            if len(played) == len(actions):  # the prefix did not end the episode
                reward, info = played[-1]
                steps.append(_record(name, 0, depth, False, reward, info))
    return steps


def _decode(env: AssemblyEnv, index: int):
    from assemblerl.assembly.actions import decode

    return decode(index, env.furniture.n_parts, env.furniture.sites_per_part)


def _record(name: str, order: int, depth: int, correct: bool, reward: float, info: dict):
    if correct and info["correct"] is not True:
        raise AssertionError(f"oracle step judged wrong by the env at depth {depth}")
    return AuditStep(
        name,
        order,
        depth,
        correct,
        reward,
        info["incompleteness"],
        info["incorrectness"],
        info["score"],
        info["previous"],
        info["attached"],
        info["scale"],
        info.get("area_share"),
    )


def summarize(furniture: str, registration: str, steps: Sequence[AuditStep]) -> list[AuditSummary]:
    out = []
    for name in dict.fromkeys(s.reward_name for s in steps):
        mine = [s for s in steps if s.reward_name == name]
        good = [s for s in mine if s.correct]
        bad = [s for s in mine if not s.correct]
        out.append(
            AuditSummary(
                furniture,
                name,
                registration,
                len(good),
                sum(s.reward > 0 for s in good),
                len(bad),
                sum(s.reward < 0 for s in bad),
            )
        )
    return out
