"""Reward strategies: the interface, the registry and the invalid-action rule.

A reward is a small class with its constants in a ``Config`` dataclass, registered under
a name with :func:`register_reward` and built by :func:`make_reward`. The environment
calls :meth:`Reward.reset` with the score of the seed alone at the start of an episode
and :meth:`Reward.step` after every action; the returned :class:`RewardResult` carries
the reward, whether the reward ends the episode, and the named terms whose sum is the
reward (they go into ``info``).

Invalid actions are handled the same way by every reward (paper Alg. 1 and Sect. III-E):
neither part in the assembly gives -10 and ends the episode; both parts already in the
assembly (or a site already taken, which the paper does not list and the official
environment treats alike) gives -1 and changes nothing.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import ClassVar

from assemblerl.assembly.state import Outcome
from assemblerl.errors import ArgumentError
from assemblerl.plugins import lookup_spec
from assemblerl.presets import Preset
from assemblerl.reward.scoring import Score


@dataclass(frozen=True)
class StepContext:
    """What a reward may look at after one action.

    ``score`` and ``attached`` are set for attaching actions only. ``correct`` and
    ``all_correct`` are ground truth: only the strong-supervision baselines read them.
    """

    outcome: Outcome
    previous: Score
    """Score of the assembly before the action (the last attaching step's)."""
    score: Score | None = None
    """Score after the action (attaching actions only)."""
    attached: int | None = None
    """Index of the part the action attached."""
    complete: bool = False
    """Every part is in the assembly after the action."""
    last_step: bool = False
    """The episode ends after this action unless the reward ends it itself (complete
    assembly or step budget spent)."""
    correct: bool | None = None
    """Ground truth: the attached part is placed correctly."""
    all_correct: bool | None = None
    """Ground truth: every attached part is placed correctly."""
    scale: float = 1.0
    """Diagonal of the target cloud's bounding box, metres."""


@dataclass(frozen=True)
class RewardResult:
    reward: float
    terminated: bool = False
    terms: dict[str, float] = field(default_factory=dict)
    """Named terms; they sum to ``reward``."""


@dataclass(frozen=True)
class InvalidConfig:
    """Penalties of invalid actions (paper Alg. 1)."""

    neither: float = -10.0
    """Neither part is in the assembly (the episode ends)."""
    both: float = -1.0
    """Both parts are already in the assembly, or a site is taken (nothing changes)."""


class Reward:
    """Base class: invalid actions by :class:`InvalidConfig`, the rest by :meth:`attach`."""

    name: ClassVar[str] = ""
    uses_ground_truth: ClassVar[bool] = False
    reads_clouds: ClassVar[bool] = True
    """The reward reads a score's per-point arrays (``points``, ``distances``,
    ``labels``, ``part_distances``), so the environment's scorer keeps them (18 bytes a
    point per cached score). True unless a reward says otherwise, so a reward of one's
    own gets them; the rewards that read only the measures set False."""
    Config: ClassVar[type] = InvalidConfig

    def __init__(self, config: object | None = None) -> None:
        self.config = config if config is not None else self.Config()

    def reset(self, initial: Score) -> None:
        """Start of an episode; ``initial`` is the score of the seed alone."""

    def step(self, ctx: StepContext) -> RewardResult:
        invalid = getattr(self.config, "invalid", InvalidConfig())
        if ctx.outcome is Outcome.NEITHER_ASSEMBLED:
            return RewardResult(invalid.neither, True, {"reward_invalid": invalid.neither})
        if ctx.outcome is not Outcome.ATTACHED:
            return RewardResult(invalid.both, False, {"reward_invalid": invalid.both})
        return self.attach(ctx)

    def attach(self, ctx: StepContext) -> RewardResult:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config})"


class EpisodicReward(Reward):
    """A reward given at the episode's end: when the step budget runs out on an invalid
    action, that action also carries the episode's (failed) verdict ``config.wrong``."""

    verdict_term: ClassVar[str] = "reward_episode"

    def step(self, ctx: StepContext) -> RewardResult:
        result = super().step(ctx)
        if ctx.score is None and ctx.last_step and not result.terminated:
            end = self.config.wrong
            terms = {**result.terms, self.verdict_term: end}
            return RewardResult(result.reward + end, False, terms)
        return result


