"""PPO training of the assembly policy (paper Sect. III-D), one run directory per run.

A :class:`TrainConfig` drives :func:`train`; it is saved as ``config.json`` in the run
directory, so :func:`train` on a loaded config repeats the run and ``resume`` continues
a killed one. A run directory holds::

    config.json        the TrainConfig
    metrics.csv        one row per periodic deterministic evaluation
    summary.json       first step / wall-clock second the policy assembled correctly, last
                       evaluation, total time (rewritten at every evaluation)
    environment.json   per start (train, then each resume): package versions, CPU and
                       its vector path, threads (see :mod:`assemblerl.provenance`)
    best_model.zip     the policy of the best evaluation so far
    final_model.zip    the policy at the end, the one metrics.csv's last row evaluated
                       (the same file as best_model.zip when that row is the best)
    checkpoints/       the latest periodic checkpoint, taken between two rollouts:
                       step_<n>.zip (the model), step_<n>.rollout.json (random
                       generators and where every env stands, see
                       :mod:`assemblerl.rollout_state`) and state.json naming both
    tb/                TensorBoard logs

Every file is written atomically (temporary file, then ``os.replace``).
"""

from __future__ import annotations

import csv
import dataclasses
import inspect
import json
import math
import numbers
import os
import signal
import threading
import time
import types
import typing
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sb3_contrib import MaskablePPO
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat
from stable_baselines3.common.utils import configure_logger
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from assemblerl import rollout_state
from assemblerl.env.assembly_env import AssemblyEnv, resolve_library
from assemblerl.errors import AssemblerlError, NoUpdateWarning, seed_problem
from assemblerl.evaluation import EpisodeResult, run_episode
from assemblerl.files import atomic_path, check_output_folder, hard_link
from assemblerl.furniture.procedural import DEFAULT_FURNITURE
from assemblerl.plugins import spec_basename
from assemblerl.policy import policy_kwargs
from assemblerl.provenance import environment_record
from assemblerl.reward.scoring import CacheStats

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
ENVIRONMENT_FILE = "environment.json"
BEST_MODEL = "best_model.zip"
FINAL_MODEL = "final_model.zip"
CHECKPOINTS = "checkpoints"
STATE_FILE = "state.json"
TB_LOG_NAME = "ppo"
"""SB3's ``tb_log_name``: TensorBoard logs go to ``tb/ppo_<n>`` of the run directory."""
METRIC_FIELDS = (
    "timesteps",
    "wall_time",
    "episode_reward",
    "episode_length",
    "sr_con",
    "sr_a",
    "label_sr_con",
    "cache_hit_rate",
)


class RunDirectoryError(AssemblerlError, ValueError):
    """A run directory (or a file in it) that cannot be read or resumed."""


class TrainingInterrupted(AssemblerlError):
    """Training stopped by Ctrl-C (SIGINT) between two steps. The run directory is what a
    killed run leaves (no final model or summary): ``resume`` continues it from its last
    checkpoint, at step :attr:`checkpoint` (None: no checkpoint yet, so training it again
    starts over)."""

    def __init__(self, run_dir: Path, timesteps: int, checkpoint: int | None) -> None:
        self.run_dir, self.timesteps, self.checkpoint = run_dir, timesteps, checkpoint
        if checkpoint is None:
            then = "no checkpoint yet: the same command starts it again"
        else:
            then = f"`assemblerl train --resume {run_dir}` continues from step {checkpoint}"
        super().__init__(f"interrupted at step {timesteps} of {run_dir}; {then}")


class TrainConfigError(AssemblerlError, ValueError):
    """A :class:`TrainConfig` field of the wrong type or out of range (names the field)."""


_AT_LEAST_ONE = (
    "steps",
    "n_envs",
    "eval_every",
    "checkpoint_every",
    "n_steps",
    "n_epochs",
    "hidden",
    "eval_episodes",
    "torch_threads",
)
"""Integer fields that must be >= 1."""


MAX_TORCH_THREADS = 1024
"""More torch threads than any machine has cores (100000 failed allocating them)."""

FLOAT32_MAX = float(np.finfo(np.float32).max)

_ENV_FIELDS = {
    "furniture": "furniture",
    "reward": "reward",
    "library": "library",
    "registration": "registration",
    "encoder": "encoder",
    "encoder_weights": "encoder_weights",
    "n_points": "n_points",
    "n_th": "n_th",
    "max_steps": "max_steps",
    "scatter": "scatter",
    "pose_seed": "seed",
}
"""AssemblyEnv arguments a :class:`TrainConfig` sets from its own fields (argument:
field)."""

