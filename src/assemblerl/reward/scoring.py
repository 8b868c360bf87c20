"""Point clouds, registration and measures of an assembly state (paper Sect. III-E).

:class:`CloudScorer` turns an :class:`~assemblerl.assembly.state.AssemblyState` into a
:class:`Score`: it samples the partial cloud P^t from the parts in the seed's component
(always ``n_points`` points, area-weighted, so the density drops as parts are added, as
the paper relies on), registers it onto the target cloud P^T (sampled once from the
assembled furniture) and computes incompleteness, incorrectness and Chamfer distance.

Three registration modes:

* ``"official"``: the official AssembleRL code's: point-to-point ICP with every point
  corresponding (5 m), up to 2000 iterations, started from the assembly's current pose.
  The environment moves the assembly by the result after a step that passes both of
  Alg. 1's tests, so the next registration starts aligned.
* ``"robust"`` (default): independent of the initial pose. The cloud is sampled in the
  seed's frame, so the score depends on the set of connections only. The global
  multi-start search (:func:`~assemblerl.geometry.registration.multi_start`) runs once,
  on the seed alone, and up to ``n_anchor`` of its good poses, distinct in place or
  turn (:func:`~assemblerl.geometry.multistart.distinct_poses`), start every later
  registration (:func:`~assemblerl.geometry.registration.refine_starts`: voxel-lookup
  ICP of a subsample from each, the best by exact subsample score refined at full
  resolution). The seed is in every partial assembly, so the best fit of a partial
  assembly lies near a good fit of its seed; the starts cover every place the seed
  fits: its symmetric fits (a table top turned over) and the places of identical
  parts (a side panel fits where the middle panel is).
* ``"global"``: the full multi-start search
  (:func:`~assemblerl.geometry.registration.robust_register`) for every state: the
  reference ``robust`` approximates, several times slower.

Speed (``ScorerConfig.fast``, on by default): ``official`` and ``robust`` modes refine
coarse to fine (:func:`~assemblerl.geometry.registration.fast_icp`): a few ICP steps of
a 500-point subsample on a voxel lookup of the target, an Anderson-accelerated ICP of a
2000-point subsample, then the exact full-resolution ICP with Open3D's stopping rule.
The result meets the reference's stopping rule at full resolution, like the reference
(``fast=None``: the plain full-resolution loop from the same start), but not at the
same pose: point-to-point ICP creeps along flat valleys (a board sliding on its face)
while the rmse changes by less than 1e-6 m per step, so both stop somewhere on them.
The measures differ slightly: on correct steps of the audit sequences of
``benchmarks/env_step.py --quick`` (11 paper furniture, session 7) incompleteness by
< 1e-4 m (3e-4 m on Liden) and incorrectness by <= 50 points (Tvunit);
``tests/test_scoring.py`` checks 3e-4 m and max(5, 2%) points on the procedural table
and Lack. Wrong steps, whose fit is poor and flat, differ more. Alg. 1's decisions
agreed on 87 of 88 audit steps (the other on Liden, an incompleteness near tie); that
benchmark prints the table.
``fast=None`` (the environment's ``icp_fast=False``) gives the reference's decisions
exactly, at the reference's cost.
Whichever stages run, their ICP loops (and the voxel stage) run compiled with numba
unless ``icp.backend`` says ``"numpy"`` (:mod:`assemblerl.geometry.compiled`: the same
loops, 1.7-3.7x faster per score, results equal up to the last bits of the poses).

Scores are memoised by a canonical key (the set of connections; in ``official`` mode
also the assembly's pose, which ICP starts from) in a bounded LRU cache: with fixed
initial poses a state reached again costs a dictionary lookup, and a cached score is the
very object an uncached computation returned. A score keeps its per-point arrays (the
registered P^t, its distances to P^T, the part of every point: 18 bytes a point, 180 KB
at 10000 points) only when ``ScorerConfig.keep_clouds`` asks for them; the environment
asks when its reward reads them (:attr:`~assemblerl.reward.base.Reward.reads_clouds`),
so a full cache of the paper's reward holds measures and poses, not up to ~370 MB of
clouds.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from assemblerl.assembly.state import AssemblyState
from assemblerl.errors import ArgumentError
from assemblerl.furniture.model import Furniture
from assemblerl.furniture.shape import mesh_symmetries
from assemblerl.geometry.measures import Measures, build_tree, compute_measures
from assemblerl.geometry.multistart import distinct_poses
from assemblerl.geometry.registration import (
    FastICPConfig,
    ICPConfig,
    MultiStartConfig,
    TargetIndex,
    fast_icp,
    icp,
    multi_start,
    refine_starts,
    robust_register,
)
from assemblerl.geometry.sampling import PartSampler
from assemblerl.geometry.transforms import transform_points

REGISTRATION_MODES = ("official", "robust", "global")


def check_registration(mode: str) -> None:
    """:class:`ArgumentError` unless ``mode`` is one of :data:`REGISTRATION_MODES`."""
    if mode not in REGISTRATION_MODES:
        raise ArgumentError(f"unknown registration {mode!r}; valid: {list(REGISTRATION_MODES)}")


@dataclass(frozen=True)
class ScorerConfig:
    """How states are scored."""

    n_points: int = 5000
    """Points of P^t and of P^T."""
    d_th: float = 0.015
    """Incorrectness threshold, metres (Euclidean)."""
    registration: str = "robust"
    """``"official"``, ``"robust"`` or ``"global"`` (see the module docstring)."""
    sample_seed: int = 0
    """Seed of the target cloud and (with the connection set) of every partial cloud."""
    cache_size: int = 2048
    """Scores kept in the LRU cache; 0 disables it."""
    keep_clouds: bool = True
    """Keep every score's per-point arrays (:attr:`Score.points`, :attr:`Score.distances`,
    :attr:`Score.labels`); False keeps the measures, the pose and the iteration count only
    (what every reward of the paper reads)."""
    icp: ICPConfig = field(default_factory=ICPConfig)
    """ICP of ``official`` mode and of the final refinement of ``robust`` mode."""
    search: MultiStartConfig = field(default_factory=MultiStartConfig)
    """Multi-start search of ``robust`` and ``global`` modes."""
    n_anchor: int = 8
    """``robust`` mode: at most this many distinct poses of the seed's global search
    start every registration (see :attr:`anchor_search`), plus the images of the best
    one under the seed's self-symmetries (a box has four)."""
    anchor_search: MultiStartConfig = field(
        default_factory=lambda: MultiStartConfig(per_rotation=6, n_coarse=60)
    )
    """``robust`` mode: the seed's global search (run once). Wider than :attr:`search`
    because its poses must cover every place and turn the seed fits, not only the best
    one: Liden's side panel fits where the identical middle panel is, and its 10 best
    poses of the default search were all there, so the correct assembly was never
    reached (whole assembly off). Its ``frame_*`` settings apply to the seed's cloud
    only: the target's dominant-plane frames are made once, with :attr:`search`'s, for
    the voxel index both searches share."""
    anchor_shift: float = 0.05
    """``robust`` mode: anchors closer than this (fraction of the target's bounding-box
    diagonal) and ``anchor_degrees`` are one anchor (the better one is kept)."""
    anchor_degrees: float = 20.0
    """See :attr:`anchor_shift`."""
    anchor_ratio: float = 2.0
    """``robust`` mode: anchors score at most this times the best one (RMS distance of
    the seed's subsample to P^T): a poor fit of the seed alone is no place it fits."""
    fast: FastICPConfig | None = field(default_factory=FastICPConfig)
    """Coarse-to-fine refinement (:func:`~assemblerl.geometry.registration.fast_icp`)
    of ``official`` and ``robust`` modes; None scores with the exact full-resolution
    reference instead: the plain ICP loop (Open3D's) in ``official`` mode, the
    subsample refinement from every anchor in ``robust`` mode. Both reach a
    full-resolution ICP fixed point; see the module docstring for how they agree."""

    def __post_init__(self) -> None:
        check_registration(self.registration)
        if self.n_points < 10 or self.d_th <= 0.0 or self.cache_size < 0 or self.n_anchor < 1:
            raise ValueError(f"invalid scorer settings: {self}")
        if self.anchor_shift < 0.0 or self.anchor_degrees < 0.0 or self.anchor_ratio < 1.0:
            raise ValueError(f"invalid anchor settings: {self}")
        if not isinstance(self.keep_clouds, bool):
            raise ValueError(f"keep_clouds must be True or False, got {self.keep_clouds!r}")


