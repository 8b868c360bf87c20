"""PointTree (pykdtree) against brute force and against scipy's cKDTree conventions."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from assemblerl.geometry.kdtree import PointTree
from assemblerl.geometry.measures import build_tree, check_tree


@pytest.fixture
def cloud() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    data = rng.random((700, 3)) * [0.5, 0.4, 0.02]  # a board's surface-like cloud
    query = data[rng.integers(0, 700, 300)] + rng.normal(0.0, 0.03, (300, 3))
    return data, query


@pytest.mark.parametrize("k", [1, 2, 6])
@pytest.mark.parametrize("bound", [np.inf, 0.02])
def test_matches_brute_force(cloud, k: int, bound: float) -> None:
    data, query = cloud
    dist, index = PointTree(data).query(query, k=k, distance_upper_bound=bound)
    full = cdist(query, data)
    order = np.argsort(full, axis=1)[:, :k]
    want = np.take_along_axis(full, order, axis=1)
    want_index = np.where(want < bound, order, len(data))
    want = np.where(want < bound, want, np.inf)
    if k == 1:
        want, want_index = want[:, 0], want_index[:, 0]
    assert dist.shape == want.shape and index.dtype == np.int64
    np.testing.assert_allclose(dist, want, rtol=1e-12)
    np.testing.assert_array_equal(index, want_index)  # no ties in random data
    ck = cKDTree(data).query(query, k=k, distance_upper_bound=bound)
    np.testing.assert_allclose(dist, ck[0], rtol=1e-12)
    np.testing.assert_array_equal(index, ck[1])


@pytest.mark.parametrize("bound", [np.inf, 0.5])
def test_more_neighbours_than_points_follow_ckdtree(bound: float) -> None:
    data = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    query = np.array([[0.0, 0.0, 0.0], [0.9, 0.1, 0.0]])
    dist, index = PointTree(data).query(query, k=3, distance_upper_bound=bound)
    want = cKDTree(data).query(query, k=3, distance_upper_bound=bound)
    np.testing.assert_allclose(dist, want[0], rtol=1e-12)
    np.testing.assert_array_equal(index, want[1])
    assert np.isinf(dist[:, 2]).all() and (index[:, 2] == 2).all()


def test_batched_and_empty_queries(cloud) -> None:
    data, query = cloud
    tree = PointTree(data)
    batched = query.reshape(3, 100, 3)
    dist, index = tree.query(batched, k=1, workers=1)
    assert dist.shape == (3, 100) and index.shape == (3, 100)
    np.testing.assert_array_equal(index.ravel(), tree.query(query)[1])
    dist, index = tree.query(np.empty((0, 3)), k=4)
    assert dist.shape == (0, 4) and index.shape == (0, 4)


def test_pickles_and_is_a_valid_tree(cloud) -> None:
    data, query = cloud
    tree = build_tree(data)
    assert isinstance(tree, PointTree) and (tree.n, tree.m) == (700, 3)
    copy = pickle.loads(pickle.dumps(tree))
    np.testing.assert_array_equal(copy.query(query)[1], tree.query(query)[1])
    assert check_tree(tree, n_points=700) is tree
    assert check_tree(cKDTree(data), n_points=700) is not None
    with pytest.raises(ValueError, match="PointTree or scipy"):
        check_tree(data)
    with pytest.raises(ValueError, match="non-empty"):
        PointTree(np.empty((0, 3)))
