"""What a training checkpoint needs besides the model for a resumed run to go on exactly
as the uninterrupted one would: the random generators and where every env stands.

SB3's ``save`` keeps the policy, the optimiser and the step count, but not the global
random generators (torch samples the actions, numpy shuffles PPO's minibatches) nor the
environments, which a checkpoint taken between two rollouts finds mid-episode; its
``load`` reseeds the generators and the envs are new. So a checkpoint is taken at the
start of a rollout (after the update, before any step) and also records, as JSON:

- the states of Python's, numpy's and torch's global generators;
- per training env its :meth:`~assemblerl.env.AssemblyEnv.episode_record` (initial
  poses, the episode's actions so far, its ``np_random``) and the rewards its SB3
  ``Monitor`` has summed for the current episode (the episode statistics SB3 logs);
- the episode-start flags the model keeps for the next step;
- the evaluation env's record.

:func:`restore` replays each record (the env is deterministic given it) and puts the
rest back; SB3 then skips its reset because the model holds the last observations. The
score cache is not recorded: a cached score is exactly an uncached one, so only timing
and the ``cache_hit_rate`` column see it.
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm

from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.errors import ArgumentError

KEYS = ("random", "envs", "monitor_rewards", "episode_starts", "eval_env")


def random_states() -> dict[str, Any]:
    """Python's, numpy's (legacy global) and torch's CPU generator states as JSON values."""
    version, internal, gauss = random.getstate()
    kind, key, pos, has_gauss, cached = np.random.get_state(legacy=True)
    return {
        "python": [version, list(internal), gauss],
        "numpy": [kind, key.tolist(), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state().tolist(),
    }


def _decoded(states: Any) -> tuple[Any, Any, torch.Tensor]:
    """The three generator states of :func:`random_states`, each checked by a generator
    of its kind (``ArgumentError`` on one that is not such a state)."""
    try:
        version, internal, gauss = states["python"]
        python = (int(version), tuple(int(v) for v in internal), gauss)
        kind, key, pos, has_gauss, cached = states["numpy"]
        key = np.asarray(key, dtype=np.uint32)
        numpy_state = (str(kind), key, int(pos), int(has_gauss), float(cached))
        torch_state = torch.tensor(states["torch"], dtype=torch.uint8)
        random.Random().setstate(python)
        np.random.RandomState().set_state(numpy_state)
        torch.Generator().set_state(torch_state)
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError, OverflowError) as exc:
        raise ArgumentError(f"not the random generators' states: {exc!r}") from exc
    return python, numpy_state, torch_state


def _apply(generators: tuple[Any, Any, torch.Tensor]) -> None:
    """Set the global generators to states :func:`_decoded` checked."""
    python, numpy_state, torch_state = generators
    random.setstate(python)
    np.random.set_state(numpy_state)
    torch.set_rng_state(torch_state)


def capture(model: BaseAlgorithm, eval_env: AssemblyEnv) -> dict[str, Any]:
    """Everything :func:`restore` needs, as JSON values (call between two rollouts)."""
    env = model.get_env()
    assert env is not None and model._last_episode_starts is not None
    return {
        "random": random_states(),
        "envs": env.env_method("episode_record"),
        # make_vec_env wraps every env in a Monitor: its rewards of the current episode
        "monitor_rewards": [[float(r) for r in rewards] for rewards in env.get_attr("rewards")],
        "episode_starts": [bool(s) for s in model._last_episode_starts],
        "eval_env": eval_env.episode_record(),
    }


def restore(model: BaseAlgorithm, eval_env: AssemblyEnv, data: dict[str, Any]) -> None:
    """Put the model's envs, the evaluation env and the generators where :func:`capture`
    found them. Every record is first replayed on ``eval_env`` (an env of the same
    arguments) in this process, so a record that does not fit is an ``ArgumentError``
    here, not a crashed env worker; the evaluation env's own record comes last."""
    env = model.get_env()
    assert env is not None
    if not isinstance(data, dict) or not set(KEYS) <= set(data):
        raise ArgumentError(f"not a rollout state: expected the keys {list(KEYS)}")
    generators = _decoded(data["random"])
    records, rewards, starts = data["envs"], data["monitor_rewards"], data["episode_starts"]
    n = env.num_envs
    if not all(isinstance(v, list) and len(v) == n for v in (records, rewards, starts)):
        raise ArgumentError(f"rollout state: envs, monitor_rewards and episode_starts of {n} envs")
    if not all(isinstance(s, bool) for s in starts):
        raise ArgumentError(f"rollout state: episode_starts not booleans: {starts!r}")
    try:
        rewards = [[float(r) for r in episode] for episode in rewards]
    except (TypeError, ValueError) as exc:
        raise ArgumentError(
            f"rollout state: monitor_rewards not lists of numbers: {exc!r}"
        ) from exc
    if not all(math.isfinite(r) for episode in rewards for r in episode):  # "NaN" floats
        raise ArgumentError("rollout state: monitor_rewards hold NaN or inf")
    for record in records:
        eval_env.restore_episode(record)
    eval_env.restore_episode(data["eval_env"])
    env.reset()  # the Monitors ask for one before their first step (consumes load's seeds)
    observations = [
        env.env_method("restore_episode", record, indices=[i])[0]
        for i, record in enumerate(records)
    ]
    for i, episode in enumerate(rewards):
        env.set_attr("rewards", episode, indices=[i])
    model._last_obs = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    model._last_episode_starts = np.asarray(starts, dtype=bool)
    _apply(generators)
