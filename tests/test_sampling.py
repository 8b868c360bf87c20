"""Area-weighted surface sampling of single meshes and of unions of posed parts."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from assemblerl.geometry.sampling import FaceTable, PartSampler, sample_surface
from assemblerl.geometry.transforms import random_pose, transform_points


def _surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Distance of every point to the mesh, by trimesh's exact point-triangle closest
    point against every face (``trimesh.proximity`` would need the optional rtree)."""
    tris = np.repeat(mesh.triangles[None], len(points), axis=0).reshape(-1, 3, 3)
    query = np.repeat(points, len(mesh.faces), axis=0)
    closest = trimesh.triangles.closest_point(tris, query)
    return np.linalg.norm(closest - query, axis=1).reshape(len(points), -1).min(axis=1)


@pytest.fixture
def parts() -> list[trimesh.Trimesh]:
    """Three parts of known areas: 2*(1*2 + 1*3 + 2*3) = 22, 6 * 0.25 = 1.5, and a
    non-convex, unevenly triangulated sphere-ish mesh."""
    return [
        trimesh.creation.box((1.0, 2.0, 3.0)),
        trimesh.creation.box((0.5, 0.5, 0.5)),
        trimesh.creation.icosphere(subdivisions=2, radius=0.3),
    ]


def test_sample_surface_on_surface_and_deterministic(parts: list[trimesh.Trimesh]) -> None:
    mesh = parts[2]
    a = sample_surface(mesh.vertices, mesh.faces, 300, 7)
    b = sample_surface(mesh.vertices, mesh.faces, 300, np.random.default_rng(7))
    c = sample_surface(mesh.vertices, mesh.faces, 300, 8)
    assert a.shape == (300, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert _surface_distance(mesh, a).max() < 1e-9


def test_sample_surface_area_weighted() -> None:
    # two triangles, areas 1 and 3: the fractions of points must follow the areas
    vertices = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 2, 1.0]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    n = 20000
    points = sample_surface(vertices, faces, n, 0)
    share = np.mean(points[:, 2] > 0.5)
    assert abs(share - 0.75) < 4 * np.sqrt(0.75 * 0.25 / n)


@pytest.mark.parametrize(
    ("vertices", "faces", "n"),
    [
        (np.zeros((4, 2)), np.array([[0, 1, 2]]), 10),
        (np.zeros((4, 3)), np.array([[0, 1, 2.0]]), 10),
        (np.zeros((4, 3)), np.array([[0, 1, 4]]), 10),
        (np.zeros((4, 3)), np.zeros((0, 3), dtype=int), 10),
        (np.eye(3), np.array([[0, 1, 2]]), -1),
    ],
)
def test_sample_surface_rejects_bad_input(vertices, faces, n) -> None:
    with pytest.raises(ValueError):
        sample_surface(vertices, faces, n, 0)


def test_zero_area_mesh_cannot_be_sampled() -> None:
    table = FaceTable.from_arrays(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError):
        table.draw(5, np.random.default_rng(0))


def test_part_sampler_fixed_total_and_deterministic(parts: list[trimesh.Trimesh]) -> None:
    sampler = PartSampler(parts)
    rng = np.random.default_rng(0)
    poses = np.stack([random_pose(rng) for _ in parts])
    for chosen in ([0], [0, 1], [0, 1, 2]):
        cloud = sampler.sample(chosen, poses[chosen], 1000, seed=3)
        assert cloud.shape == (1000, 3)
        np.testing.assert_array_equal(cloud, sampler.sample(chosen, poses[chosen], 1000, seed=3))
        assert not np.allclose(cloud, sampler.sample(chosen, poses[chosen], 1000, seed=4))
    # the order in which the parts are given does not matter
    np.testing.assert_array_equal(
        sampler.sample([2, 0], poses[[2, 0]], 500, seed=1),
        sampler.sample([0, 2], poses[[0, 2]], 500, seed=1),
    )


def test_part_sampler_counts_follow_areas(parts: list[trimesh.Trimesh]) -> None:
    sampler = PartSampler(parts)
    np.testing.assert_allclose(sampler.areas[:2], [22.0, 1.5])
    n = 20000
    _, labels = sampler.sample_labeled([0, 1, 2], np.tile(np.eye(4), (3, 1, 1)), n, seed=0)
    expected = sampler.areas / sampler.areas.sum()
    counts = np.bincount(labels, minlength=3)
    assert counts.sum() == n
    sigma = np.sqrt(expected * (1 - expected) / n)
    assert np.all(np.abs(counts / n - expected) < 4 * sigma)


