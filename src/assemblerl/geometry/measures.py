"""Incompleteness, incorrectness and Chamfer distance between point clouds (Sect. III-E).

All distances are EUCLIDEAN, following the official code (Open3D's
``compute_point_cloud_distance``), not squared as written in the paper's Eqs. (1)-(2):
``d_th = 1.5 cm`` is a distance, not a squared distance.

Nearest neighbours come from a KD-tree (:class:`~assemblerl.geometry.kdtree.PointTree`,
or a :class:`scipy.spatial.cKDTree`); the target tree is built once by the caller
(:func:`build_tree`) and reused across steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from assemblerl.geometry.kdtree import PointTree, Tree


@dataclass(frozen=True)
class MeasureConfig:
    """Thresholds of the measures."""

    d_th: float = 0.015
    """Incorrectness distance threshold in metres (the paper's 1.5 cm, Euclidean)."""


@dataclass(frozen=True)
class Measures:
    """Measures between a partial cloud P^t (registered) and the target cloud P^T.

    Attributes
    ----------
    incompleteness : float
        Mean Euclidean distance from every target point to its nearest partial point.
    incorrectness : int
        Number of partial points farther than ``d_th`` from every target point.
    chamfer : float
        ``mean(partial -> target) + mean(target -> partial)``, Euclidean.
    partial_to_target : float
        Mean Euclidean distance from every partial point to its nearest target point.
    n_partial, n_target : int
        Sizes of the two clouds.
    """

    incompleteness: float
    incorrectness: int
    chamfer: float
    partial_to_target: float
    n_partial: int
    n_target: int


def build_tree(points: np.ndarray) -> PointTree:
    """KD-tree of (n, 3) points for the queries of this package (see
    :mod:`assemblerl.geometry.kdtree` for why pykdtree)."""
    return PointTree(check_points(points))


def check_points(points: np.ndarray, name: str = "points", min_points: int = 1) -> np.ndarray:
    """``points`` as a float64 (n, 3) array; ``ValueError`` on another shape or NaN/inf."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {pts.shape}")
    if len(pts) < min_points:
        raise ValueError(f"{name} needs at least {min_points} points, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name} has non-finite coordinates")
    return pts


def check_tree(tree: Tree, name: str = "tree", n_points: int | None = None) -> Tree:
    """``ValueError`` unless ``tree`` is a 3-D :class:`PointTree` or cKDTree (of
    ``n_points`` points)."""
    if not isinstance(tree, Tree):
        raise ValueError(
            f"{name} must be a PointTree or scipy.spatial.cKDTree, got {type(tree).__name__}"
        )
    if tree.m != 3 or tree.n == 0:
        raise ValueError(f"{name} must hold a non-empty (n, 3) cloud, got ({tree.n}, {tree.m})")
    if n_points is not None and tree.n != n_points:
        raise ValueError(f"{name} holds {tree.n} points but its point array has {n_points}")
    return tree


def nn_distances(query: np.ndarray, tree: Tree) -> np.ndarray:
    """Euclidean distance from every query point to its nearest neighbour in ``tree``.

    Parameters
    ----------
    query : (n, 3) float
    tree : Tree of an (m, 3) cloud, m >= 1

    Returns
    -------
    distances : (n,) float
    """
    pts = check_points(query, "query", min_points=0)
    check_tree(tree)
    if len(pts) == 0:
        return np.empty(0)
    return tree.query(pts, k=1, workers=1)[0]


def incompleteness(target_pts: np.ndarray, partial_tree: Tree) -> float:
    """Incompleteness (paper Eq. 1, Euclidean): mean distance from P^T to P^t.

    Parameters
    ----------
    target_pts : (m, 3) float
        Target cloud P^T.
    partial_tree : Tree of the registered partial cloud P^t
    """
    return float(np.mean(nn_distances(check_points(target_pts, "target_pts"), partial_tree)))


def incorrectness(
    partial_pts: np.ndarray, target_tree: Tree, d_th: float = MeasureConfig.d_th
) -> int:
    """Incorrectness (paper Eq. 2, Euclidean): points of P^t farther than ``d_th`` from P^T.

    Parameters
    ----------
    partial_pts : (n, 3) float
        Registered partial cloud P^t.
    target_tree : Tree of the target cloud P^T
    d_th : float
        Distance threshold in metres; a point counts when its distance is ``> d_th``.
    """
    pts = check_points(partial_pts, "partial_pts", min_points=0)
    check_tree(target_tree, "target_tree")
    if not d_th >= 0.0:
        raise ValueError(f"d_th must be >= 0, got {d_th}")
    if len(pts) == 0:
        return 0
    # any finite bound above d_th keeps the count exact (farther points come back as inf)
    # and lets the tree prune most of the search
    bound = 2.0 * d_th + 1e-12
    dist = target_tree.query(pts, k=1, workers=1, distance_upper_bound=bound)[0]
    return int(np.count_nonzero(dist > d_th))


def chamfer(a: np.ndarray, b: np.ndarray, tree_a: Tree, tree_b: Tree) -> float:
    """Chamfer distance ``mean_a min_b |a-b| + mean_b min_a |a-b|``, Euclidean as the
    official code.

    Parameters
    ----------
    a : (n, 3) float
    b : (m, 3) float
    tree_a, tree_b : Tree of ``a`` and of ``b``
    """
    a = check_points(a, "a")
    b = check_points(b, "b")
    check_tree(tree_a, "tree_a", len(a))
    check_tree(tree_b, "tree_b", len(b))
    return float(np.mean(nn_distances(a, tree_b)) + np.mean(nn_distances(b, tree_a)))


def compute_measures(
    partial_pts: np.ndarray,
    target_pts: np.ndarray,
    target_tree: Tree,
    d_th: float = MeasureConfig.d_th,
    partial_to_target: np.ndarray | None = None,
) -> Measures:
    """All measures of a registered partial cloud against the target, in two NN queries.

    Parameters
    ----------
    partial_pts : (n, 3) float
        Partial cloud P^t, already registered onto the target.
    target_pts : (m, 3) float
        Target cloud P^T.
    target_tree : Tree of ``target_pts`` (built once by the caller)
    d_th : float
        Incorrectness threshold in metres (Euclidean).
    partial_to_target : (n,) float or None
        Known distances from every partial point to its nearest target point, e.g.
        ``ICPResult.distances`` of the registration that produced ``partial_pts``;
        saves one of the two queries. Computed when None.
    """
    partial = check_points(partial_pts, "partial_pts")
    target = check_points(target_pts, "target_pts")
    check_tree(target_tree, "target_tree", len(target))
    if not d_th >= 0.0:
        raise ValueError(f"d_th must be >= 0, got {d_th}")
    if partial_to_target is None:
        to_target = target_tree.query(partial, k=1, workers=1)[0]
    else:
        to_target = np.asarray(partial_to_target, dtype=np.float64)
        if to_target.shape != (len(partial),) or not np.all(np.isfinite(to_target)):
            raise ValueError(
                f"partial_to_target must be finite with shape ({len(partial)},), "
                f"got {to_target.shape}"
            )
    partial_tree = build_tree(partial)
    to_partial = partial_tree.query(target, k=1, workers=1)[0]
    p2t = float(np.mean(to_target))
    t2p = float(np.mean(to_partial))
    return Measures(
        incompleteness=t2p,
        incorrectness=int(np.count_nonzero(to_target > d_th)),
        chamfer=p2t + t2p,
        partial_to_target=p2t,
        n_partial=len(partial),
        n_target=len(target),
    )