REWARDS: dict[str, type[Reward]] = {}
"""Registered rewards by name."""


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def register_reward(cls: type[Reward]) -> type[Reward]:
    """Class decorator registering ``cls`` under ``cls.name``.

    Registering a class of the same module and name again (the module re-imported, e.g.
    by :func:`importlib.reload`) replaces it; another class under a taken name is an
    error."""
    taken = REWARDS.get(cls.name)
    if not cls.name or (taken is not None and _qualified(taken) != _qualified(cls)):
        raise ValueError(f"reward name {cls.name!r} is empty or taken")
    REWARDS[cls.name] = cls
    return cls


def reward_names() -> list[str]:
    return sorted(REWARDS)


def reward_class(spec: str) -> type[Reward]:
    """The registered reward ``spec`` names; :class:`ArgumentError` lists the valid names.

    ``spec`` is a registered name, or ``MODULE:NAME``: ``MODULE`` is imported first (it
    registers ``NAME`` with :func:`register_reward`; see :mod:`assemblerl.plugins`). So a
    reward of one's own works wherever a reward name does (``AssemblyEnv``, ``assemblerl
    train --reward``, grids, the audit), including in the worker processes of a grid,
    which import the module again: it must be importable there (installed, or on
    ``PYTHONPATH``)."""
    if not isinstance(spec, str):
        raise ArgumentError(f"reward must be a name (str), got {spec!r}; valid: {reward_names()}")
    return lookup_spec(spec, "reward", REWARDS)


def make_reward(name: str, preset: Preset | None = None, **overrides: object) -> Reward:
    """Build a registered reward.

    :param name: a name in :data:`REWARDS`, or ``MODULE:NAME`` (see :func:`reward_class`).
    :param preset: fills the config's ``n_th`` (if it has one) from the furniture preset.
    :param overrides: config fields to set, e.g. ``n_th=20``.
    :raises ValueError: unknown name (listing the valid ones) or unknown config field.
    """
    cls = reward_class(name)
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ArgumentError(f"reward {name!r} has no settings {unknown}; it has {sorted(fields)}")
    values: dict[str, object] = {}
    if preset is not None and "n_th" in fields:
        values["n_th"] = preset.n_th
    values.update(overrides)
    return cls(config_from(cls.Config, values, f"reward {name!r}"))


def config_from(config: type, values: dict[str, object], where: str) -> object:
    """``config(**values)`` with each value checked against its field's annotation
    first, so a wrong setting fails when the reward is built, naming it, not at the first
    step: an ``int`` field takes a whole number, a ``float`` field a finite number (a
    bool is neither), a nested config dataclass a dict of its own fields (checked the
    same way) or an instance. Other annotations are passed through unchecked.

    :raises ArgumentError: naming ``where``, the field and the value.
    """
    try:
        hints = typing.get_type_hints(config)
    except Exception:  # a plugin's annotation that does not resolve: nothing to check by
        hints = {}
    checked: dict[str, object] = {}
    for key, value in values.items():
        hint = hints.get(key)
        label = f"{where}: setting {key!r}"
        if dataclasses.is_dataclass(hint) and isinstance(hint, type):
            if isinstance(value, dict):
                known = {f.name for f in dataclasses.fields(hint)}
                unknown = sorted(set(value) - known)
                if unknown:
                    raise ArgumentError(f"{label} has no fields {unknown}; it has {sorted(known)}")
                value = config_from(hint, value, f"{where} {key}")
            elif not isinstance(value, hint):
                raise ArgumentError(
                    f"{label} must be {hint.__name__} or a dict of its fields, got {value!r}"
                )
        elif hint is int and (isinstance(value, bool) or not isinstance(value, numbers.Integral)):
            raise ArgumentError(f"{label} must be a whole number, got {value!r}")
        elif hint is float:
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ArgumentError(f"{label} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ArgumentError(f"{label} must be finite, got {value!r}")
            value = float(value)
        if hint is int:
            value = int(value)  # type: ignore[call-overload]
        checked[key] = value
    return config(**checked)
