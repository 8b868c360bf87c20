"""PPO training of the assembly policy (paper Sect. III-D), one run directory per run.

A :class:`TrainConfig` drives :func:`train`; it is saved as ``config.json`` in the run
directory, so :func:`train` on a loaded config repeats the run and ``resume`` continues
a killed one. A run directory holds::

    config.json        the TrainConfig
    metrics.csv        one row per periodic deterministic evaluation
    summary.json       first step / wall-clock second the policy assembled correctly, last
                       evaluation, total time (rewritten at every evaluation)
    best_model.zip     the policy of the best evaluation so far
    final_model.zip    the policy at the end
    checkpoints/       step_<n>.zip + state.json of the latest periodic checkpoint
    tb/                TensorBoard logs

Every file is written atomically (temporary file, then ``os.replace``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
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
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.errors import AssemblerlError
from assemblerl.evaluation import EpisodeResult, run_episode
from assemblerl.furniture.procedural import DEFAULT_FURNITURE
from assemblerl.policy import policy_kwargs

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
SUMMARY_FILE = "summary.json"
BEST_MODEL = "best_model.zip"
FINAL_MODEL = "final_model.zip"
CHECKPOINTS = "checkpoints"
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


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved as ``config.json``)."""

    furniture: str = DEFAULT_FURNITURE
    """Furniture name (short paper names such as ``lack`` work with a library)."""
    reward: str = "assemblerl"
    """Reward name (see :mod:`assemblerl.reward`)."""
    library: str | None = None
    """Folder of IKEA XMLs; None: the ``ASSEMBLERL_LIBRARY`` variable, else procedural."""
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
    """Part encoder: ``pointnet2`` or ``descriptor``."""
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
        if self.steps < 1 or self.n_envs < 1 or self.eval_every < 1 or self.checkpoint_every < 1:
            raise ValueError(f"steps, n_envs, eval_every and checkpoint_every must be >= 1: {self}")

    @property
    def algorithm(self) -> str:
        return "maskable_ppo" if self.masked else "ppo"

    def env_arguments(self) -> dict[str, Any]:
        """Keyword arguments of every :class:`AssemblyEnv` of the run."""
        return {
            "furniture": self.furniture,
            "reward": self.reward,
            "library": self.library,
            "registration": self.registration,
            "encoder": self.encoder,
            "encoder_weights": self.encoder_weights,
            "n_points": self.n_points,
            "n_th": self.n_th,
            "max_steps": self.max_steps,
            "scatter": self.scatter,
            "pose_seed": self.seed,
            **self.env_kwargs,
        }

    def run_name(self) -> str:
        """``{furniture}__{reward}__{algorithm}__s{seed}`` (CleanRL style, without time)."""
        return f"{Path(self.furniture).stem}__{self.reward}__{self.algorithm}__s{self.seed}"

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
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RunDirectoryError(f"{path}: cannot read the run's config: {exc}") from exc
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise RunDirectoryError(f"{path}: unknown config fields {unknown}")
        return cls(**data)


# --------------------------------------------------------------------------- files


def atomic_write_text(path: Path, text: str) -> None:
    with _atomic(Path(path)) as tmp:
        tmp.write_text(text)