def test_part_sampler_density_drops_when_a_part_is_added(parts: list[trimesh.Trimesh]) -> None:
    sampler = PartSampler(parts)
    poses = np.tile(np.eye(4), (3, 1, 1))
    alone = sampler.sample_labeled([1], poses[:1], 1000, seed=0)[1]
    joined = sampler.sample_labeled([0, 1], poses[:2], 1000, seed=0)[1]
    assert np.sum(alone == 1) == 1000
    assert np.sum(joined == 1) < 150  # 1.5 / 23.5 of the same 1000 points


def test_points_lie_on_posed_parts_and_move_with_the_pose(parts: list[trimesh.Trimesh]) -> None:
    sampler = PartSampler(parts)
    rng = np.random.default_rng(5)
    poses = np.stack([random_pose(rng) for _ in parts])
    points, labels = sampler.sample_labeled([0, 1, 2], poses, 600, seed=2)
    for i, mesh in enumerate(parts):
        posed = mesh.copy().apply_transform(poses[i])
        assert _surface_distance(posed, points[labels == i]).max() < 1e-9
    # same seed, parts moved by a common rigid motion: the cloud moves with them
    motion = random_pose(rng)
    moved = sampler.sample([0, 1, 2], motion @ poses, 600, seed=2)
    np.testing.assert_allclose(moved, transform_points(motion, points), atol=1e-12)


@pytest.mark.parametrize(
    ("chosen", "pose_count"),
    [([0, 0], 2), ([3], 1), ([-1], 1), ([], 0), ([0, 1], 1)],
)
def test_part_sampler_rejects_bad_parts(parts, chosen, pose_count) -> None:
    sampler = PartSampler(parts)
    with pytest.raises(ValueError):
        sampler.sample(chosen, np.tile(np.eye(4), (pose_count, 1, 1)), 10, seed=0)


def _uneven_mesh(n_faces: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A triangle soup of very uneven areas (some zero) over a few orders of magnitude,
    like the paper's meshes (tens of thousands of faces, a few large ones)."""
    rng = np.random.default_rng(seed)
    vertices = rng.normal(size=(3 * n_faces, 3)) * rng.lognormal(0.0, 2.0, (3 * n_faces, 1))
    faces = np.arange(3 * n_faces).reshape(-1, 3)
    degenerate = rng.random(n_faces) < 0.05  # zero area: two corners equal
    faces[degenerate, 2] = faces[degenerate, 1]
    return vertices, faces


@pytest.mark.parametrize(("n_faces", "seed"), [(1, 0), (7, 1), (500, 2), (40_000, 3)])
def test_compiled_draw_is_bitwise_the_numpy_draw(n_faces, seed) -> None:
    pytest.importorskip("numba")
    table = FaceTable.from_arrays(*_uneven_mesh(n_faces, seed))
    for n in (1, 999, 20_000):
        a = table.draw(n, np.random.default_rng(seed), backend="numpy")
        b = table.draw(n, np.random.default_rng(seed), backend="numba")
        assert np.array_equal(a, b)


def test_compiled_face_lookup_is_searchsorted_at_the_edges() -> None:
    # keys exactly on cumulative areas (faces of zero area repeat them), at 0, at the
    # total and between buckets: the face picked is searchsorted's, clipped
    compiled_sampling = pytest.importorskip("assemblerl.geometry.compiled_sampling")
    rng = np.random.default_rng(4)
    areas = rng.lognormal(0.0, 3.0, 3000)
    areas[rng.random(3000) < 0.1] = 0.0
    cum = np.cumsum(areas)
    buckets = compiled_sampling.face_buckets(cum)
    keys = np.concatenate(
        [cum, np.nextafter(cum, 0.0), np.nextafter(cum, np.inf), [0.0], rng.random(5000) * cum[-1]]
    )
    keys = keys[keys <= cum[-1]]
    n_faces = len(cum)
    origins = np.arange(n_faces, dtype=np.float64)[:, None] * np.ones(3)
    points = compiled_sampling.draw_faces(
        cum, buckets, origins, np.zeros((n_faces, 2, 3)), keys, np.zeros((len(keys), 2))
    )
    expected = np.minimum(np.searchsorted(cum, keys, side="right"), n_faces - 1)
    assert np.array_equal(points[:, 0].astype(np.int64), expected)


def test_part_sampler_same_cloud_with_either_backend(parts) -> None:
    pytest.importorskip("numba")
    poses = np.stack([random_pose(np.random.default_rng(i)) for i in range(3)])
    a = PartSampler(parts, "numpy").sample_labeled([0, 1, 2], poses, 5000, seed=3)
    b = PartSampler(parts, "numba").sample_labeled([0, 1, 2], poses, 5000, seed=3)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
