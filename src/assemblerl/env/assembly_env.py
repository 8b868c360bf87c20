"""The Gymnasium environment of furniture assembly (paper Sect. III)."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from scipy.spatial.transform import Rotation

from assemblerl.assembly.actions import decode, encode, n_actions
from assemblerl.assembly.state import AssemblyState, Outcome
from assemblerl.errors import ArgumentError
from assemblerl.features.encoders import (
    DEFAULT_WEIGHTS,
    ENCODERS,
    PartEncoder,
    encoder_factory,
    make_encoder,
)
from assemblerl.features.parts import part_features
from assemblerl.furniture.library import load_furniture
from assemblerl.furniture.model import MAX_SITES_PER_PART, Furniture
from assemblerl.furniture.procedural import DEFAULT_FURNITURE
from assemblerl.geometry.icp import ICPConfig
from assemblerl.geometry.refine import FastICPConfig
from assemblerl.geometry.transforms import is_rigid, make_pose
from assemblerl.groundtruth import GroundTruth
from assemblerl.presets import Preset, preset_for, resolve_name, with_overrides
from assemblerl.reward import StepContext, make_reward
from assemblerl.reward.scoring import (
    CloudScorer,
    Score,
    ScorerConfig,
    check_registration,
    decisions,
)

FEATURE_DIM = 256
LIBRARY_ENV = "ASSEMBLERL_LIBRARY"
"""Environment variable naming the default furniture folder (e.g. the paper's XMLs)."""


@dataclass(frozen=True)
class ScatterConfig:
    """How initial part poses are drawn (from the env's seeded RNG).

    The seed part starts near its target pose, as in the official code (its hard-coded
    poses are ~8 degrees and ~20 cm off): a random rotation of at most
    ``seed_rotation_deg`` and a random offset of at most ``seed_offset`` metres. Every
    other part gets a uniformly random rotation and a position on a ring around the
    furniture (at a uniformly random angle), ``spread`` times the furniture's size from
    its centre.

    Only ``official`` registration sees the initial poses (it starts ICP from them):
    ``robust`` and ``global`` scores, the ground truth and the observation do not depend
    on them, so there ``scatter="episode"`` and ``"fixed"`` train alike.
    """

    seed_rotation_deg: float = 10.0
    seed_offset: float = 0.2
    spread: float = 1.0

    def __post_init__(self) -> None:
        for name in ("seed_rotation_deg", "seed_offset", "spread"):
            value = getattr(self, name)
            number = isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
            if not (number and np.isfinite(value) and value >= 0):
                raise ArgumentError(
                    f"ScatterConfig.{name} must be a finite number >= 0, got {value!r}"
                )


def scatter_poses(
    furniture: Furniture, rng: np.random.Generator, config: ScatterConfig = ScatterConfig()
) -> np.ndarray:
    """(N, 4, 4) initial poses (see :class:`ScatterConfig`)."""
    targets = furniture.target_poses()
    centre = targets[:, :3, 3].mean(axis=0)
    size = max(float(np.ptp(targets[:, :3, 3], axis=0).max()), 0.3)
    n = furniture.n_parts
    poses = np.empty((n, 4, 4))
    # The offsets do not spread the parts evenly (a uniform angle plus a constant is as
    # uniform): kept, since every pose drawn so far (official-mode results) came from it.
    angles = rng.uniform(0.0, 2.0 * np.pi, n) + np.arange(n) * 2.0 * np.pi / n
    for i in range(n):
        rot = Rotation.random(random_state=rng).as_matrix()
        radius = config.spread * size * (1.0 + 0.25 * rng.random())
        pos = centre + radius * np.array([np.cos(angles[i]), np.sin(angles[i]), 0.0])
        poses[i] = make_pose(pos, rot)
    axis = rng.normal(size=3)
    angle = np.deg2rad(config.seed_rotation_deg) * rng.random()
    tilt = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
    shift = rng.normal(size=3)
    shift *= config.seed_offset * rng.random() / np.linalg.norm(shift)
    seed = targets[furniture.seed]
    poses[furniture.seed] = make_pose(seed[:3, 3] + shift, tilt @ seed[:3, :3])
    return poses


def _encoder_kwargs(name: str, weights: str | os.PathLike[str] | None) -> dict[str, Any]:
    """PointNet++ weights: None -> the file shipped with the package, ``"random"`` -> a
    fixed random initialisation, else a state-dict file."""
    if name != "pointnet2":
        if weights is not None:
            raise ArgumentError(f"encoder {name!r} takes no weights (got {weights})")
        return {}
    if weights is None:
        return {"weights": DEFAULT_WEIGHTS}
    return {"weights": None} if str(weights) == "random" else {"weights": Path(weights)}


def resolve_library(library: str | os.PathLike[str] | None) -> str | os.PathLike[str] | None:
    """``library``, else the folder in ``ASSEMBLERL_LIBRARY``, else None (procedural)."""
    return library if library is not None else os.environ.get(LIBRARY_ENV) or None


SCATTER_MODES = ("fixed", "episode")
"""``scatter``: initial poses drawn once (the paper's protocol) or every episode."""


def check_count(name: str, value: object, minimum: int) -> int:
    """``value`` as an int of at least ``minimum``; :class:`ArgumentError` naming ``name``
    for anything else (a float, a bool or a string would otherwise fail deep inside
    numpy or be truncated silently)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ArgumentError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ArgumentError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_scatter(scatter: str) -> None:
    """:class:`ArgumentError` unless ``scatter`` is one of :data:`SCATTER_MODES`."""
    if scatter not in SCATTER_MODES:
        raise ArgumentError(f"scatter must be 'fixed' or 'episode', got {scatter!r}")


def check_names(
    reward: str,
    registration: str,
    encoder: str | PartEncoder,
    scatter: str,
    reward_kwargs: dict[str, Any] | None = None,
) -> None:
    """The :class:`ArgumentError` an env with these names (and reward settings) would
    raise when built, without building it (e.g. for a grid, before anything is written)."""
    if reward_kwargs is not None and not isinstance(reward_kwargs, dict):
        raise ArgumentError(
            f"reward_kwargs must be a dict of reward settings, got {reward_kwargs!r}"
        )
    # builds the reward, so its settings are checked too (a preset's n_th is a valid one)
    make_reward(reward, None, **(reward_kwargs or {}))
    check_registration(registration)
    if isinstance(encoder, str):
        encoder_factory(encoder)
    check_scatter(scatter)


class AssemblyEnv(gym.Env):
    """Assemble a furniture by joining connection sites.

    ## Description
    A furniture of N rigid parts with S connection sites each (6 in the paper; extra
    sites are distractors). An episode starts with the seed part alone in the
    assembly; an action joins site k of part i to site l of part j, moving the part that
    is not yet in the assembly so the two site frames coincide. The reward compares a
    point cloud of the partial assembly with the target cloud (paper Alg. 1) and never
    sees which connections are right; ground truth only fills ``info``.

    ## Action Space
    ``Discrete(N (N - 1) / 2 * S^2)``, the official flat order: ``pair(i, j) * S^2 +
    k * S + l`` over pairs ``i < j`` (see :mod:`assemblerl.assembly.actions`).

    ## Observation Space
    ``Dict``: ``node_features``, the ((1 + S) N, 256) float32 node matrix: part nodes
    0..N-1 hold the part encoder's feature of the part's cloud in its own frame; site
    node ``N + S i + k`` is one-hot at ``S i + k``. ``adjacency``, the ((1 + S) N,
    (1 + S) N) float32 matrix of part-site edges and one site-site edge per connection
    made, symmetric, no self loops. ``action_mask`` (n_actions,) int8: 1 for the actions
    that attach a part (also :meth:`action_masks` for sb3-contrib's MaskablePPO). With
    ``obs_layout="flat"`` (default) the two matrices come row-major flattened to 1-D,
    which SB3's checker asks for and :class:`assemblerl.policy.AssemblyGCNExtractor`
    reshapes; ``obs_layout="matrix"`` keeps them 2-D.

    ## Rewards
    Chosen by name (``reward=``, see :mod:`assemblerl.reward`); the named terms are in
    ``info["reward_terms"]`` and sum to the reward.

    ## Starting State
    Parts scattered by :func:`scatter_poses`. By default the poses are drawn once and
    kept for every later episode, the paper's protocol: from ``pose_seed`` if given
    (so that vectorised copies of the env, reset with different seeds, share them),
    else from the seed of the first (or any later seeded) ``reset``. With
    ``scatter="episode"`` they are drawn anew at every reset from the env's RNG.

    ## Episode End
    Terminated when every part is assembled or the reward ends it (Alg. 1: neither part
    in the assembly, incompleteness not decreasing); truncated after ``max_steps``
    actions (10 in the paper).

    ## Arguments
    ``furniture`` (name, path or :class:`Furniture`; short paper names such as
    ``"lack"`` work), ``reward``, ``library`` (folder of IKEA XMLs; default the
    ``ASSEMBLERL_LIBRARY`` environment variable, else the procedural library),
    ``registration`` (``"robust"``, ``"official"`` or ``"global"``), ``encoder`` (``"pointnet2"``,
    the default, ``"descriptor"`` or a :class:`PartEncoder`), ``encoder_weights``
    (PointNet++ state dict; default the weights shipped with the package, ``"random"``
    for a fixed random initialisation), ``preset`` and
    the overrides ``n_points``, ``n_th``, ``d_th``, ``max_steps``, ``seed_part``,
    ``scatter`` (``"fixed"`` or ``"episode"``), ``pose_seed``, ``sites_per_part``, ``cache_size``,
    ``reward_kwargs``, ``obs_layout``; ``icp_backend`` (``"auto"``, ``"numpy"`` or
    ``"numba"``, see :class:`~assemblerl.geometry.icp.ICPConfig`); ``icp_fast`` (True,
    the default: ``official`` and ``robust`` modes refine coarse to fine; False: the
    exact full-resolution reference, the plain ICP loop in ``official`` mode, at the
    reference's cost; see :mod:`assemblerl.reward.scoring`); ``sample_seed`` (the
    seed of the clouds' sampling); ``render_mode`` (None or ``"rgb_array"``: see
    :meth:`render`). The overrides replace the fields of ``preset`` when one is given.

    ## Version History
    * v0: first version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}  # noqa: RUF012 - gymnasium's

    def __init__(
        self,
        furniture: str | Furniture = DEFAULT_FURNITURE,
        reward: str = "assemblerl",
        library: str | os.PathLike[str] | None = None,
        registration: str = "robust",
        encoder: str | PartEncoder = "pointnet2",
        encoder_weights: str | os.PathLike[str] | None = None,
        preset: Preset | None = None,
        n_points: int | None = None,
        n_th: int | None = None,
        d_th: float | None = None,
        max_steps: int | None = None,
        seed_part: str | int | None = None,
        scatter: str = "fixed",
        scatter_config: ScatterConfig = ScatterConfig(),
        sites_per_part: int = 6,
        cache_size: int = 2048,
        sample_seed: int = 0,
        icp_backend: str = "auto",
        icp_fast: bool = True,
        pose_seed: int | None = None,
        reward_kwargs: dict[str, Any] | None = None,
        obs_layout: str = "flat",
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if obs_layout not in ("flat", "matrix"):
            raise ArgumentError(f"obs_layout must be 'flat' or 'matrix', got {obs_layout!r}")
        self.obs_layout = obs_layout
        check_scatter(scatter)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ArgumentError(
                f"render_mode {render_mode!r} is not supported; valid: None, "
                + ", ".join(repr(m) for m in self.metadata["render_modes"])
            )
        kinds = [
            ("preset", preset, (Preset, type(None)), "a Preset or None"),
            ("scatter_config", scatter_config, ScatterConfig, "a ScatterConfig"),
            ("reward_kwargs", reward_kwargs, (dict, type(None)), "a dict of reward settings"),
        ]
        for label, value, kind, expected in kinds:
            if not isinstance(value, kind):
                raise ArgumentError(f"{label} must be {expected}, got {value!r}")
        sites_per_part = check_count("sites_per_part", sites_per_part, 1)
        if sites_per_part > MAX_SITES_PER_PART:  # before any site is made
            raise ArgumentError(
                f"sites_per_part={sites_per_part}: at most {MAX_SITES_PER_PART}, since parts x "
                f"sites must fit the {FEATURE_DIM}-d one-hot site features"
            )
        if not isinstance(encoder, (str, PartEncoder)):
            raise ArgumentError(
                f"encoder must be a name (str) or a PartEncoder, got {encoder!r}; valid "
                f"names: {sorted(ENCODERS)}"
            )
        if library is not None and not isinstance(library, (str, os.PathLike)):
            raise ArgumentError(f"library must be a folder path, got {library!r}")
        if seed_part is not None and (
            isinstance(seed_part, (bool, np.bool_))
            or not isinstance(seed_part, (str, int, np.integer))
        ):
            raise ArgumentError(f"seed_part must be a part name or index, got {seed_part!r}")
        if not isinstance(icp_fast, (bool, np.bool_)):
            raise ArgumentError(f"icp_fast must be True or False, got {icp_fast!r}")
        cache_size = check_count("cache_size", cache_size, 0)
        sample_seed = check_count("sample_seed", sample_seed, 0)
        if pose_seed is not None:
            pose_seed = check_count("pose_seed", pose_seed, 0)
        if isinstance(furniture, Furniture):
            base = furniture
        else:
            folder = resolve_library(library)
            name = resolve_name(str(furniture), folder)
            base = load_furniture(name, folder, sites_per_part)
        overrides = {"n_points": n_points, "n_th": n_th, "d_th": d_th, "max_steps": max_steps}
        self.preset = (
            preset_for(base, **overrides) if preset is None else with_overrides(preset, **overrides)
        )
        chosen_seed = seed_part if seed_part is not None else self.preset.seed_part
        self.furniture = base.with_seed(chosen_seed) if chosen_seed is not None else base
        self.render_mode = render_mode
        n, s = self.furniture.n_parts, self.furniture.sites_per_part
        if s * n > FEATURE_DIM:
            raise ArgumentError(
                f"{self.furniture.name}: {n} parts x {s} sites do not fit the {FEATURE_DIM}-d "
                "one-hot site features"
            )
        self.scatter = scatter
        self.pose_seed = pose_seed
        self.scatter_config = scatter_config
        self.reward_fn = make_reward(reward, self.preset, **(reward_kwargs or {}))
        self.scorer = CloudScorer(
            self.furniture,
            ScorerConfig(
                n_points=self.preset.n_points,
                d_th=self.preset.d_th,
                registration=registration,
                sample_seed=sample_seed,
                cache_size=cache_size,
                # a cached score keeps its clouds only for a reward that reads them
                keep_clouds=getattr(self.reward_fn, "reads_clouds", True),
                icp=ICPConfig(backend=icp_backend),
                fast=FastICPConfig() if icp_fast else None,
            ),
        )
        self.ground_truth = GroundTruth(self.furniture)
        if isinstance(encoder, str):
            encoder = make_encoder(encoder, **_encoder_kwargs(encoder, encoder_weights))
        self.encoder = encoder
        self._n_nodes = (1 + s) * n
        self._base_features = self._node_features(part_features(self.furniture, encoder))
        self._base_adjacency = self._part_site_adjacency()
        self.n_actions = n_actions(n, s)
        self.action_space = spaces.Discrete(self.n_actions)
        flat = obs_layout == "flat"
        nodes, adj = (self._n_nodes, FEATURE_DIM), (self._n_nodes, self._n_nodes)
        # finite bounds (gymnasium warns on infinite ones): the features are fixed per env
        bound = float(2.0 ** np.ceil(np.log2(max(1.0, np.abs(self._base_features).max()))))
        self.observation_space = spaces.Dict(
            {
                "node_features": spaces.Box(
                    -bound, bound, (nodes[0] * nodes[1],) if flat else nodes, np.float32
                ),
                "adjacency": spaces.Box(0.0, 1.0, (adj[0] * adj[1],) if flat else adj, np.float32),
                "action_mask": spaces.MultiBinary(self.n_actions),
            }
        )
        self._initial_poses: np.ndarray | None = None
        self.state: AssemblyState | None = None
        self._ended = False
        """True once a step returned terminated or truncated, until the next reset."""
        self._actions: list[int] = []
        """Flat indices of the actions taken since the last reset (see episode_record)."""

    # ------------------------------------------------------------------ observation

    def _site_node(self, part: int, site: int) -> int:
        return self.furniture.n_parts + self.furniture.sites_per_part * part + site

    def _node_features(self, parts: np.ndarray) -> np.ndarray:
        n, s = self.furniture.n_parts, self.furniture.sites_per_part
        if parts.shape != (n, FEATURE_DIM):
            raise ValueError(f"part encoder gave {parts.shape}, expected ({n}, {FEATURE_DIM})")
        features = np.zeros((self._n_nodes, FEATURE_DIM), dtype=np.float32)
        features[:n] = parts
        features[n + np.arange(n * s), np.arange(n * s)] = 1.0
        features.setflags(write=False)
        return features

    def _part_site_adjacency(self) -> np.ndarray:
        adjacency = np.zeros((self._n_nodes, self._n_nodes), dtype=np.float32)
        for i in range(self.furniture.n_parts):
            for k in range(self.furniture.sites_per_part):
                node = self._site_node(i, k)
                adjacency[i, node] = adjacency[node, i] = 1.0
        adjacency.setflags(write=False)
        return adjacency

    def _observation(self) -> dict[str, np.ndarray]:
        assert self.state is not None
        adjacency = self._base_adjacency.copy()
        for c in self.state.connections:
            a, b = self._site_node(c.fixed, c.site_fixed), self._site_node(c.free, c.site_free)
            adjacency[a, b] = adjacency[b, a] = 1.0
        features = self._base_features.copy()
        if self.obs_layout == "flat":
            features, adjacency = features.reshape(-1), adjacency.reshape(-1)
        return {
            "node_features": features,
            "adjacency": adjacency,
            "action_mask": self.action_masks().astype(np.int8),
        }

    def cache_stats(self) -> dict[str, float]:
        """Score cache hits, misses and hit rate since the env was made (not in ``info``,
        which must not depend on what earlier episodes computed)."""
        stats = self.scorer.stats
        return {"hits": stats.hits, "misses": stats.misses, "hit_rate": stats.hit_rate}

    def render(self) -> np.ndarray | None:
        """With ``render_mode="rgb_array"``, a (480, 480, 3) uint8 picture of the parts in
        the assembly at their current poses (matplotlib, no screen needed; about a tenth
        of a second); None without a render mode, as Gymnasium asks."""
        if self.render_mode is None:
            return None
        self._require_reset("render")
        from assemblerl.render import assembly_frame  # matplotlib only when rendering

        title = f"{self.furniture.name}: {self.state.n_assembled}/{self.furniture.n_parts} parts"
        return assembly_frame(
            self.furniture, self.state.poses, self.state.assembled_parts, title=title
        )

    def action_masks(self) -> np.ndarray:
        """(n_actions,) bool: the actions that attach a part (for MaskablePPO)."""
        self._require_reset("action_masks")
        n, s = self.furniture.n_parts, self.furniture.sites_per_part
        return self.state.valid_mask(n, s)

    # ------------------------------------------------------------------ episode

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if isinstance(seed, np.integer):  # as the constructor takes them
            seed = int(seed)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            # Gymnasium's own error would not say what a seed may be (nor refuse True)
            raise ArgumentError(f"reset seed must be a whole number >= 0 or None, got {seed!r}")
        if options is not None and not isinstance(options, dict):
            raise ArgumentError(f"reset options must be a dict or None, got {options!r}")
        super().reset(seed=seed)
        if self.scatter == "episode":
            self._initial_poses = scatter_poses(self.furniture, self.np_random, self.scatter_config)
        elif self._initial_poses is None or (seed is not None and self.pose_seed is None):
            fixed = self.pose_seed is not None
            rng = np.random.default_rng(self.pose_seed) if fixed else self.np_random
            self._initial_poses = scatter_poses(self.furniture, rng, self.scatter_config)
        return self._begin_episode()

    def _begin_episode(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self.state = AssemblyState.initial(self.furniture, self._initial_poses)
        self._steps = 0
        self._ended = False
        self._actions = []
        self._score = self.scorer.score(self.state)
        self.reward_fn.reset(self._score)
        return self._observation(), self._info(self._score, {}, None, None)

    def episode_record(self) -> dict[str, Any]:
        """Where this env stands, as JSON values: the episode's initial poses, the
        actions taken since its reset, and the state of ``np_random``. The env is
        deterministic given these, so :meth:`restore_episode` on an env of the same
        arguments puts it back exactly (training checkpoints use it to resume a run
        mid-episode as it would have gone on)."""
        self._require_reset("episode_record")
        return {
            "initial_poses": self._initial_poses.tolist(),
            "actions": list(self._actions),
            "np_random": self.np_random.bit_generator.state,
        }

    def restore_episode(self, record: dict[str, Any]) -> dict[str, np.ndarray]:
        """Put the env where :meth:`episode_record` found it (replaying the recorded
        actions from the recorded initial poses) and return its observation. A record
        that does not fit this env is an :class:`ArgumentError` saying what does not fit
        (the env then needs a reset)."""
        shape = (self.furniture.n_parts, 4, 4)
        try:
            poses = np.asarray(record["initial_poses"], dtype=float)
            actions = list(record["actions"])
            wrong = [a for a in actions if isinstance(a, bool) or not isinstance(a, int)]
            if wrong:  # int() would take 1.7 as 1 and True as 1
                raise ValueError(f"actions must be whole numbers, got {wrong[0]!r}")
            generator = type(self.np_random.bit_generator)()
            generator.state = record["np_random"]  # checked before anything changes
        except (KeyError, IndexError, TypeError, ValueError, OverflowError) as exc:
            raise ArgumentError(f"not an episode record of this env: {exc!r}") from exc
        finite = bool(np.isfinite(poses).all())
        if poses.shape != shape or not finite:
            raise ArgumentError(
                f"episode record: initial poses of shape {poses.shape} (finite: "
                f"{finite}), expected finite {shape}"
            )
        bad = [i for i, pose in enumerate(poses) if not is_rigid(pose)]
        if bad:
            raise ArgumentError(f"episode record: initial pose {bad[0]} is not a rigid transform")
        self._initial_poses = poses
        self._begin_episode()
        for i, action in enumerate(actions):
            if self._ended:
                raise ArgumentError(f"episode record: the episode ended before action {i}")
            self.step(action)  # an index out of range is InvalidActionError
        self.np_random.bit_generator.state = generator.state
        return self._observation()

    def step(
        self, action: int | np.integer
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        self._require_reset("step")
        if self._ended:
            # Gymnasium leaves a step past the end undefined; here it would count steps
            # beyond max_steps and pay rewards the episode's return never holds
            raise ResetNeeded(
                f"the episode ended after {self._steps} steps: call reset() before step()"
            )
        # decode checks the type: an int, a numpy integer or a 0-d / 1-element integer
        # array (what SB3 and Gymnasium pass); a float or a bool is InvalidActionError
        act = decode(action, self.furniture.n_parts, self.furniture.sites_per_part)
        self._actions.append(encode(act, self.furniture.n_parts, self.furniture.sites_per_part))
        state, outcome = self.state.apply(self.furniture, act)
        self._steps += 1
        last = state.complete or self._steps >= self.preset.max_steps
        score, attached, correct, all_correct = None, None, None, None
        if outcome is Outcome.ATTACHED:
            score = self.scorer.score(state)
            attached = state.connections[-1].free
            evaluation = self.ground_truth.evaluate(state)
            correct = evaluation.last_step_correct
            all_correct = evaluation.correct == len(evaluation.verdicts)
        ctx = StepContext(
            outcome=outcome,
            previous=self._score,
            score=score,
            attached=attached,
            complete=state.complete,
            last_step=last,
            correct=correct,
            all_correct=all_correct,
            scale=self.scorer.scale,
        )
        result = self.reward_fn.step(ctx)
        if score is not None:
            state = self._follow_registration(state, self._score, score)
            self._score = score
        self.state = state
        terminated = bool(state.complete or result.terminated)
        truncated = bool(not terminated and self._steps >= self.preset.max_steps)
        info = self._info(self._score, result.terms, outcome, correct)
        if terminated or truncated:
            self._ended = True
            info["is_success"] = bool(info["sr_a"])
        return self._observation(), float(result.reward), terminated, truncated, info

    def _require_reset(self, what: str) -> None:
        if self.state is None:
            raise ResetNeeded(f"call reset() before {what}()")

    def _follow_registration(
        self, state: AssemblyState, previous: Score, score: Score
    ) -> AssemblyState:
        """Official mode: after a step that passes both of Alg. 1's tests (the +5
        steps: incompleteness decreased from ``previous``, incorrectness within
        ``n_th``), move the assembly by the ICP result, as the official code does
        ("for the actions that fit both correctness and completeness measures, the
        transformation computed by the ICP algorithm is used to manipulate the parts",
        a comment in the paper's LaTeX source), so the next registration starts aligned.
        ``n_th`` is the reward's own (``reward_kwargs={"n_th": ...}``) when it has one,
        else the preset's: the registration follows Alg. 1's tests whatever the reward
        makes of the step, so the ablations and baselines see the same mechanics as the
        paper's reward."""
        if self.scorer.config.registration != "official":
            return state
        n_th = getattr(self.reward_fn.config, "n_th", self.preset.n_th)
        if not all(decisions(previous, score, n_th)):
            return state
        poses = state.poses.copy()
        moved = state.in_assembly
        poses[moved] = score.transformation @ poses[moved]
        return dataclasses.replace(state, poses=poses)

    def _info(
        self,
        score: Score,
        terms: dict[str, float],
        outcome: Outcome | None,
        correct: bool | None,
    ) -> dict[str, Any]:
        assert self.state is not None
        evaluation = self.ground_truth.evaluate(self.state)
        m = score.measures
        return {
            "outcome": None if outcome is None else outcome.value,
            "incompleteness": m.incompleteness,
            "incorrectness": m.incorrectness,
            "chamfer": m.chamfer,
            "reward_terms": dict(terms),
            "correct": correct,
            "sr_con": evaluation.sr_con,
            "sr_a": evaluation.sr_a,
            "label_sr_con": evaluation.label_sr_con,
            "n_assembled": self.state.n_assembled,
        }
