"""Incompleteness, incorrectness and Chamfer distance against brute force (Euclidean)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from assemblerl.geometry.kdtree import PointTree
from assemblerl.geometry.measures import (
    MeasureConfig,
    chamfer,
    compute_measures,
    incompleteness,
    incorrectness,
    nn_distances,
)


@pytest.fixture
def clouds() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return rng.normal(size=(60, 3)) * 0.05, rng.normal(size=(80, 3)) * 0.05


def test_zero_on_identical_clouds(clouds) -> None:
    a, _ = clouds
    tree = cKDTree(a)
    assert incompleteness(a, tree) == 0.0
    assert incorrectness(a, tree, 0.0) == 0
    assert chamfer(a, a, tree, tree) == 0.0
    m = compute_measures(a, a, tree)
    assert (m.incompleteness, m.incorrectness, m.chamfer, m.partial_to_target) == (0, 0, 0, 0)


@pytest.mark.parametrize("make_tree", [cKDTree, PointTree])
def test_match_brute_force(clouds, make_tree) -> None:
    partial, target = clouds
    d = cdist(partial, target)  # Euclidean, not squared
    p2t, t2p = d.min(axis=1), d.min(axis=0)
    d_th = float(np.median(p2t))
    tp, tt = make_tree(partial), make_tree(target)
    np.testing.assert_allclose(nn_distances(partial, tt), p2t, rtol=1e-12)
    assert incompleteness(target, tp) == pytest.approx(t2p.mean(), rel=1e-12)
    assert incorrectness(partial, tt, d_th) == np.count_nonzero(p2t > d_th)
    assert chamfer(partial, target, tp, tt) == pytest.approx(p2t.mean() + t2p.mean(), rel=1e-12)
    m = compute_measures(partial, target, tt, d_th)
    assert m.incompleteness == pytest.approx(t2p.mean(), rel=1e-12)
    assert m.partial_to_target == pytest.approx(p2t.mean(), rel=1e-12)
    assert m.chamfer == pytest.approx(p2t.mean() + t2p.mean(), rel=1e-12)
    assert m.incorrectness == np.count_nonzero(p2t > d_th)
    assert (m.n_partial, m.n_target) == (60, 80)
    reused = compute_measures(partial, target, tt, d_th, partial_to_target=p2t)
    assert reused == m


def test_incorrectness_counts_exactly() -> None:
    target = np.zeros((1, 3))
    distances = np.array([0.0, 0.01, 0.0149, 0.0151, 0.02, 0.0299, 0.0301, 1.0, 10.0])
    partial = np.outer(distances, [1.0, 0.0, 0.0])
    assert MeasureConfig().d_th == 0.015
    assert incorrectness(partial, cKDTree(target)) == 6  # strictly farther than 1.5 cm
    assert incorrectness(partial, cKDTree(target), 0.03) == 3
    assert compute_measures(partial, target, cKDTree(target)).incorrectness == 6
    assert incorrectness(np.empty((0, 3)), cKDTree(target)) == 0


def test_distances_are_euclidean_not_squared() -> None:
    target, partial = np.zeros((1, 3)), np.array([[0.1, 0.0, 0.0]])
    m = compute_measures(partial, target, cKDTree(target))
    assert m.incompleteness == pytest.approx(0.1)
    assert m.chamfer == pytest.approx(0.2)


def test_bad_shapes_raise(clouds) -> None:
    a, b = clouds
    tree = cKDTree(b)
    with pytest.raises(ValueError):
        nn_distances(a[:, :2], tree)
    with pytest.raises(ValueError):
        nn_distances(a, cKDTree(a[:, :2]))
    with pytest.raises(ValueError):
        chamfer(a, b, cKDTree(b), tree)  # tree_a is not a tree of a
    with pytest.raises(ValueError):
        compute_measures(a, b, cKDTree(a))
    with pytest.raises(ValueError):
        compute_measures(a, b, tree, partial_to_target=np.zeros(3))
    with pytest.raises(ValueError):
        incorrectness(a, tree, -1.0)
    with pytest.raises(ValueError):
        incompleteness(np.full((2, 3), np.nan), tree)