@dataclass(frozen=True, eq=False)
class Score:
    """Registration and measures of one state.

    Attributes
    ----------
    measures : Measures of the registered P^t against P^T
    transformation : (4, 4) float
        Registration result: maps the sampled cloud (world frame in ``official`` mode,
        the seed's frame in ``robust`` mode) onto the target.
    distances : (n,) float32 or None
        Distance of every registered point of P^t to P^T.
    labels : (n,) int16 or None
        Part of every point of P^t.
    n_iterations : int
        ICP iterations of the (final) registration.
    points : (n, 3) float32 or None
        The registered P^t (rewards that judge parts by their points use it).
    target : (m, 3) float or None
        P^T (the scorer's own array, shared by all its scores; rewards that compare
        P^t with the target surface use it).

    ``points``, ``distances`` and ``labels`` are None when the scorer did not keep them
    (``ScorerConfig(keep_clouds=False)``).
    """

    measures: Measures
    transformation: np.ndarray
    distances: np.ndarray | None
    labels: np.ndarray | None
    n_iterations: int
    points: np.ndarray | None = None
    target: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("transformation", "distances", "labels", "points", "target"):
            if getattr(self, name) is not None:
                getattr(self, name).setflags(write=False)

    def part_distances(self, part: int) -> np.ndarray:
        """Distances to P^T of the points of P^t sampled on ``part``.

        :raises ValueError: the score kept no per-point arrays (a reward that reads them
            sets ``reads_clouds = True``; the scorer then keeps them).
        """
        if self.distances is None or self.labels is None:
            raise ValueError(
                "this score kept no per-point arrays (ScorerConfig(keep_clouds=False)); a "
                "reward that reads them sets the class attribute reads_clouds = True"
            )
        return self.distances[self.labels == part]


