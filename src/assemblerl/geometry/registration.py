"""Rigid registration: closed-form fit, point-to-point ICP and a global multi-start search.

:func:`icp` follows Open3D's ``registration_icp`` with
``TransformationEstimationPointToPoint``, as called by the official AssembleRL code
(``max_correspondence_distance=5``, ``max_iteration=2000``): the transformation maps the
source onto the target; fitness is the fraction of source points with a target point
within the correspondence distance and ``inlier_rmse`` the RMS Euclidean distance of
those pairs; the loop stops when BOTH fitness and rmse change by less than
``relative_fitness`` / ``relative_rmse`` between two iterations (Open3D calls them
relative but compares absolute differences; so do we).

Speed: the target :class:`scipy.spatial.cKDTree` is built once by the caller. Inside
the loop the nearest neighbours stay exact but most tree searches are skipped: every
source point remembers its few nearest target points and a distance bound from its
last search, and the triangle inequality tells when the answer cannot have changed
(:class:`_CachedNearest`). Optional Anderson acceleration cuts the iterations.

:func:`robust_register` does not depend on the initial pose: it searches rotations
that align the source's axis frames with the target's, translations inside the
target's box, and refines the best hypotheses with ICP (see its docstring).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from assemblerl.geometry.measures import build_tree, check_points, check_tree
from assemblerl.geometry.transforms import AXIS_ROTATIONS


@dataclass(frozen=True)
class ICPConfig:
    """Point-to-point ICP settings; the defaults are the official code's (Open3D's)."""

    max_iterations: int = 2000
    """Maximum number of transformation updates."""
    max_correspondence_distance: float = 5.0
    """Pairs farther apart are ignored (metres); 5 m means every point corresponds."""
    relative_fitness: float = 1e-6
    """Stop when |fitness change| < this (and the rmse criterion holds)."""
    relative_rmse: float = 1e-6
    """Stop when |inlier rmse change| < this, metres (and the fitness criterion holds)."""
    anderson: int = 0
    """History length of Anderson acceleration; 0 is Open3D's plain iteration. Same
    fixed points and stopping rule, usually several times fewer iterations; a step that
    raises the error is replaced by the plain step."""
    cache_neighbours: int = 6
    """Speed only (results are exact): target points remembered per source point."""
    cache_radius: float = 0.05
    """Speed only (results are exact): search radius of the remembered points, metres."""

    def __post_init__(self) -> None:
        counts_ok = min(self.anderson, self.max_iterations, self.cache_neighbours - 2) >= 0
        if not (counts_ok and self.max_correspondence_distance > 0.0 and self.cache_radius > 0.0):
            raise ValueError(f"invalid ICP settings: {self}")


@dataclass(frozen=True)
class MultiStartConfig:
    """How :func:`robust_register` searches over poses (lengths in metres)."""

    hypothesis_points: int = 48
    """Source points (fixed random subsample) scoring the exhaustive hypotheses."""
    translation_step: float = 0.05
    """Spacing of the translation grid of every candidate rotation."""
    max_translations: int = 150
    """At most this many translations per rotation (the grid is coarsened to fit)."""
    truncation: float = 0.05
    """Distances are capped at this when scoring hypotheses."""
    per_rotation: int = 3
    """Best translations kept per rotation."""
    hypothesis_iterations: int = 4
    """Trimmed ICP steps on the voxel grid improving every kept hypothesis."""
    n_coarse: int = 10
    """Best hypotheses refined together by a batched ICP on a subsample."""
    coarse_points: int = 200
    """Source points (subsample) of the batched ICP."""
    coarse_iterations: int = 10
    """Iterations of the batched ICP."""
    n_refine: int = 3
    """Best batched results refined by an accelerated ICP on a larger subsample."""
    refine_points: int = 1000
    """Source points (subsample) of that refinement; the winner is then refined at full
    resolution."""
    n_final: int = 2
    """At most this many refinements are continued at full resolution..."""
    tie_ratio: float = 1.05
    """...those whose subsample score is within this factor of the best one."""
    refine_tolerance: float = 1e-5
    """rmse-change stopping threshold of that refinement (metres)."""
    anderson: int = 5
    """Anderson history of the refinements, unless the ICP config sets its own."""
    frame_cloud_points: int = 3000
    """Source points (subsample) in which those normals are fitted."""
    frame_points: int = 300
    """Points whose normals give the dominant-plane frame."""
    frame_neighbours: int = 20
    """Neighbours of a point fitting its normal."""
    frame_tolerance_deg: float = 12.0
    """Normals within this angle support the same dominant axis."""
    duplicate_degrees: float = 5.0
    """Candidate rotations closer than this are merged."""
    seed: int = 0
    """Seed of the subsamples, fixed so a given input always gives the same result."""

    def __post_init__(self) -> None:
        counts = (
            self.hypothesis_points,
            self.coarse_points,
            self.max_translations,
            self.per_rotation,
            self.n_refine,
            self.n_final,
            self.refine_points,
            self.frame_points,
            self.frame_neighbours - 2,
        )
        if (
            min(counts) < 1
            or min(self.coarse_iterations, self.anderson, self.hypothesis_iterations) < 0
        ):
            raise ValueError(f"invalid multi-start settings: {self}")
        if self.n_refine > self.n_coarse:
            raise ValueError(f"n_refine must be <= n_coarse: {self}")
        if (
            min(self.translation_step, self.truncation, self.frame_tolerance_deg, self.tie_ratio)
            <= 0.0
        ):
            raise ValueError(f"multi-start lengths and angles must be > 0: {self}")


@dataclass(frozen=True)
class ICPResult:
    """Outcome of a registration.

    Attributes
    ----------
    transformation : (4, 4) float
        Maps the source onto the target: ``target ~ transform_points(T, source)``.
    fitness : float
        Fraction of source points with a correspondence (Open3D's ``fitness``).
    inlier_rmse : float
        RMS Euclidean distance of the correspondences (Open3D's ``inlier_rmse``).
    n_iterations : int
        Transformation updates performed.
    converged : bool
        The stopping criterion was met within ``max_iterations``.
    score : float
        RMS distance source -> target with outliers counted at the correspondence
        distance (equals ``inlier_rmse`` when ``fitness == 1``); lower is better.
    distances : (n,) float
        Euclidean distance of every transformed source point to its nearest target
        point (exact, outliers included): reuse it for the measures.
    """

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    n_iterations: int
    converged: bool
    score: float
    distances: np.ndarray


def _rigid_fit_batch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted Kabsch of S problems: src, dst (S, k, 3), weights (S, k) -> (S, 4, 4).

    A problem with zero total weight gives the identity.
    """
    total = weights.sum(axis=1)
    valid = total > 0.0
    w = weights / np.where(valid, total, 1.0)[:, None]
    c_src = np.einsum("sk,skj->sj", w, src)
    c_dst = np.einsum("sk,skj->sj", w, dst)
    cov = np.matmul((src - c_src[:, None]).transpose(0, 2, 1) * w[:, None], dst - c_dst[:, None])
    u, _, vt = np.linalg.svd(cov)
    # reflection guard: flip the least significant axis when det(V U^T) < 0
    vt[:, 2] *= np.where(np.linalg.det(np.matmul(u, vt)) < 0.0, -1.0, 1.0)[:, None]
    rot = np.matmul(vt.transpose(0, 2, 1), u.transpose(0, 2, 1))
    out = np.tile(np.eye(4), (len(src), 1, 1))
    out[:, :3, :3] = rot
    out[:, :3, 3] = c_dst - np.einsum("sij,sj->si", rot, c_src)
    out[~valid] = np.eye(4)
    return out


def _rigid_fit_masked(src: np.ndarray, dst: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Unweighted Kabsch of the pairs selected by ``mask`` (n,) -> (4, 4) (fast path)."""
    if not mask.all():
        src, dst = src[mask], dst[mask]
    out = np.eye(4)
    if len(src) == 0:
        return out
    c_src, c_dst = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd(src.T @ dst - len(src) * np.outer(c_src, c_dst))
    if np.linalg.det(u @ vt) < 0.0:
        vt[2] = -vt[2]
    out[:3, :3] = vt.T @ u.T
    out[:3, 3] = c_dst - out[:3, :3] @ c_src
    return out


def rigid_fit(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform (no scale) mapping ``src`` onto ``dst`` (Kabsch/Umeyama).

    Minimises ``sum_i w_i |R src_i + t - dst_i|^2`` over proper rotations (det +1): when
    the best orthogonal matrix would be a reflection, the best rotation is returned.

    Parameters
    ----------
    src, dst : (n, 3) float
        Paired points, n >= 1 (n >= 3 non-collinear for a unique answer).
    weights : (n,) float >= 0 or None
        Per-pair weights, all ones by default; zero total weight gives the identity.

    Returns
    -------
    transform : (4, 4) float
    """
    a = check_points(src, "src")
    b = check_points(dst, "dst")
    if a.shape != b.shape:
        raise ValueError(f"src and dst must have the same shape, got {a.shape} and {b.shape}")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(a),) or not np.all(np.isfinite(w)) or np.any(w < 0.0):
        raise ValueError(f"weights must be ({len(a)},) finite and >= 0, got shape {w.shape}")
    return _rigid_fit_batch(a[None], b[None], w[None])[0]


class _CachedNearest:
    """Exact nearest target points of moving query points, with few tree searches.

    Each point keeps, from where it was last searched (``ref``), its nearest target
    points ``cand`` (sorted; the k nearest within ``radius``, or the 2 nearest) and
    ``bound``, the distance of the last kept one (``radius`` if fewer were found); any
    target point not kept is at least ``bound`` from ``ref``. After a move by ``m``:

    1. if ``|p - cand[0]| + m <= dist(ref, cand[1])``, ``cand[0]`` is still the nearest;
    2. else if the closest kept point is within ``bound - m``, it is the nearest;
    3. else the point is searched again.

    Both tests follow from the triangle inequality, so results are exact. Points with
    no target within twice the correspondence distance stay outliers while they move
    less than that distance.
    """

    def __init__(
        self,
        tree: cKDTree,
        target: np.ndarray,
        max_distance: float,
        k: int = 6,
        radius: float = 0.05,
    ) -> None:
        self._tree, self._k, self._radius = tree, max(k, 2), radius
        self._max, self._far = max_distance, 2.0 * max_distance
        self._padded = np.vstack([target, np.full((1, 3), np.inf)])  # len(target): none
        self._xyz = [np.ascontiguousarray(self._padded[:, i]) for i in range(3)]
        self._none = len(target)
        self._ref = np.empty((0, 3))

    def _search(self, rows: np.ndarray | slice, points: np.ndarray, k: int) -> None:
        q = points[rows]
        dist, cand = self._tree.query(q, k=k, workers=1, distance_upper_bound=self._radius)
        lost = np.isinf(dist[:, 0])
        if lost.any():  # nothing within the radius: the 2 nearest within the far range
            cand[lost], dist[lost] = self._none, np.inf
            far = self._tree.query(q[lost], k=2, workers=1, distance_upper_bound=self._far)
            dist[lost, :2], cand[lost, :2] = far
        cap = np.where(lost, self._far, self._radius)
        self._ref[rows] = q
        self._cand[rows] = self._none
        self._cand[rows, :k] = cand
        self._second[rows] = np.minimum(dist[:, 1], cap)
        self._bound[rows] = np.where(lost, self._second[rows], np.minimum(dist[:, -1], cap))

    def _closest(self, q: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y, z = self._xyz
        d2 = (q[:, 0:1] - x[cand]) ** 2
        d2 += (q[:, 1:2] - y[cand]) ** 2
        d2 += (q[:, 2:3] - z[cand]) ** 2
        rows, best = np.arange(len(q)), d2.argmin(axis=1)
        return np.sqrt(d2[rows, best]), cand[rows, best]

    def _reset(self, points: np.ndarray) -> None:
        n = len(points)
        self._ref = np.empty((n, 3))
        self._cand = np.empty((n, self._k), dtype=np.int64)
        self._second, self._bound = np.empty(n), np.empty(n)
        self._search(slice(None), points, 2)

    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (n,) (inf if no target in range) and target indices (n,) (-1 then)."""
        if len(self._ref) != len(points):
            self._reset(points)
        step = points - self._ref
        moved = np.sqrt(np.einsum("ij,ij->i", step, step))
        index = self._cand[:, 0].copy()
        diff = points - self._padded[index]
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        todo = np.flatnonzero(~(dist + moved <= self._second))  # test 1 failed
        if len(todo):
            d, i = self._closest(points[todo], self._cand[todo])
            dist[todo], index[todo] = d, i
            m, b = moved[todo], self._bound[todo]
            stale = todo[~((d + m <= b) | (np.isinf(d) & (m + self._max < b)))]  # test 2
            if len(stale):
                self._search(stale, points, self._k)
                dist[stale], index[stale] = self._closest(points[stale], self._cand[stale])
        return dist, np.where(index == self._none, -1, index)


def _transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


@dataclass
class _Iterate:
    """A pose with its correspondences and Open3D fitness / rmse."""

    pose: np.ndarray
    moved: np.ndarray
    dist: np.ndarray
    index: np.ndarray
    inlier: np.ndarray
    fitness: float
    rmse: float
    energy: float  # mean squared distance, outliers counted at the correspondence distance


def _evaluate(pose: np.ndarray, src: np.ndarray, nearest: _CachedNearest, max_d: float) -> _Iterate:
    moved = _transform(pose, src)
    dist, index = nearest(moved)
    inlier = dist <= max_d
    count = int(np.count_nonzero(inlier))
    rmse = float(np.sqrt(np.sum(dist[inlier] ** 2) / count)) if count else 0.0
    fitness = count / len(src)
    energy = fitness * rmse**2 + (1.0 - fitness) * max_d**2
    return _Iterate(pose, moved, dist, index, inlier, fitness, rmse, energy)


class _Anderson:
    """Anderson acceleration of the ICP fixed-point map in the 6-D parameters (rotation
    vector, translation) of the pose relative to the initial one (as in Zhang et al.,
    "Fast and Robust Iterative Closest Point", TPAMI 2021)."""

    def __init__(self, history: int, init: np.ndarray) -> None:
        self._history = history
        self._init = init
        self._init_inv = np.linalg.inv(init)
        self.reset()

    def reset(self) -> None:
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._dg: list[np.ndarray] = []
        self._df: list[np.ndarray] = []

    def _params(self, pose: np.ndarray) -> np.ndarray:
        rel = pose @ self._init_inv
        return np.concatenate([_rotation_vector(rel[:3, :3]), rel[:3, 3]])

    def propose(self, current: np.ndarray, plain: np.ndarray) -> np.ndarray:
        """Accelerated pose from the current pose and its plain ICP update."""
        g = self._params(plain)
        f = g - self._params(current)
        if self._last is not None:
            self._dg = [*self._dg, g - self._last[0]][-self._history :]
            self._df = [*self._df, f - self._last[1]][-self._history :]
        self._last = g, f
        if not self._dg:
            return plain
        theta = np.linalg.lstsq(np.column_stack(self._df), f, rcond=None)[0]
        x = g - np.column_stack(self._dg) @ theta
        rel = np.eye(4)
        rel[:3, :3] = _rotation_matrix(x[:3])
        rel[:3, 3] = x[3:]
        return rel @ self._init


def _rotation_vector(rot: np.ndarray) -> np.ndarray:
    """Axis * angle of a (3, 3) rotation (log map; scipy is ~20x slower per call)."""
    skew = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    angle = np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-6:
        return 0.5 * skew
    if angle > np.pi - 1e-3:
        return Rotation.from_matrix(rot).as_rotvec()
    return angle / (2.0 * np.sin(angle)) * skew


def _rotation_matrix(vec: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) of an axis * angle vector (3,) (Rodrigues)."""
    angle = float(np.linalg.norm(vec))
    k = np.array([[0.0, -vec[2], vec[1]], [vec[2], 0.0, -vec[0]], [-vec[1], vec[0], 0.0]])
    if angle < 1e-12:
        return np.eye(3) + k
    k /= angle
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _icp(
    src: np.ndarray, target: np.ndarray, tree: cKDTree, config: ICPConfig, init: np.ndarray
) -> ICPResult:
    max_d = config.max_correspondence_distance
    nearest = _CachedNearest(tree, target, max_d, config.cache_neighbours, config.cache_radius)
    state = _evaluate(init.copy(), src, nearest, max_d)
    accel = _Anderson(config.anderson, init) if config.anderson > 0 else None
    n_iter, converged = 0, False
    while n_iter < config.max_iterations and not converged:
        matched = target[np.where(state.inlier, state.index, 0)]
        plain = _rigid_fit_masked(state.moved, matched, state.inlier) @ state.pose
        pose = plain if accel is None else accel.propose(state.pose, plain)
        new = _evaluate(pose, src, nearest, max_d)
        if accel is not None and pose is not plain and not new.energy <= state.energy:
            accel.reset()  # safeguard: fall back to the plain step
            new = _evaluate(plain, src, nearest, max_d)
        n_iter += 1
        converged = (
            abs(state.fitness - new.fitness) < config.relative_fitness
            and abs(state.rmse - new.rmse) < config.relative_rmse
        )
        state = new
    dist = state.dist.copy()
    far = np.isinf(dist)  # outliers known only to be out of range: measure them
    if far.any():
        dist[far] = tree.query(state.moved[far], k=1, workers=1)[0]
    score = float(np.sqrt(state.energy))
    return ICPResult(state.pose, state.fitness, state.rmse, n_iter, converged, score, dist)


def _check_inputs(
    source: np.ndarray, target_tree: cKDTree, target_points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    src = check_points(source, "source")
    target = check_points(target_points, "target_points")
    check_tree(target_tree, "target_tree", len(target))
    return src, target


def icp(
    source: np.ndarray,
    target_tree: cKDTree,
    target_points: np.ndarray,
    config: ICPConfig = ICPConfig(),
    init: np.ndarray | None = None,
) -> ICPResult:
    """Point-to-point ICP, as Open3D's ``registration_icp``.

    Parameters
    ----------
    source : (n, 3) float
        Cloud to move.
    target_tree : cKDTree of ``target_points`` (built once by the caller)
    target_points : (m, 3) float
    config : ICPConfig
    init : (4, 4) float or None
        Initial transformation; identity (start from the current pose) by default.

    Returns
    -------
    ICPResult
        ``transformation`` maps ``source`` onto the target and includes ``init``.
    """
    src, target = _check_inputs(source, target_tree, target_points)
    pose = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"init must be a finite (4, 4) matrix, got shape {pose.shape}")
    return _icp(src, target, target_tree, config, pose)


# --------------------------------------------------------------------------- global search


def _principal_axes(points: np.ndarray) -> np.ndarray:
    """(3, 3) right-handed principal axes as columns, largest variance first."""
    centred = points - points.mean(axis=0)
    axes = np.linalg.eigh(centred.T @ centred)[1][:, ::-1].copy()
    axes[:, 2] *= np.sign(np.linalg.det(axes))
    return axes


def _main_axis(dirs: np.ndarray, cos_tol: float) -> np.ndarray:
    """Unit axis (sign-free) that the most unit directions (k, 3) are close to."""
    close = np.abs(dirs @ dirs.T) > cos_tol
    members = dirs[close[np.argmax(close.sum(axis=1))]]
    return np.linalg.eigh(members.T @ members)[1][:, -1]


def _dominant_axes(points: np.ndarray, tree: cKDTree, search: MultiStartConfig) -> list:
    """Frame (3, 3) of the most common surface normal direction at ``points`` (k, 3) (a
    board's faces) and the most common one across it (its edges); [] if none."""
    _, index = tree.query(points, k=search.frame_neighbours, workers=1)
    near = tree.data[index] - tree.data[index].mean(axis=1, keepdims=True)
    normals = np.linalg.eigh(np.matmul(near.transpose(0, 2, 1), near))[1][:, :, 0]
    tol = np.deg2rad(search.frame_tolerance_deg)
    first = _main_axis(normals, np.cos(tol))
    rest = normals[np.abs(normals @ first) < np.sin(tol)]
    if len(rest) < 0.05 * len(normals):
        return []
    rest = rest - np.outer(rest @ first, first)
    second = _main_axis(rest / np.linalg.norm(rest, axis=1, keepdims=True), np.cos(tol))
    second -= (second @ first) * first
    second /= np.linalg.norm(second)
    return [np.column_stack([first, second, np.cross(first, second)])]


def _frames(points: np.ndarray, tree: cKDTree, search: MultiStartConfig) -> list[np.ndarray]:
    """Candidate axis frames of a cloud: from dominant normals, then principal axes."""
    rng = np.random.default_rng(search.seed)
    probe = points[rng.choice(len(points), min(search.frame_points, len(points)), replace=False)]
    dominant = _dominant_axes(probe, tree, search) if tree.n > search.frame_neighbours else []
    return [*dominant, _principal_axes(points)]


@dataclass(frozen=True, eq=False)
class TargetIndex:
    """What :func:`robust_register` precomputes about a target; build once per target.

    Attributes
    ----------
    points : (m, 3) float
        The target cloud.
    frames : (f, 3, 3) float
        Axis frame of the target: its dominant surface normals (board faces), else
        its principal axes.
    origin : (3,) float
        Corner of voxel (0, 0, 0) of the lookup grid.
    spacing : float
        Voxel size, metres.
    strides : (3,) int
        Flat index of voxel (i, j, k) is ``strides @ (i, j, k)``; ``upper`` = shape - 1.
    nearest : (V,) int
        Per voxel, index of a target point in the nearest occupied voxel (Euclidean
        distance transform): an approximate nearest neighbour in one array access.
    """

    points: np.ndarray
    frames: np.ndarray
    origin: np.ndarray
    spacing: float
    upper: np.ndarray
    strides: np.ndarray
    nearest: np.ndarray

    @classmethod
    def build(
        cls,
        points: np.ndarray,
        tree: cKDTree | None = None,
        spacing: float = 0.01,
        padding: float = 0.1,
        search: MultiStartConfig | None = None,
    ) -> TargetIndex:
        """Index of ``points`` (m, 3); the grid covers their box grown by ``padding`` and
        its spacing is enlarged if it would exceed 2e6 voxels. A 1 cm grid of a piece of
        furniture has ~1e5-3e5 voxels and builds in tens of milliseconds; finer than
        the thinnest parts (a 2 cm grid misranks hypotheses on thin poles)."""
        pts = check_points(points, "points")
        tree = build_tree(pts) if tree is None else check_tree(tree, "tree", len(pts))
        if not (spacing > 0.0 and padding >= 0.0):
            raise ValueError(f"need spacing > 0 and padding >= 0, got {spacing}, {padding}")
        frames = np.array(_frames(pts, tree, search or MultiStartConfig()))
        origin = pts.min(axis=0) - padding
        size = pts.max(axis=0) + padding - origin
        spacing = max(spacing, float(np.prod(size) / 2e6) ** (1.0 / 3.0))
        shape = np.maximum(np.ceil(size / spacing).astype(np.int64), 1)
        cells = tuple(np.minimum(((pts - origin) / spacing).astype(np.int64), shape - 1).T)
        rep = np.zeros(shape, dtype=np.int64)
        rep[cells] = np.arange(len(pts))
        empty = np.ones(shape, dtype=bool)
        empty[cells] = False
        index = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
        strides = np.array([shape[1] * shape[2], shape[2], 1])
        return cls(pts, frames, origin, spacing, shape - 1, strides, rep[tuple(index)].ravel())

    def _voxels(self, query: np.ndarray) -> np.ndarray:
        cells = ((query - self.origin) / self.spacing).astype(np.int64)
        np.clip(cells, 0, self.upper, out=cells)
        return cells @ self.strides

    def query(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Approximate NN of points (..., 3): distances (...) and indices (...) of a
        target point within about ``spacing * sqrt(3)`` of the nearest one."""
        index = self.nearest[self._voxels(query)]
        diff = query - self.points[index]
        return np.sqrt(np.einsum("...j,...j->...", diff, diff)), index


def candidate_rotations(
    src_frames: list[np.ndarray], dst_frames: np.ndarray, min_degrees: float = 5.0
) -> np.ndarray:
    """(r, 3, 3) rotations taking each source frame onto each target frame with each of
    the 24 axis assignments, rotations within ``min_degrees`` of an earlier one merged."""
    rots = np.concatenate(
        [dst @ AXIS_ROTATIONS @ src.T for dst in dst_frames for src in src_frames]
    )
    traces = np.einsum("aij,bij->ab", rots, rots)  # 1 + 2 cos(angle between a and b)
    close = (traces - 1.0) / 2.0 >= np.cos(np.deg2rad(min_degrees))
    dropped = np.zeros(len(rots), dtype=bool)
    keep = []
    for i in range(len(rots)):
        if not dropped[i]:
            keep.append(i)
            dropped |= close[i]
    return rots[keep]


def _translations(
    rotated: np.ndarray, axes: np.ndarray, box: np.ndarray, search: MultiStartConfig
) -> np.ndarray:
    """(h, 3) translations keeping rotated source points (k, 3) inside the target box
    (2, 3), the box being axis-aligned in the frame ``axes``; a regular grid of spacing
    ``translation_step``, coarsened to at most ``max_translations`` points."""
    coords = rotated @ axes
    lo, hi = box[0] - coords.min(axis=0), box[1] - coords.max(axis=0)
    mid = (lo + hi) / 2
    lo, hi = np.minimum(lo, mid), np.maximum(hi, mid)  # source larger than box: centre it
    step = search.translation_step
    counts = 1 + np.ceil((hi - lo) / step)
    while np.prod(counts) > search.max_translations:
        step *= 1.1
        counts = 1 + np.ceil((hi - lo) / step)
    ticks = [
        np.linspace(a, b, int(n)) if n > 1 else np.array([(a + b) / 2])
        for a, b, n in zip(lo, hi, counts, strict=True)
    ]
    return np.stack(np.meshgrid(*ticks, indexing="ij"), axis=-1).reshape(-1, 3) @ axes.T


def _hypotheses(
    src: np.ndarray, rots: np.ndarray, index: TargetIndex, search: MultiStartConfig
) -> np.ndarray:
    """Best poses (K, 4, 4) of the exhaustive rotation x translation grid, each of the
    best few per rotation first improved by a few trimmed ICP steps on the voxel grid."""
    axes = index.frames[0]
    coords = index.points @ axes
    box = np.stack([coords.min(axis=0), coords.max(axis=0)])
    poses = []
    for rot in rots:
        rotated = src @ rot.T
        shifts = _translations(rotated, axes, box, search)
        moved = rotated[None] + shifts[:, None]
        score = np.minimum(index.query(moved)[0], search.truncation)
        best = np.argsort(score.mean(axis=1), kind="stable")[: search.per_rotation]
        pose = np.tile(np.eye(4), (len(best), 1, 1))
        pose[:, :3, :3], pose[:, :3, 3] = rot, shifts[best]
        poses.append(pose)
    poses = np.concatenate(poses)
    for step in range(search.hypothesis_iterations + 1):
        moved = np.matmul(src[None], poses[:, :3, :3].transpose(0, 2, 1)) + poses[:, None, :3, 3]
        dist, nearest = index.query(moved)
        if step == search.hypothesis_iterations:
            break
        weights = (dist < search.truncation) * 1.0
        poses = _rigid_fit_batch(moved, index.points[nearest], weights) @ poses
    score = np.minimum(dist, search.truncation).mean(axis=1)
    return poses[np.argsort(score, kind="stable")[: search.n_coarse]]


def _batched_icp(
    src: np.ndarray,
    starts: np.ndarray,
    tree: cKDTree,
    target: np.ndarray,
    iterations: int,
    max_d: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact trimmed ICP (pairs within ``max_d``) of S starts on a small source (k, 3) at
    once: poses (S, 4, 4) and RMS distances capped at ``max_d`` (S,)."""
    poses = starts.copy()
    n_starts, k = len(starts), len(src)
    for step in range(iterations + 1):
        moved = np.matmul(src[None], poses[:, :3, :3].transpose(0, 2, 1)) + poses[:, None, :3, 3]
        dist, index = tree.query(moved.reshape(-1, 3), k=1, workers=1, distance_upper_bound=max_d)
        dist = dist.reshape(n_starts, k)
        if step == iterations:
            break
        matched = target[np.minimum(index, len(target) - 1)].reshape(n_starts, k, 3)
        poses = _rigid_fit_batch(moved, matched, np.isfinite(dist) * 1.0) @ poses
    dist = np.minimum(dist, max_d)
    return poses, np.sqrt(np.mean(dist**2, axis=1))


def refine_starts(
    source: np.ndarray,
    target_tree: cKDTree,
    target_points: np.ndarray,
    starts: np.ndarray,
    config: ICPConfig = ICPConfig(),
    search: MultiStartConfig = MultiStartConfig(),
) -> list[ICPResult]:
    """Refine candidate poses ``starts`` (S, 4, 4) of ``source``: an accelerated ICP on a
    fixed subsample of ``search.refine_points`` points from every start, then the best
    (and any within ``tie_ratio`` of it, up to ``n_final``) at full resolution with
    ``config`` (plus Anderson acceleration ``search.anderson`` if ``config`` has none).

    Returns the full-resolution results, best (smallest ``score``) first.
    """
    src, target = _check_inputs(source, target_tree, target_points)
    order = np.random.default_rng(search.seed).permutation(len(src))
    fast = replace(config, anderson=config.anderson or search.anderson)
    loose = replace(fast, relative_rmse=max(fast.relative_rmse, search.refine_tolerance))
    middle = src[order[: search.refine_points]]
    refined = sorted(
        (_icp(middle, target, target_tree, loose, start) for start in starts),
        key=lambda r: r.score,
    )
    finals = [
        r for r in refined[: search.n_final] if r.score <= refined[0].score * search.tie_ratio
    ]
    results = [_icp(src, target, target_tree, fast, r.transformation) for r in finals]
    return sorted(results, key=lambda r: r.score)


def multi_start(
    source: np.ndarray,
    target_tree: cKDTree,
    target_points: np.ndarray,
    search: MultiStartConfig = MultiStartConfig(),
    index: TargetIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Stages 1-2 of :func:`robust_register`: candidate poses (n_coarse, 4, 4) of
    ``source`` whatever its initial pose, best first, and their subsample scores."""
    src, target = _check_inputs(source, target_tree, target_points)
    if index is None:
        index = TargetIndex.build(target, target_tree, search=search)
    elif index.points.shape != target.shape:
        raise ValueError(f"index holds {index.points.shape} points, target {target.shape}")
    order = np.random.default_rng(search.seed).permutation(len(src))
    head = src[order[: search.frame_cloud_points]]
    rots = candidate_rotations(
        _frames(head, build_tree(head), search), index.frames, search.duplicate_degrees
    )
    starts = _hypotheses(src[order[: search.hypothesis_points]], rots, index, search)
    trim = 2.0 * search.truncation
    poses, scores = _batched_icp(
        src[order[: search.coarse_points]],
        starts,
        target_tree,
        target,
        search.coarse_iterations,
        trim,
    )
    ranked = np.argsort(scores, kind="stable")
    return poses[ranked], scores[ranked]


def robust_register(
    source: np.ndarray,
    target_tree: cKDTree,
    target_points: np.ndarray,
    config: ICPConfig = ICPConfig(),
    search: MultiStartConfig = MultiStartConfig(),
    index: TargetIndex | None = None,
) -> ICPResult:
    """Register ``source`` onto the target whatever its initial pose.

    1. Rotations take the source's axis frames (dominant surface normals, i.e. its
       boards' faces and edges, and principal axes) onto the target's with all 24 axis
       assignments. For each, a grid of translations keeping the source inside the
       target's box is scored on a small fixed subsample by the mean truncated
       distance to the target (voxel lookups of :class:`TargetIndex`); the best few
       per rotation take a few trimmed ICP steps on the voxel grid.
    2. The ``n_coarse`` best hypotheses run a batched exact ICP on a subsample
       (:func:`multi_start`).
    3. The ``n_refine`` best are refined by :func:`refine_starts`; the smallest
       ``score`` (RMS distance source -> target, the ICP objective) wins.

    Scores are one-sided because the source is often a part of the target (a partial
    assembly against the full furniture). A source that fits the target in several
    places (one of two identical side panels) may land on any of them.

    Parameters
    ----------
    source : (n, 3) float
    target_tree : cKDTree of ``target_points``
    target_points : (m, 3) float
    config : ICPConfig of the full-resolution refinement
    search : MultiStartConfig
    index : TargetIndex of ``target_points``, built once by the caller (else built here)

    Returns
    -------
    ICPResult
        Of the winning refinement (``n_iterations`` counts its full-resolution updates).
    """
    poses, _ = multi_start(source, target_tree, target_points, search, index)
    return refine_starts(
        source, target_tree, target_points, poses[: search.n_refine], config, search
    )[0]