@contextmanager
def _atomic(path: Path) -> Iterator[Path]:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; results are for sharing
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_model(model: BaseAlgorithm, path: Path) -> None:
    """``model.save`` to ``path`` atomically."""
    with _atomic(Path(path)) as tmp:
        model.save(tmp)


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    """Rows of ``metrics.csv`` as floats (empty if there is none yet)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    with path.open() as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _write_metrics(run_dir: Path, rows: list[dict[str, float]]) -> None:
    lines = [",".join(METRIC_FIELDS)]
    lines += [",".join(_fmt(row[k]) for k in METRIC_FIELDS) for row in rows]
    atomic_write_text(Path(run_dir) / METRICS_FILE, "\n".join(lines) + "\n")


def _fmt(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.6g}"


# --------------------------------------------------------------------------- building


def make_env_fn(config: TrainConfig) -> Callable[[], AssemblyEnv]:
    kwargs = config.env_arguments()
    return lambda: AssemblyEnv(**kwargs)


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


def _vec_env(config: TrainConfig) -> Any:
    cls = SubprocVecEnv if config.n_envs > 1 else DummyVecEnv
    return make_vec_env(
        make_env_fn(config), n_envs=config.n_envs, seed=config.seed, vec_env_cls=cls
    )


# --------------------------------------------------------------------------- callback


class EvaluationCallback(BaseCallback):
    """Periodic deterministic evaluation, metrics, best model, checkpoints, early stop."""

    def __init__(self, config: TrainConfig, run_dir: Path, state: dict[str, Any]) -> None:
        super().__init__()
        self.config = config
        self.run_dir = run_dir
        self.state = state
        self.eval_env = make_env_fn(config)()
        self.eval_env.reset(seed=config.seed)
        self.rows = [r for r in read_metrics(run_dir) if r["timesteps"] <= state["timesteps"]]
        self.started = time.perf_counter()
        self._next_eval = state["timesteps"] + config.eval_every
        self._next_ckpt = state["timesteps"] + config.checkpoint_every

    def elapsed(self) -> float:
        return self.state["wall_time"] + time.perf_counter() - self.started

    def _on_step(self) -> bool:
        steps = self.num_timesteps
        keep_going = True
        if steps >= self._next_eval:
            self._next_eval += self.config.eval_every
            keep_going = self.evaluate()
        if steps >= self._next_ckpt:
            self._next_ckpt += self.config.checkpoint_every
            self.checkpoint()
        return keep_going

    def evaluate(self) -> bool:
        results = [
            run_episode(self.model, self.eval_env, deterministic=True)
            for _ in range(self.config.eval_episodes)
        ]
        row = _row(results, self.num_timesteps, self.elapsed(), self.eval_env)
        self.rows.append(row)
        _write_metrics(self.run_dir, self.rows)
        for key in ("episode_reward", "sr_con", "sr_a"):
            self.logger.record(f"eval/{key}", row[key])
        best = self.state.get("best")
        score = (row["sr_a"], row["sr_con"], row["episode_reward"])
        if best is None or score > tuple(best):
            self.state["best"] = list(score)
            save_model(self.model, self.run_dir / BEST_MODEL)
        if row["sr_a"] >= 1.0 and self.state.get("first_solved_step") is None:
            self.state["first_solved_step"] = int(row["timesteps"])
            self.state["first_solved_seconds"] = row["wall_time"]
        self.write_summary(row)
        return not (self.config.stop_when_solved and row["sr_a"] >= 1.0)

    def checkpoint(self) -> None:
        folder = self.run_dir / CHECKPOINTS
        path = folder / f"step_{self.num_timesteps}.zip"
        save_model(self.model, path)
        state = {**self.state, "timesteps": self.num_timesteps, "wall_time": self.elapsed()}
        atomic_write_text(folder / "state.json", json.dumps({**state, "model": path.name}))
        for old in folder.glob("step_*.zip"):
            if old != path:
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


def _row(results: list[EpisodeResult], steps: int, seconds: float, env: AssemblyEnv) -> dict:
    return {
        "timesteps": steps,
        "wall_time": seconds,
        "episode_reward": float(np.mean([r.total_reward for r in results])),
        "episode_length": float(np.mean([r.length for r in results])),
        "sr_con": float(np.mean([r.sr_con for r in results])),
        "sr_a": float(np.mean([r.sr_a for r in results])),
        "label_sr_con": float(np.mean([r.label_sr_con for r in results])),
        "cache_hit_rate": env.cache_stats()["hit_rate"],
    }


# --------------------------------------------------------------------------- entry points


def train(
    config: TrainConfig,
    out: str | os.PathLike[str] = "runs",
    run_dir: Path | None = None,
    progress_bar: bool = True,
) -> Path:
    """Train a policy; returns the run directory (``out/<config.run_name()>`` unless
    ``run_dir`` is given). An existing run directory with a checkpoint is resumed."""
    run_dir = Path(run_dir) if run_dir is not None else Path(out) / config.run_name()
    state_file = run_dir / CHECKPOINTS / "state.json"
    if state_file.exists():
        return resume(run_dir, progress_bar=progress_bar)
    run_dir.mkdir(parents=True, exist_ok=True)
    config.save(run_dir / CONFIG_FILE)
    state = {"timesteps": 0, "wall_time": 0.0}
    return _learn(config, run_dir, state, None, progress_bar)


def resume(run_dir: str | os.PathLike[str], progress_bar: bool = True) -> Path:
    """Continue a run from its latest checkpoint up to its configured steps."""
    run_dir = Path(run_dir)
    config = TrainConfig.load(run_dir / CONFIG_FILE)
    state_file = run_dir / CHECKPOINTS / "state.json"
    if not state_file.exists():
        raise RunDirectoryError(f"{run_dir}: no checkpoint to resume from ({state_file})")
    try:
        state = json.loads(state_file.read_text())
    except json.JSONDecodeError as exc:
        raise RunDirectoryError(f"{state_file}: corrupt checkpoint state: {exc}") from exc
    return _learn(config, run_dir, state, run_dir / CHECKPOINTS / state["model"], progress_bar)


def _learn(
    config: TrainConfig,
    run_dir: Path,
    state: dict[str, Any],
    checkpoint: Path | None,
    progress_bar: bool,
) -> Path:
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    env = _vec_env(config)
    try:
        if checkpoint is None:
            model = make_model(config, env, run_dir)
        else:
            model = load_model(checkpoint, env=env, masked=config.masked)
            model.tensorboard_log = str(run_dir / "tb")
        callback = EvaluationCallback(config, run_dir, state)
        remaining = config.steps - state["timesteps"]
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=callback,
                reset_num_timesteps=checkpoint is None,
                tb_log_name="ppo",
                progress_bar=progress_bar,
            )
        else:
            callback.init_callback(model)
        if not callback.rows or callback.rows[-1]["timesteps"] < model.num_timesteps:
            callback.evaluate()
        save_model(model, run_dir / FINAL_MODEL)
        callback.write_summary()
    finally:
        env.close()
        torch.set_num_threads(threads)
    return run_dir