def decisions(previous: Score, score: Score, n_th: int) -> tuple[bool, bool]:
    """Alg. 1's two decisions on a step from ``previous`` to ``score``: did
    incompleteness decrease, and is incorrectness within ``n_th``."""
    m = score.measures
    return m.incompleteness < previous.measures.incompleteness, m.incorrectness <= n_th


@dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0

    @property
    def hit_rate(self) -> float:
        total = self.hits + self.misses
        return self.hits / total if total else 0.0


class CloudScorer:
    """Scores assembly states of one furniture against its target cloud.

    :param furniture: the furniture (its seed is the anchor of every state).
    :param config: sizes, thresholds, registration mode and cache.
    """

    def __init__(self, furniture: Furniture, config: ScorerConfig | None = None) -> None:
        self.furniture = furniture
        self.config = config or ScorerConfig()
        self.sampler = PartSampler([p.mesh for p in furniture.parts], self.config.icp.backend)
        n = self.config.n_points
        self.target = self.sampler.sample(
            range(furniture.n_parts), furniture.target_poses(), n, seed=self.config.sample_seed
        )
        self.target.setflags(write=False)
        self.target_tree = build_tree(self.target)
        extent = self.target.max(axis=0) - self.target.min(axis=0)
        self.scale = float(np.linalg.norm(extent))
        """Diagonal of the target cloud's bounding box, metres."""
        self._index: TargetIndex | None = None
        self._anchors: np.ndarray | None = None
        self._cache: OrderedDict[object, Score] = OrderedDict()
        self.stats = CacheStats()

    @property
    def index(self) -> TargetIndex:
        """Voxel index of the target for the multi-start search (built on first use)."""
        if self._index is None:
            self._index = TargetIndex.build(
                self.target, self.target_tree, search=self.config.search
            )
        return self._index

    def anchors(self, state: AssemblyState) -> np.ndarray:
        """(k, 4, 4) distinct good global poses of the seed alone, in its frame
        (computed once): the best pose's images under the seed's self-symmetries first,
        then the search's other poses, best first; k <= ``n_anchor`` + (symmetries - 1)."""
        if self._anchors is None:
            seed_only = AssemblyState.initial(self.furniture, state.poses)
            source, _ = self.sample_partial(seed_only)
            cfg = self.config
            poses, scores = multi_start(
                source, self.target_tree, self.target, cfg.anchor_search, self.index
            )
            # Wherever the seed fits, so does every symmetric image of it: the best pose
            # composed with each of the seed's self-symmetries comes first, so no turn of
            # a symmetric seed is left to the search to find (a turn missing from the
            # anchors would leave every part attached under it far from P^T); insurance,
            # its effect on the audit was not measured on its own.
            syms = self.seed_symmetries()
            best = int(np.argmin(scores))
            images = np.stack([poses[best] @ g for g in syms])
            poses = np.concatenate([images, poses])
            scores = np.concatenate([np.full(len(syms), scores[best]), scores])
            self._anchors = distinct_poses(
                poses,
                scores,
                cfg.n_anchor + len(syms) - 1,
                cfg.anchor_shift * self.scale,
                cfg.anchor_degrees,
                cfg.anchor_ratio,
            )
        return self._anchors

    def seed_symmetries(self) -> list[np.ndarray]:
        """(4, 4) rigid motions in the seed's frame that map the seed onto itself (from
        its mesh; the identity first): the principal frame's turns only
        (``complete=False``), with which every published reward was computed. A square
        seed's turns-over (Klubbo's top) are not among them; the anchor search still
        finds where the seed fits, these only put its images first."""
        return mesh_symmetries(self.furniture.parts[self.furniture.seed].mesh, complete=False)

    def _key(self, state: AssemblyState) -> object:
        key = tuple(sorted(state.connection_key()))
        if self.config.registration == "official":
            return key, state.poses[state.in_assembly].tobytes()
        return key

    def _sample_seed(self, state: AssemblyState) -> np.random.SeedSequence:
        flat = [v for conn in sorted(state.connection_key()) for v in conn]
        return np.random.SeedSequence([self.config.sample_seed, 1, len(flat), *flat])

    def score(self, state: AssemblyState) -> Score:
        """The score of ``state`` (from the cache when it was computed before)."""
        if self.config.cache_size == 0:
            self.stats.misses += 1
            return self._compute(state)
        key = self._key(state)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            self.stats.hits += 1
            return hit
        self.stats.misses += 1
        result = self._cache[key] = self._compute(state)
        if len(self._cache) > self.config.cache_size:
            self._cache.popitem(last=False)
        return result

    def evict(self, state: AssemblyState) -> None:
        """Forget the cached score of ``state`` (if any), e.g. to time an uncached step."""
        self._cache.pop(self._key(state), None)

    def clear_cache(self) -> None:
        self._cache.clear()
        self.stats = CacheStats()

    def sample_partial(self, state: AssemblyState) -> tuple[np.ndarray, np.ndarray]:
        """P^t of ``state`` and the part of every point: world frame in ``official``
        mode, the seed's frame in ``robust`` mode."""
        parts = state.assembled_parts
        if self.config.registration == "official":
            poses = state.poses[parts]
        else:
            poses = state.relative_poses(self.furniture)[parts]
        rng = np.random.default_rng(self._sample_seed(state))
        return self.sampler.sample_labeled(parts, poses, self.config.n_points, seed=rng)

    def _compute(self, state: AssemblyState) -> Score:
        source, labels = self.sample_partial(state)
        cfg = self.config
        if cfg.registration == "official" and cfg.fast is None:
            result = icp(source, self.target_tree, self.target, cfg.icp)
        elif cfg.registration == "official":
            result = fast_icp(
                source, self.target_tree, self.target, cfg.icp, cfg.fast, index=self.index
            )
        elif cfg.registration == "robust":
            starts = self.anchors(state)
            index = None if cfg.fast is None else self.index
            result = refine_starts(
                source, self.target_tree, self.target, starts, cfg.icp, cfg.search, cfg.fast, index
            )[0]
        else:
            result = robust_register(
                source, self.target_tree, self.target, cfg.icp, cfg.search, self.index
            )
        moved = transform_points(result.transformation, source)
        measures = compute_measures(
            moved, self.target, self.target_tree, cfg.d_th, partial_to_target=result.distances
        )
        keep = cfg.keep_clouds
        return Score(
            measures=measures,
            transformation=np.array(result.transformation, dtype=np.float64),
            distances=result.distances.astype(np.float32) if keep else None,
            labels=labels.astype(np.int16) if keep else None,
            n_iterations=result.n_iterations,
            points=moved.astype(np.float32) if keep else None,
            target=self.target,
        )