_NOT_JSON = {
    "preset": "the preset's fields as n_points, n_th, max_steps or env_kwargs d_th",
    "scatter_config": "the scatter settings in Python (AssemblyEnv(scatter_config=...))",
}
"""AssemblyEnv arguments that take objects, with what to do instead."""


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved as ``config.json``)."""

    furniture: str = DEFAULT_FURNITURE
    """Furniture name (short paper names such as ``lack`` work with a library)."""
    reward: str = "assemblerl"
    """Reward name, or ``MODULE:NAME`` of one's own (see :mod:`assemblerl.plugins`)."""
    library: str | None = None
    """Folder of IKEA XMLs; None: the ``ASSEMBLERL_LIBRARY`` variable, else procedural
    (:func:`train` and :func:`~assemblerl.experiments.run_grid` put the variable's folder
    in the config they save: see :func:`with_library`)."""
    steps: int = 4000
    """Environment steps to train for (over all vectorised envs)."""
    seed: int = 0
    """Seed of the initial part poses, the policy initialisation and PPO's sampling."""
    masked: bool = False
    """sb3-contrib MaskablePPO with the env's action masks instead of PPO."""
    n_envs: int = 1
    """Vectorised environments (subprocesses when > 1)."""
    registration: str = "robust"
    """``robust`` or ``official`` (see :mod:`assemblerl.reward.scoring`)."""
    encoder: str = "pointnet2"
    """Part encoder: ``pointnet2``, ``descriptor`` or ``MODULE:NAME`` of one's own."""
    encoder_weights: str | None = None
    """PointNet++ state dict (PyG example layout); None: the weights shipped with the
    package."""
    n_points: int | None = None
    """Points per cloud; None: the furniture's preset."""
    n_th: int | None = None
    """Incorrectness threshold; None: the furniture's preset."""
    max_steps: int | None = None
    """Steps per episode; None: the preset (10 in the paper)."""
    scatter: str = "fixed"
    """``fixed``: initial poses drawn once from ``seed`` (the paper); ``episode``: anew."""
    learning_rate: float = 3e-4
    n_steps: int = 128
    """PPO rollout length per environment."""
    batch_size: int = 64
    n_epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.01
    hidden: int = 256
    """Width of the GCN layers and of the two MLP hidden layers (the paper's 256)."""
    eval_every: int = 256
    """Environment steps between deterministic evaluations."""
    eval_episodes: int = 1
    """Deterministic episodes per evaluation (1 suffices with fixed initial poses)."""
    checkpoint_every: int = 1024
    """Environment steps between checkpoints (resume points)."""
    stop_when_solved: bool = False
    """Stop at the first evaluation that assembles the furniture correctly."""
    torch_threads: int = 1
    """torch intra-op threads (1 is fastest on a 2-core machine running envs)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Further :class:`~assemblerl.env.AssemblyEnv` arguments."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            setattr(self, f.name, _checked(f.name, getattr(self, f.name), hints[f.name]))
        low = [name for name in _AT_LEAST_ONE if getattr(self, name) < 1]
        if low:
            raise TrainConfigError(
                "must be >= 1: " + ", ".join(f"{n}={getattr(self, n)!r}" for n in low)
            )
        # PPO's own asserts, said with the field names: advantages are normalised per
        # minibatch, so a batch (and the rollout) needs at least two samples
        if self.batch_size < 2 or self.n_steps * self.n_envs < 2:
            raise TrainConfigError(
                f"batch_size ({self.batch_size}) and n_steps * n_envs "
                f"({self.n_steps * self.n_envs}) must be >= 2"
            )
        if self.n_points is not None and self.n_points < 1:
            raise TrainConfigError(f"n_points must be >= 1 (or unset), got {self.n_points}")
        problem = seed_problem("seed", self.seed)
        if problem:  # before anything is written (numpy and Gymnasium refuse it later)
            raise TrainConfigError(problem)
        bounds = {
            "learning_rate": self.learning_rate > 0,
            "gamma": 0 < self.gamma <= 1,
            "gae_lambda": 0 <= self.gae_lambda <= 1,
            "clip_range": self.clip_range > 0,
            "torch_threads": self.torch_threads <= MAX_TORCH_THREADS,
        }
        # PPO computes in float32: a larger number overflows mid-run (clip_range=1e308)
        big = [name for name, hint in hints.items() if hint is float]
        bounds.update(
            {n: bounds.get(n, True) and abs(getattr(self, n)) <= FLOAT32_MAX for n in big}
        )
        bad = [name for name, ok in bounds.items() if not ok]
        if bad:
            raise TrainConfigError(
                "out of range: "
                + ", ".join(f"{n}={getattr(self, n)!r}" for n in bad)
                + " (learning_rate and clip_range > 0, gamma in (0, 1], gae_lambda in [0, 1], "
                + f"torch_threads <= {MAX_TORCH_THREADS}, numbers within float32's "
                + f"{FLOAT32_MAX:.3g})"
            )
        accepted = set(inspect.signature(AssemblyEnv.__init__).parameters) - {"self"}
        unknown = sorted(set(self.env_kwargs) - accepted)
        if unknown:
            raise TrainConfigError(
                f"env_kwargs: unknown AssemblyEnv arguments {unknown}; valid: "
                f"{sorted(accepted - set(_ENV_FIELDS) - set(_NOT_JSON))}"
            )
        # env_kwargs would silently replace the config's own fields (the run's name and
        # the grid's cells are made from those), and objects cannot be a JSON config
        taken = sorted(set(self.env_kwargs) & set(_ENV_FIELDS))
        if taken:
            fields = ", ".join(f"{k} (the field {_ENV_FIELDS[k]!r})" for k in taken)
            raise TrainConfigError(f"env_kwargs: set {fields} as config fields, not env_kwargs")
        objects = sorted(set(self.env_kwargs) & set(_NOT_JSON))
        if objects:
            raise TrainConfigError(
                f"env_kwargs: {objects} take Python objects, not JSON values; set "
                + "; ".join(_NOT_JSON[k] for k in objects)
            )
        for key, value in self.env_kwargs.items():
            # config.json must give this config back (a resume compares the two): not
            # numpy numbers (json cannot write them), tuples (read back as lists), NaN
            try:
                same = json.loads(json.dumps(value, allow_nan=False)) == value
            except (TypeError, ValueError):
                same = False
            if not same:
                raise TrainConfigError(
                    f"env_kwargs[{key!r}]: {value!r} is not a JSON value (config.json "
                    "holds the config: numbers, strings, booleans, None, lists and dicts "
                    "with string keys)"
                )

    @property
    def algorithm(self) -> str:
        return "maskable_ppo" if self.masked else "ppo"

    def env_arguments(self) -> dict[str, Any]:
        """Keyword arguments of every :class:`AssemblyEnv` of the run."""
        own = {argument: getattr(self, name) for argument, name in _ENV_FIELDS.items()}
        return {**own, **self.env_kwargs}  # disjoint: checked in __post_init__

    def run_name(self) -> str:
        """``{furniture}__{reward}__{algorithm}__s{seed}`` (CleanRL style, without time;
        a ``MODULE:NAME`` reward gives its ``NAME``: a path must not hold a colon, which
        TensorBoard's ``--logdir`` reads as ``NAME:PATH``)."""
        reward = spec_basename(self.reward, "reward")
        return f"{Path(self.furniture).stem}__{reward}__{self.algorithm}__s{self.seed}"

    def save(self, path: Path) -> None:
        atomic_write_text(path, json.dumps(asdict(self), indent=2, sort_keys=True) + "\n")

    def with_overrides(self, pairs: Sequence[str]) -> TrainConfig:
        """A copy with fields set from ``KEY=VALUE`` strings (the CLI's ``--set``); a
        value is read as JSON (``1e-3``, ``0``, ``true``, ``{"a": 1}``), else kept as text.
        ``ValueError`` names a malformed pair or an unknown field and lists the valid ones."""
        known = {f.name for f in dataclasses.fields(self)}
        changes: dict[str, Any] = {}
        for pair in pairs:
            key, sep, text = pair.partition("=")
            key = key.strip().replace("-", "_")
            if not sep or not key:
                raise ValueError(f"--set expects KEY=VALUE, got {pair!r}")
            if key not in known:
                raise ValueError(f"unknown config field {key!r}; valid: {sorted(known)}")
            try:
                changes[key] = json.loads(text)
            except json.JSONDecodeError:
                changes[key] = text
        return dataclasses.replace(self, **changes)

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        data = read_json(path, "the run's config")
        if not isinstance(data, dict):
            raise RunDirectoryError(f"{path}: a config must be a JSON object, got {data!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise RunDirectoryError(f"{path}: unknown config fields {unknown}")
        try:
            return cls(**data)
        except TrainConfigError as exc:
            raise RunDirectoryError(f"{path}: {exc}") from exc


def _checked(name: str, value: Any, hint: Any) -> Any:
    """``value`` of field ``name`` if it has the field's type (ints are taken for floats,
    numpy scalars for Python ones), else :class:`TrainConfigError`."""
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        hint = next(a for a in options if a is not type(None))
    origin = typing.get_origin(hint) or hint
    if origin is bool and isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (bool, np.bool_)):
        pass  # a bool is not a number here
    elif origin is int and isinstance(value, numbers.Integral):
        return int(value)
    elif origin is float and isinstance(value, numbers.Real) and math.isfinite(value):
        return float(value)
    elif origin is str and isinstance(value, str):
        return value
    elif origin is dict and isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return value
    expected = {bool: "true or false", int: "an integer", float: "a finite number"}.get(
        origin, getattr(origin, "__name__", str(origin))
    )
    raise TrainConfigError(f"config field {name!r} must be {expected}, got {value!r}")


def read_json(path: Path, what: str) -> Any:
    """The JSON in ``path``; :class:`RunDirectoryError` naming the file and ``what`` it
    should hold when it is missing, unreadable, not UTF-8 or not JSON."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunDirectoryError(f"{path}: cannot read {what}: {exc}") from exc


# --------------------------------------------------------------------------- files


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def save_model(model: BaseAlgorithm, path: Path) -> None:
    """``model.save`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        model.save(tmp)


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    """Rows of ``metrics.csv`` as floats (empty if there is none yet);
    :class:`RunDirectoryError` names the file when a row is not a row of numbers in
    :data:`METRIC_FIELDS`."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    try:
        with path.open(encoding="utf-8", newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None:  # an empty file: no evaluation yet
                return []
            missing = sorted(set(METRIC_FIELDS) - set(reader.fieldnames))
            if missing:  # a header without rows would otherwise read as no rows
                raise KeyError(f"no column(s) {missing} in the header {reader.fieldnames}")
            rows = [{k: float(row[k]) for k in METRIC_FIELDS} for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error, KeyError, TypeError, ValueError) as exc:
        raise RunDirectoryError(f"{path}: not a metrics file of {METRIC_FIELDS}: {exc!r}") from exc
    return rows


def _write_metrics(run_dir: Path, rows: list[dict[str, float]]) -> None:
    lines = [",".join(METRIC_FIELDS)]
    lines += [",".join(_fmt(row[k]) for k in METRIC_FIELDS) for row in rows]
    atomic_write_text(Path(run_dir) / METRICS_FILE, "\n".join(lines) + "\n")


def _fmt(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.6g}"


# --------------------------------------------------------------------------- building


def make_env_fn(config: TrainConfig, worker: bool = False) -> Callable[[], AssemblyEnv]:
    """A factory of the run's environments; ``worker``: for a subprocess of
    ``n_envs > 1``, which then ignores Ctrl-C. The terminal sends it to every process of
    the group, and SB3's worker quits on it, so the main process's next step would fail;
    the main process stops training itself instead (:func:`_stop_on_sigint`)."""
    kwargs = config.env_arguments()
    if not worker:
        return lambda: AssemblyEnv(**kwargs)

    def in_worker() -> AssemblyEnv:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        return AssemblyEnv(**kwargs)

    return in_worker


def make_model(config: TrainConfig, env: Any, run_dir: Path) -> BaseAlgorithm:
    algo = MaskablePPO if config.masked else PPO
    return algo(
        "MultiInputPolicy",
        env,
        learning_rate=config.learning_rate,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        policy_kwargs=policy_kwargs(hidden=config.hidden, net_arch=(config.hidden,) * 2),
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu",
        verbose=0,
    )


def load_model(path: Path, env: Any = None, masked: bool | None = None) -> BaseAlgorithm:
    """Load a saved policy; :class:`RunDirectoryError` names a missing or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise RunDirectoryError(f"{path}: no such model file")
    algos = [MaskablePPO, PPO] if masked is None else [MaskablePPO if masked else PPO]
    errors = []
    for algo in algos:
        try:
            return algo.load(path, env=env, device="cpu")
        except Exception as exc:  # SB3 raises many kinds on a bad zip
            errors.append(f"{algo.__name__}: {exc}")
    raise RunDirectoryError(f"{path}: not a loadable model ({'; '.join(errors)})")


def check_policy_fits(policy: BaseAlgorithm, env: AssemblyEnv, path: Path) -> None:
    """:class:`RunDirectoryError` naming the model file when its policy was made for
    other observation or action shapes than ``env``'s (a model of another run, or a
    config edited after training), instead of the policy's own shape error mid-episode."""

    def shapes(space: Any) -> Any:
        inner = getattr(space, "spaces", None)
        if inner is not None:
            return {k: shapes(v) for k, v in inner.items()}
        return getattr(space, "n", None) or space.shape

    theirs = shapes(policy.observation_space), shapes(policy.action_space)
    ours = shapes(env.observation_space), shapes(env.action_space)
    if theirs != ours:
        raise RunDirectoryError(
            f"{path}: the policy takes observations {theirs[0]} and {theirs[1]} actions, but "
            f"the run's config builds {ours[0]} and {ours[1]} ({env.furniture.name}): the "
            "model is not this run's, or config.json changed after training"
        )


@contextmanager
def one_thread_per_worker() -> Iterator[None]:
    """Worker processes started within inherit ``OMP_NUM_THREADS=1`` unless the user set
    it: the KD-tree queries (pykdtree, OpenMP) of n workers on n cores would otherwise run
    n x cores spinning threads. Used for the grid's workers and for ``n_envs > 1``; the
    KD-tree's answers do not depend on it; Ray does the same for its tasks."""
    if "OMP_NUM_THREADS" in os.environ:
        yield
        return
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        del os.environ["OMP_NUM_THREADS"]


def _vec_env(config: TrainConfig) -> Any:
    parallel = config.n_envs > 1
    # spawn: every worker takes the environment of the moment it starts (a forkserver
    # would pass on the one of its own start), as the grid's workers do
    with one_thread_per_worker() if parallel else nullcontext():
        return make_vec_env(
            make_env_fn(config, worker=parallel),
            n_envs=config.n_envs,
            seed=config.seed,
            vec_env_cls=SubprocVecEnv if parallel else DummyVecEnv,
            vec_env_kwargs={"start_method": "spawn"} if parallel else None,
        )


# --------------------------------------------------------------------------- callback


class EvaluationCallback(BaseCallback):
    """Periodic deterministic evaluation, metrics, best model, checkpoints, early stop."""

    def __init__(
        self,
        config: TrainConfig,
        run_dir: Path,
        state: dict[str, Any],
        eval_env: AssemblyEnv | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.run_dir = run_dir
        self.state = state
        self.eval_env = eval_env if eval_env is not None else make_env_fn(config)()
        self.eval_env.reset(seed=config.seed)
        self.rows = [r for r in read_metrics(run_dir) if r["timesteps"] <= state["timesteps"]]
        self.started = time.perf_counter()
        self._next_eval = state.get("next_eval", state["timesteps"] + config.eval_every)
        self._next_ckpt = self._checkpoint_after(state["timesteps"])

    def _checkpoint_after(self, steps: int) -> int:
        every = self.config.checkpoint_every
        return (steps // every + 1) * every

    def elapsed(self) -> float:
        return self.state["wall_time"] + time.perf_counter() - self.started

    interrupted = False
    """Set by Ctrl-C (:func:`_stop_on_sigint`): stop after the current step."""

    best_is_last = False
    """Whether this process's last evaluation saved ``best_model.zip``."""

    def _on_step(self) -> bool:
        if self.interrupted:
            return False
        steps = self.num_timesteps
        keep_going = True
        if steps >= self._next_eval:
            self._next_eval += self.config.eval_every
            keep_going = self.evaluate()
        # the run ends at its last step, before PPO's update on this rollout: SB3's learn()
        # would end with one that no evaluation sees, and run on to the rollout's end. So
        # a run makes ceil(steps / (n_steps * n_envs)) - 1 updates (train() warns at 0)
        return keep_going and steps < self.config.steps

    def _on_rollout_start(self) -> None:
        # between two rollouts (the last one's update done, no step of the next taken):
        # no partial rollout to keep, so the run can resume exactly from here
        if self.num_timesteps >= self._next_ckpt:
            self._next_ckpt = self._checkpoint_after(self.num_timesteps)
            self.checkpoint()

    def evaluate(self) -> bool:
        results = [
            run_episode(self.model, self.eval_env, deterministic=True)
            for _ in range(self.config.eval_episodes)
        ]
        row = _row(results, self.num_timesteps, self.elapsed(), self.training_hit_rate())
        self.rows.append(row)
        _write_metrics(self.run_dir, self.rows)
        for key in ("episode_reward", "sr_con", "sr_a"):
            self.logger.record(f"eval/{key}", row[key])
        best = self.state.get("best")
        score = (row["sr_a"], row["sr_con"], row["episode_reward"])
        self.best_is_last = best is None or score > tuple(best)
        if self.best_is_last:
            self.state["best"] = list(score)
            save_model(self.model, self.run_dir / BEST_MODEL)
        if row["sr_a"] >= 1.0 and self.state.get("first_solved_step") is None:
            self.state["first_solved_step"] = int(row["timesteps"])
            self.state["first_solved_seconds"] = row["wall_time"]
        self.write_summary(row)
        return not (self.config.stop_when_solved and row["sr_a"] >= 1.0)

    def training_hit_rate(self) -> float:
        """The score cache's hit rate over the training envs' steps so far in this
        process (not the evaluation env's: its deterministic episodes repeat states)."""
        stats = self.training_env.env_method("cache_stats")
        return CacheStats(sum(s["hits"] for s in stats), sum(s["misses"] for s in stats)).hit_rate

    def checkpoint(self) -> None:
        folder = self.run_dir / CHECKPOINTS
        path = folder / f"step_{self.num_timesteps}.zip"
        save_model(self.model, path)
        rollout = folder / f"step_{self.num_timesteps}.rollout.json"
        atomic_write_text(rollout, json.dumps(rollout_state.capture(self.model, self.eval_env)))
        state = {
            **self.state,
            "timesteps": self.num_timesteps,
            "wall_time": self.elapsed(),
            "next_eval": self._next_eval,
            "model": path.name,
            "rollout": rollout.name,
        }
        atomic_write_text(folder / STATE_FILE, json.dumps(state))  # the commit point
        for old in folder.glob("step_*"):
            if old not in (path, rollout):
                old.unlink()

    def write_summary(self, last: dict[str, float] | None = None) -> None:
        summary = {
            "run": self.run_dir.name,
            "furniture": self.eval_env.furniture.name,
            "n_parts": self.eval_env.furniture.n_parts,
            "timesteps": self.num_timesteps,
            "wall_time": self.elapsed(),
            "first_solved_step": self.state.get("first_solved_step"),
            "first_solved_seconds": self.state.get("first_solved_seconds"),
            "last_evaluation": last or (self.rows[-1] if self.rows else None),
        }
        atomic_write_text(self.run_dir / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")


def record_environment(run_dir: Path) -> None:
    """Append this process's :func:`~assemblerl.provenance.environment_record` to the
    run's ``environment.json`` (a list, one record per start of the run)."""
    path = Path(run_dir) / ENVIRONMENT_FILE
    records = read_json(path, "the run's environment record") if path.exists() else []
    if not isinstance(records, list):
        raise RunDirectoryError(f"{path}: not a list of environment records")
    records.append(environment_record())
    atomic_write_text(path, json.dumps(records, indent=2) + "\n")


def _row(results: list[EpisodeResult], steps: int, seconds: float, hit_rate: float) -> dict:
    return {
        "timesteps": steps,
        "wall_time": seconds,
        "episode_reward": float(np.mean([r.total_reward for r in results])),
        "episode_length": float(np.mean([r.length for r in results])),
        "sr_con": float(np.mean([r.sr_con for r in results])),
        "sr_a": float(np.mean([r.sr_a for r in results])),
        "label_sr_con": float(np.mean([r.label_sr_con for r in results])),
        "cache_hit_rate": hit_rate,
    }


# --------------------------------------------------------------------------- entry points


def config_difference(saved: TrainConfig, config: TrainConfig) -> list[str]:
    """The names of the fields in which two configs differ."""
    names = [f.name for f in dataclasses.fields(config)]
    return [name for name in names if getattr(saved, name) != getattr(config, name)]


SUMMARY_KEYS = (
    "timesteps",
    "wall_time",
    "first_solved_step",
    "first_solved_seconds",
    "last_evaluation",
)
"""What a finished run's ``summary.json`` holds (it is rewritten whole at every
evaluation, so a file without them was not written by a run)."""


def run_finished(run_dir: Path, steps: int) -> bool:
    """The run in ``run_dir`` wrote its final model and its summary counts at least
    ``steps`` steps (or it stopped early because it solved the furniture)."""
    summary = Path(run_dir) / SUMMARY_FILE
    if not (Path(run_dir) / FINAL_MODEL).is_file() or not summary.is_file():
        return False
    try:
        data = read_json(summary, "the run's summary")
    except RunDirectoryError:
        return False
    if not isinstance(data, dict) or not set(SUMMARY_KEYS) <= set(data):
        return False
    done = data.get("timesteps", 0)
    counted = isinstance(done, (int, float)) and not isinstance(done, bool)
    return (counted and done >= steps) or data.get("first_solved_step") is not None


def warn_if_no_update(config: TrainConfig, who: str, stacklevel: int = 2) -> None:
    """:class:`NoUpdateWarning` when ``config``'s steps fit in one rollout (``who``:
    ``"this run makes"`` or ``"every cell makes"``)."""
    rollout = config.n_steps * config.n_envs
    if config.steps <= rollout:
        warnings.warn(
            f"steps={config.steps} fit in one rollout (n_steps * n_envs = {rollout}): PPO "
            "updates the policy after a full rollout and a run ends at its last step, "
            f"before that update, so {who} no update and its final model is the initial "
            "policy; give more steps or a smaller n_steps",
            NoUpdateWarning,
            stacklevel=stacklevel,
        )


def with_library(config: TrainConfig) -> TrainConfig:
    """``config`` with the folder of the ``ASSEMBLERL_LIBRARY`` variable as its library
    when it has none and the variable is set: the saved config then names the furniture
    files trained on, so a resume, a repeated grid or a Ray worker elsewhere reads the
    same folder (or is refused as another config), not what the variable says there."""
    library = resolve_library(config.library)
    return config if library == config.library else dataclasses.replace(config, library=library)


def train(
    config: TrainConfig,
    out: str | os.PathLike[str] = "runs",
    run_dir: Path | None = None,
    progress_bar: bool = True,
) -> Path:
    """Train a policy; returns the run directory (``out/<config.run_name()>`` unless
    ``run_dir`` is given).

    Nothing is written before every environment argument has been checked (the
    evaluation environment is built first), so a bad config leaves no run directory.
    A run directory holding a run of the same config is continued: left as it is when
    finished, resumed from its checkpoint if it has one, else started again. One holding
    another config, or a folder that is not a run directory, is a
    :class:`RunDirectoryError` (the run name leaves out most fields, so two configs can
    share a name: give them different ``out`` folders)."""
    config = with_library(config)
    run_dir = Path(run_dir) if run_dir is not None else Path(out) / config.run_name()
    check_output_folder(run_dir)  # OutputPathError if it or a parent is a file
    if (run_dir / CONFIG_FILE).exists():
        saved = TrainConfig.load(run_dir / CONFIG_FILE)
        if saved != config:
            differ = config_difference(saved, config)
            raise RunDirectoryError(
                f"{run_dir}: holds a run of another config (differs in {differ}); "
                "train into another folder, or resume that run as it is configured"
            )
        if run_finished(run_dir, config.steps):
            return run_dir
        if (run_dir / CHECKPOINTS / STATE_FILE).exists():
            return resume(run_dir, progress_bar=progress_bar)
    elif run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise RunDirectoryError(
            f"{run_dir}: exists and is not a run directory (no {CONFIG_FILE}); "
            "train into another folder"
        )
    eval_env = make_env_fn(config)()  # raises on any bad environment argument
    warn_if_no_update(config, "this run makes", stacklevel=3)
    run_dir.mkdir(parents=True, exist_ok=True)
    config.save(run_dir / CONFIG_FILE)
    state = {"timesteps": 0, "wall_time": 0.0}
    return _learn(config, run_dir, state, None, progress_bar, eval_env)


def resume(run_dir: str | os.PathLike[str], progress_bar: bool = True) -> Path:
    """Continue a run from its latest checkpoint up to its configured steps (a finished
    run is left as it is)."""
    run_dir = Path(run_dir)
    config = TrainConfig.load(run_dir / CONFIG_FILE)
    if run_finished(run_dir, config.steps):
        return run_dir
    state_file = run_dir / CHECKPOINTS / STATE_FILE
    if not state_file.exists():
        raise RunDirectoryError(f"{run_dir}: no checkpoint to resume from ({state_file})")
    state = read_json(state_file, "the checkpoint state")
    if not (
        isinstance(state, dict)
        and isinstance(state.get("model"), str)
        and _is_count(state.get("timesteps"))
        and isinstance(state.get("wall_time"), (int, float))
        and _is_score(state.get("best"))
        and isinstance(state.get("rollout", ""), str)
        and _is_count(state.get("next_eval", 0))
    ):
        raise RunDirectoryError(
            f"{state_file}: not a checkpoint state (a JSON object with 'model', "
            f"'timesteps', 'wall_time' and optionally 'best', a list of numbers, "
            f"'rollout', a file name, and 'next_eval', a step): {str(state)[:200]}"
        )
    for key in ("model", "rollout"):  # names of files in the checkpoints folder
        name = state.get(key)
        if name is not None and (Path(name).name != name or name in ("", ".", "..")):
            raise RunDirectoryError(
                f"{state_file}: {key!r} must name a file in {CHECKPOINTS}/, got {name!r}"
            )
    if not (math.isfinite(state["wall_time"]) and state["wall_time"] >= 0):
        raise RunDirectoryError(
            f"{state_file}: 'wall_time' must be a number of seconds >= 0, got {state['wall_time']}"
        )
    if (run_dir / "tb").exists() and not (run_dir / "tb").is_dir():
        raise RunDirectoryError(f"{run_dir / 'tb'}: TensorBoard's folder is a file")
    if state["timesteps"] >= config.eval_every and not (run_dir / METRICS_FILE).is_file():
        raise RunDirectoryError(
            f"{run_dir / METRICS_FILE}: missing, so the rows up to the checkpoint at step "
            f"{state['timesteps']} would be lost; put it back (or train anew elsewhere)"
        )
    checkpoint = run_dir / CHECKPOINTS / state["model"]
    # built first, as train() does: a bad argument (e.g. a MODULE:NAME reward whose
    # module is not importable here) is one clear error, not tracebacks of env workers
    eval_env = make_env_fn(config)()
    return _learn(config, run_dir, state, checkpoint, progress_bar, eval_env)


def _resumed_logger(model: BaseAlgorithm, timesteps: int) -> Logger:
    """The logger ``learn()`` would set up to continue a run (the same ``tb/ppo_<n>``
    folder), whose TensorBoard writer hides what the killed run logged after its
    checkpoint at ``timesteps``: torch's ``SummaryWriter(purge_step=...)`` marks a restart
    there, and TensorBoard drops the earlier events at or after that step (SB3 has no
    option for it, so its writer is swapped). The logs of ``timesteps`` itself were
    written before the checkpoint was taken, so they stay."""
    from torch.utils.tensorboard import SummaryWriter

    def events_files() -> set[Path]:
        return set(Path(model.tensorboard_log).glob(f"{TB_LOG_NAME}_*/events.out.tfevents.*"))

    earlier = events_files()
    logger = configure_logger(model.verbose, model.tensorboard_log, TB_LOG_NAME, False)
    for output in logger.output_formats:
        if isinstance(output, TensorBoardOutputFormat):
            folder = output.writer.log_dir
            output.writer.close()
            for header_only in events_files() - earlier:  # what the closed writer made
                header_only.unlink()
            output.writer = SummaryWriter(log_dir=folder, purge_step=timesteps + 1)
    return logger


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_score(best: object) -> bool:
    if best is None:
        return True
    return (  # (sr_a, sr_con, episode reward), as EvaluationCallback.evaluate keeps it
        isinstance(best, list)
        and len(best) == 3
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in best)
        and all(math.isfinite(v) for v in best)
    )


def _restore_rollout(
    model: BaseAlgorithm, eval_env: AssemblyEnv, run_dir: Path, state: dict[str, Any]
) -> None:
    """Put the envs and generators back where the checkpoint found them, so the run goes
    on as it would have uninterrupted. A checkpoint written before rollout states were
    kept (no ``rollout`` in its state) resumes from fresh episodes, with a warning."""
    if "rollout" not in state:
        warnings.warn(
            f"{run_dir / CHECKPOINTS / STATE_FILE}: a checkpoint without a rollout state "
            "(written by an older assemblerl): the run resumes from fresh episodes and "
            "reseeded generators, not as it would have gone on",
            stacklevel=3,
        )
        return
    path = run_dir / CHECKPOINTS / state["rollout"]
    if not path.is_file():
        raise RunDirectoryError(f"{path}: the checkpoint's rollout state is missing")
    data = read_json(path, "the checkpoint's rollout state")
    try:
        rollout_state.restore(model, eval_env, data)
    except AssemblerlError as exc:  # ArgumentError, InvalidActionError: a record that misfits
        raise RunDirectoryError(f"{path}: does not fit this run: {exc}") from exc


_SIGINT_SEEN = threading.Event()
"""Set by :func:`defer_sigint`'s handler: this process got Ctrl-C outside training."""


def defer_sigint() -> None:
    """Make Ctrl-C in this process a note instead of a KeyboardInterrupt (the grid's
    worker processes: a worker waiting for its next cell would die with a traceback):
    training that is under way stops after its current step, training that starts
    later stops after its first (see :func:`_stop_on_sigint`). A worker of a grid started
    with Ctrl-C ignored inherits that and keeps it."""
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, lambda signum, frame: _SIGINT_SEEN.set())


@contextmanager
def _stop_on_sigint(callback: EvaluationCallback) -> Iterator[None]:
    """The first Ctrl-C asks ``callback`` to stop training after the current step (SB3's
    ``learn()`` returns when a callback returns False), rather than a KeyboardInterrupt
    wherever Python happens to be (inside numba's compiled ICP it surfaces as a
    SystemError with a long traceback); a second Ctrl-C does what it did before (a
    KeyboardInterrupt, or in a grid worker nothing). Only in the main thread, the one
    place Python lets a signal handler be set, and not in a process started with Ctrl-C
    ignored (``nohup assemblerl train ... &`` from a script): it keeps ignoring it, as
    Python itself does."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: Any) -> None:
        callback.interrupted = True
        signal.signal(signal.SIGINT, previous)

    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN:
        yield
        return
    if _SIGINT_SEEN.is_set():  # Ctrl-C came while this (deferring) process set up
        callback.interrupted = True
    if previous is None:  # set outside Python: put Python's own back afterwards
        previous = signal.default_int_handler
    signal.signal(signal.SIGINT, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _learn(
    config: TrainConfig,
    run_dir: Path,
    state: dict[str, Any],
    checkpoint: Path | None,
    progress_bar: bool,
    eval_env: AssemblyEnv | None = None,
) -> Path:
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    env = _vec_env(config)
    model: BaseAlgorithm | None = None
    try:
        if checkpoint is None:
            model = make_model(config, env, run_dir)
        else:
            model = load_model(checkpoint, env=env, masked=config.masked)
            if model.num_timesteps != state["timesteps"]:
                raise RunDirectoryError(
                    f"{run_dir / CHECKPOINTS / STATE_FILE}: 'timesteps' is "
                    f"{state['timesteps']}, but its model {checkpoint.name} was saved at step "
                    f"{model.num_timesteps}"
                )
            model.tensorboard_log = str(run_dir / "tb")
        callback = EvaluationCallback(config, run_dir, state, eval_env)
        if checkpoint is not None:
            _restore_rollout(model, callback.eval_env, run_dir, state)
        record_environment(run_dir)  # once everything this start needs is built
        remaining = config.steps - state["timesteps"]
        if remaining > 0:
            if checkpoint is not None:
                # after the restore's checks, so a bad rollout file leaves the run
                # untouched, and only when there is something left to log
                model.set_logger(_resumed_logger(model, state["timesteps"]))
            with _stop_on_sigint(callback):
                model.learn(
                    total_timesteps=remaining,
                    callback=callback,
                    reset_num_timesteps=checkpoint is None,
                    tb_log_name=TB_LOG_NAME,
                    progress_bar=progress_bar,
                )
            if callback.interrupted:
                saved = run_dir / CHECKPOINTS / STATE_FILE
                at = read_json(saved, "the checkpoint")["timesteps"] if saved.exists() else None
                raise TrainingInterrupted(run_dir, model.num_timesteps, at)
        else:
            # killed after a checkpoint at its last step (its steps lowered to it):
            # finish without learning (a logger that writes nothing, which learn() would
            # have set up), and without the killed run's rows after the checkpoint
            model.set_logger(Logger(folder=None, output_formats=[]))
            callback.init_callback(model)
            callback.num_timesteps = model.num_timesteps
            _write_metrics(run_dir, callback.rows)
        if not callback.rows or callback.rows[-1]["timesteps"] < model.num_timesteps:
            callback.evaluate()
        # what the last iteration recorded (its evaluation, the update before it): learn()
        # writes the logs only at the end of a whole rollout
        model.dump_logs()
        # the last row evaluated the final policy (the run stops at its last step): when
        # that row is the best, best_model.zip holds it already (126 MB for Liden)
        best = run_dir / BEST_MODEL
        if not (callback.best_is_last and hard_link(best, run_dir / FINAL_MODEL)):
            save_model(model, run_dir / FINAL_MODEL)
        callback.write_summary()
    finally:
        # SB3 never closes its logger: a TensorBoard writer (and its thread) per run
        # would stay open in this process, one more per cell of a grid run in-process
        logger = getattr(model, "_logger", None)
        if logger is not None:
            logger.close()
        env.close()
        torch.set_num_threads(threads)
    return run_dir
