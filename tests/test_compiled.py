"""The compiled backend (numba) against the numpy code it mirrors: exact nearest
neighbours, the same ICP and voxel-stage results, independent of the thread count."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from assemblerl.geometry.icp import BACKENDS, ICPConfig, icp, resolve_backend
from assemblerl.geometry.kdtree import PointTree
from assemblerl.geometry.multistart import TargetIndex
from assemblerl.geometry.refine import voxel_icp
from assemblerl.geometry.sampling import sample_surface

numba = pytest.importorskip("numba")
compiled = pytest.importorskip("assemblerl.geometry.compiled")


@pytest.fixture(scope="module")
def board() -> np.ndarray:
    """4000 points on the surface of a 40 x 30 x 2 cm board (a part-like cloud)."""
    mesh = trimesh.creation.box(extents=(0.4, 0.3, 0.02))
    return sample_surface(mesh.vertices, mesh.faces, 4000, rng=0)


@pytest.fixture(scope="module")
def target(board) -> compiled.CompiledTarget:
    return compiled.CompiledTarget(board)


def _rigid(seed: int, angle: float, shift: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * angle).as_matrix()
    pose[:3, 3] = rng.normal(size=3) * shift
    return pose


@pytest.mark.parametrize("noise", [0.0005, 0.005, 0.05, 2.0])
def test_nearest_is_bitwise_pykdtree(board, target, noise):
    # near the surface (grid cells), farther (cells left to the KD-tree) and far off
    # the grid entirely
    rng = np.random.default_rng(1)
    queries = board[rng.integers(0, len(board), 5000)] + rng.normal(0.0, noise, (5000, 3))
    dist, idx = target.nearest(queries)
    ref_dist, _ = PointTree(board).query(queries, k=1)
    assert np.array_equal(dist, ref_dist)
    # the index returned is a nearest point (ties may pick another one of equal distance)
    assert np.array_equal(np.linalg.norm(queries - board[idx], axis=1), dist)


@pytest.mark.parametrize("anderson", [0, 5])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icp_matches_numpy_and_recovers_the_transform(board, seed, anderson):
    truth = _rigid(seed, angle=0.08, shift=0.02)
    source = board[::2] @ truth[:3, :3].T + truth[:3, 3]
    tree = PointTree(board)
    results = {
        b: icp(source, tree, board, ICPConfig(anderson=anderson, backend=b))
        for b in ("numpy", "numba")
    }
    a, c = results["numpy"], results["numba"]
    assert np.abs(c.transformation @ truth - np.eye(4)).max() < 1e-6
    assert abs(a.n_iterations - c.n_iterations) <= 1  # the last bits decide at rmse ~1e-16
    assert np.allclose(a.transformation, c.transformation, atol=1e-9)
    assert np.allclose(a.distances, c.distances, atol=1e-9)


def test_icp_with_outliers_matches_numpy(board):
    # half the source far from the target: correspondences within 3 cm only
    truth = _rigid(3, angle=0.03, shift=0.01)
    source = np.vstack([board[:1500], board[1500:3000] + np.array([0.0, 0.0, 0.3])])
    source = source @ truth[:3, :3].T + truth[:3, 3]
    tree = PointTree(board)
    out = [
        icp(source, tree, board, ICPConfig(max_correspondence_distance=0.03, backend=b))
        for b in ("numpy", "numba")
    ]
    assert out[0].n_iterations == out[1].n_iterations
    assert out[0].fitness == out[1].fitness and 0.4 < out[1].fitness < 0.6
    assert np.allclose(out[0].transformation, out[1].transformation, atol=1e-12)
    assert np.allclose(out[0].distances, out[1].distances, atol=1e-12)  # outliers measured


def test_voxel_stage_matches_numpy(board):
    index = TargetIndex.build(board)
    starts = np.stack([_rigid(s, angle=0.2, shift=0.03) for s in range(6)])
    head = board[::8]
    a = voxel_icp(head, starts, index, 30, 1e-3, backend="numpy")
    b = voxel_icp(head, starts, index, 30, 1e-3, backend="numba")
    assert np.allclose(a, b, atol=1e-12)


def test_results_do_not_depend_on_the_thread_count(board, target):
    truth = _rigid(4, angle=0.1, shift=0.02)
    source = board[::3] @ truth[:3, :3].T + truth[:3, 3]
    config = ICPConfig(anderson=5)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = target.icp(source, config, np.eye(4))
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = target.icp(source, config, np.eye(4))
    finally:
        numba.set_num_threads(before)
    assert one.n_iterations == many.n_iterations
    assert np.array_equal(one.transformation, many.transformation)
    assert np.array_equal(one.distances, many.distances)


@pytest.mark.parametrize("step", [1e-5, 1e-3, 2e-2])
def test_remembered_neighbours_stay_exact(board, target, step):
    # queries near the surface (grid cells) and far from it (KD-tree) walk in small,
    # medium and large steps; with the per-point memory every pass must still return
    # pykdtree's distances bitwise, and small steps must be answered from memory, far
    # points included (from their kept nearest target points)
    rng = np.random.default_rng(7)
    n = 3000
    queries = board[rng.integers(0, len(board), n)] + rng.normal(0.0, 0.004, (n, 3))
    far = np.zeros(n, dtype=bool)
    far[::10] = True
    queries[far] += np.array([0.0, 0.0, 0.5])  # off the grid's band
    tree = PointTree(board)
    cache = compiled._new_cache(n)
    ref, ref_lb, far_r = cache[0], cache[2], cache[4]
    dist, idx = np.empty(n), np.empty(n, dtype=np.int64)
    from_memory = np.zeros(n, dtype=int)
    for _ in range(6):
        before = ref.copy()
        compiled._nearest(queries, target.grid, target.tree, dist, idx, *cache)
        from_memory += np.all(ref == before, axis=1)
        assert np.array_equal(dist, tree.query(queries, k=1)[0])
        assert np.array_equal(np.linalg.norm(queries - board[idx], axis=1), dist)
        queries = queries + rng.normal(0.0, step, queries.shape)
    if step <= 1e-3:
        assert from_memory.sum() > n  # most points, most passes
    if step <= 1e-5:  # far ones too, by their kept neighbours (thin shells at 0.5 m)
        assert from_memory[far].sum() > 3 * far.sum()
    assert np.all(ref_lb > 0.0)  # every point remembered (grid and KD-tree alike)
    assert np.all(far_r[far] > 0.0)  # and the far ones keep their nearest


def test_kept_far_neighbours_are_the_nearest_ones(board, target):
    # a far point keeps its FAR_NEIGHBOURS nearest target points, nearest first, and the
    # distance of the last; a target smaller than that keeps all of it (radius inf)
    queries = board[:50] + np.array([0.0, 0.0, 0.5])
    cache = compiled._new_cache(len(queries))
    dist, idx = np.empty(len(queries)), np.empty(len(queries), dtype=np.int64)
    compiled._nearest(queries, target.grid, target.tree, dist, idx, *cache)
    k = compiled.FAR_NEIGHBOURS
    expected_d, expected_i = PointTree(board).query(queries, k=k)
    perm = target.tree[1]
    assert np.array_equal(np.sort(perm[cache[3]], axis=1), np.sort(expected_i, axis=1))
    assert np.array_equal(cache[4], expected_d[:, -1])
    small = compiled.CompiledTarget(board[:5])
    cache = compiled._new_cache(len(queries))
    compiled._nearest(queries, small.grid, small.tree, dist, idx, *cache)
    assert np.all(np.isinf(cache[4]))
    assert np.array_equal(dist, PointTree(board[:5]).query(queries, k=1)[0])


@pytest.mark.parametrize("seed", [0, 5])
def test_icp_is_the_same_with_and_without_remembered_neighbours(board, target, seed):
    truth = _rigid(seed, angle=0.1, shift=0.03)
    source = np.vstack([board[::3], board[1::7] + np.array([0.0, 0.0, 0.2])])
    source = source @ truth[:3, :3].T + truth[:3, 3]
    results = {}
    for remember in (False, True):
        compiled.REMEMBER = remember
        try:
            results[remember] = target.icp(source, ICPConfig(anderson=5), np.eye(4))
        finally:
            compiled.REMEMBER = True
    a, b = results[False], results[True]
    assert a.n_iterations == b.n_iterations > 5
    assert np.array_equal(a.transformation, b.transformation)
    assert np.array_equal(a.distances, b.distances)


def test_targets_are_kept_by_content(board):
    first = compiled.compiled_target(board)
    assert compiled.compiled_target(board.copy()) is first  # another array, same cloud
    assert compiled.compiled_target(board + 0.1) is not first


def test_backend_names():
    assert set(BACKENDS) == {"auto", "numpy", "numba"}
    assert resolve_backend("auto") == "numba"  # numba is installed here
    assert resolve_backend("numpy") == "numpy"
    with pytest.raises(ValueError, match=r"unknown ICP backend 'gpu'.*numba"):
        ICPConfig(backend="gpu")


def test_a_target_changed_in_place_is_compiled_anew(board):
    """A writeable target is looked up by content each call: moved in place, it is a
    new cloud (the identity shortcut would keep the stale one)."""
    cloud = board.copy()
    source = board[::4].copy()
    config = ICPConfig(backend="numba")
    icp(source, PointTree(cloud), cloud, config)
    cloud += [0.5, 0.0, 0.0]
    moved = icp(source, PointTree(cloud), cloud, config)
    reference = icp(source, PointTree(cloud), cloud, ICPConfig(backend="numpy"))
    np.testing.assert_allclose(moved.transformation, reference.transformation, atol=1e-9)
    assert moved.transformation[0, 3] == pytest.approx(0.5, abs=1e-6)
    # a read-only array owning its data (as the scorers' P^T) is taken by identity
    frozen = board.copy()
    frozen.setflags(write=False)
    assert compiled.compiled_target(frozen) is compiled.compiled_target(frozen)
