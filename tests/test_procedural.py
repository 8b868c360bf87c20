"""Procedural furniture library and the MJCF exporter (round trip through ``load_mjcf``)."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest
import trimesh

from assemblerl.errors import UnknownFurnitureError
from assemblerl.furniture import procedural
from assemblerl.furniture.export import export_mjcf
from assemblerl.furniture.mjcf import load_mjcf
from assemblerl.furniture.model import Furniture, Part, largest_part
from assemblerl.furniture.procedural import (
    DEFAULT_FURNITURE,
    FAMILIES,
    default_library,
    from_name,
    generate,
)
from assemblerl.geometry.transforms import invert_pose

SEEDS = (0, 1, 2, 3)
CASES = [(family, seed) for family in FAMILIES for seed in SEEDS]
# part-name prefix (kind) -> number of identical parts of that kind
EXPECTED_KINDS = {
    "table": {"top": 1, "leg": 4},
    "chair": {"seat": 1, "leg": 4, "back": 1},
    "stool": {"seat": 1, "leg": (3, 4)},
    "shelf": {"side": 2, "board": (3, 4, 5)},
    "bench": {"seat": 1, "leg": 2, "stretcher": 1},
    "box": {"bottom": 1, "wall": 2, "end": 2},
}


def kind(part_name: str) -> str:
    return re.split(r"[_\d]", part_name)[0]


def world_frame(furniture: Furniture, part: int, site: int) -> np.ndarray:
    p = furniture.parts[part]
    return p.target_pose @ p.sites[site].pose


def real_pairs(furniture: Furniture) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Pairs of real sites on different parts whose target world frames coincide."""
    real = [
        (i, k)
        for i, p in enumerate(furniture.parts)
        for k, s in enumerate(p.sites)
        if not s.is_fake
    ]
    pairs = []
    for n, a in enumerate(real):
        for b in real[n + 1 :]:
            if a[0] != b[0] and np.allclose(
                world_frame(furniture, *a), world_frame(furniture, *b), atol=1e-9, rtol=0
            ):
                pairs.append((a, b))
    return pairs


def same_sites(a: Part, b: Part) -> bool:
    """Same sites (names, fake flags, poses in the part frame to 1e-9), in the same order."""
    if [s.name for s in a.sites] != [s.name for s in b.sites]:
        return False
    pairs = zip(a.sites, b.sites, strict=True)
    return all(np.allclose(s.pose, t.pose, atol=1e-9, rtol=0) for s, t in pairs)


@pytest.fixture(scope="module", params=CASES, ids=[f"{f}-s{s}" for f, s in CASES])
def furniture(request) -> Furniture:
    family, seed = request.param
    return FAMILIES[family](seed)


def test_builds_with_name_part_count_and_seed_part(furniture: Furniture) -> None:
    family, seed = re.match(r"proc_(\w+)_s(\d+)$", furniture.name).groups()
    assert family in FAMILIES and int(seed) in SEEDS
    assert 3 <= furniture.n_parts <= 8
    assert furniture.seed == largest_part(furniture.parts)
    counts: dict[str, int] = {}
    for name in furniture.part_names:
        counts[kind(name)] = counts.get(kind(name), 0) + 1
    expected = EXPECTED_KINDS[family]
    assert set(counts) == set(expected)
    for k, n in counts.items():
        assert n in (expected[k] if isinstance(expected[k], tuple) else (expected[k],))


def test_every_part_has_six_sites_real_first(furniture: Furniture) -> None:
    for part in furniture.parts:
        assert len(part.sites) == 6
        flags = [s.is_fake for s in part.sites]
        assert 1 <= part.n_real_sites < 6
        assert flags == sorted(flags), f"{part.name}: real sites must come first"
        assert all("conn_site" in s.name for s in part.sites)
        assert all("fake" in s.name.split(",")[-1] for s in part.sites if s.is_fake)
        assert len({s.name for s in part.sites}) == 6


def test_real_sites_pair_up_with_matching_labels_and_coinciding_frames(furniture: Furniture):
    pairs = real_pairs(furniture)
    n_real = sum(p.n_real_sites for p in furniture.parts)
    used = [site for pair in pairs for site in pair]
    assert len(used) == n_real == len(set(used)), "each real site is in exactly one pair"
    for (i, k), (j, m) in pairs:
        a, b = furniture.parts[i].sites[k], furniture.parts[j].sites[m]
        assert a.label_matches(b) and b.label_matches(a)
        assert a.group != b.group
        fa, fb = world_frame(furniture, i, k), world_frame(furniture, j, m)
        assert np.abs(fa - fb).max() < 1e-9


def test_joining_paired_sites_reproduces_the_target_pose(furniture: Furniture) -> None:
    """The environment's move: T_free = T_fixed @ S_fixed @ inv(S_free)."""
    for (i, k), (j, m) in real_pairs(furniture):
        for fixed, free in (((i, k), (j, m)), ((j, m), (i, k))):
            pf, pm = furniture.parts[fixed[0]], furniture.parts[free[0]]
            moved = pf.target_pose @ pf.sites[fixed[1]].pose @ invert_pose(pm.sites[free[1]].pose)
            assert np.abs(moved - pm.target_pose).max() < 1e-9


def test_assembly_is_connected(furniture: Furniture) -> None:
    parent = list(range(furniture.n_parts))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for (i, _), (j, _) in real_pairs(furniture):
        parent[root(i)] = root(j)
    assert len({root(i) for i in range(furniture.n_parts)}) == 1


def test_identical_parts_have_identical_meshes_and_sites(furniture: Furniture) -> None:
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(furniture.part_names):
        groups.setdefault(kind(name), []).append(i)
    multi = [g for g in groups.values() if len(g) > 1]
    assert multi, "every family has at least one set of identical parts"
    for group in multi:
        first = furniture.parts[group[0]]
        for i in group[1:]:
            other = furniture.parts[i]
            assert np.array_equal(first.mesh.vertices, other.mesh.vertices)
            assert np.array_equal(first.mesh.faces, other.mesh.faces)
            assert same_sites(first, other), (first.name, other.name)


def test_meshes_are_clean_float32_and_centred(furniture: Furniture) -> None:
    for part in furniture.parts:
        v = np.asarray(part.mesh.vertices)
        assert np.array_equal(v, v.astype(np.float32).astype(float))
        assert part.mesh.is_watertight and part.mesh.volume > 0
        assert np.allclose(part.mesh.bounds.mean(axis=0), 0, atol=1e-6)
        assert 0.005 < part.extents.max() < 2.0


def test_some_target_poses_are_rotated(furniture: Furniture) -> None:
    rotated = [not np.allclose(p.target_pose[:3, :3], np.eye(3)) for p in furniture.parts]
    assert any(rotated)


def test_fake_sites_lie_on_the_surface_away_from_real_sites(furniture: Furniture) -> None:
    for part in furniture.parts:
        real = np.array([s.position for s in part.sites if not s.is_fake])
        fake = np.array([s.position for s in part.sites if s.is_fake])
        _, dist, _ = trimesh.proximity.closest_point_naive(part.mesh, fake)
        assert dist.max() < 1e-6
        assert np.linalg.norm(fake[:, None] - real[None], axis=2).min() > 1e-3


def test_fake_sites_avoid_the_symmetric_images_of_real_sites(furniture: Furniture) -> None:
    """A distractor next to a symmetric image of a real site (a leg's other end) would put
    the part flipped a few cm off its slot: a wrong action no point-cloud reward can see.
    Every distractor is >= 10 % of the part's diagonal from every such image (12.8 % is
    the closest over the 12 default furniture)."""
    from assemblerl.furniture.shape import mesh_symmetries
    from assemblerl.geometry.transforms import transform_points

    for part in furniture.parts:
        real = np.array([s.position for s in part.sites if not s.is_fake])
        fake = np.array([s.position for s in part.sites if s.is_fake])
        if not len(real) or not len(fake):
            continue
        images = np.concatenate([transform_points(g, real) for g in mesh_symmetries(part.mesh)])
        nearest = np.linalg.norm(fake[:, None] - images[None], axis=2).min()
        diagonal = float(np.linalg.norm(part.mesh.extents))
        assert nearest > 0.1 * diagonal, (part.name, nearest)


def test_same_seed_same_furniture_different_seed_different_dimensions() -> None:
    for family, build in FAMILIES.items():
        a, b, c = build(5), build(5), build(6)
        assert a.part_names == b.part_names
        for p, q in zip(a.parts, b.parts, strict=True):
            assert np.array_equal(p.mesh.vertices, q.mesh.vertices)
            assert np.array_equal(p.mesh.faces, q.mesh.faces)
            assert np.array_equal(p.target_pose, q.target_pose)
            assert [s.name for s in p.sites] == [s.name for s in q.sites]
            for s, t in zip(p.sites, q.sites, strict=True):
                assert np.array_equal(s.pose, t.pose)
        seed_a, seed_c = a.seed_part.extents, c.seed_part.extents
        assert not np.allclose(seed_a, seed_c), family


def test_generate_registry_and_default_library() -> None:
    assert len(FAMILIES) >= 6
    table = generate("table")
    assert table.name == DEFAULT_FURNITURE == "proc_table_s0"
    assert table.n_parts == 5 and table.seed_part.name == "top"
    library = default_library(2)
    assert set(library) == {f"proc_{f}_s{s}" for f in FAMILIES for s in (0, 1)}
    assert DEFAULT_FURNITURE in library
    assert all(f.name == name for name, f in library.items())
    assert from_name("proc_shelf_s7").name == "proc_shelf_s7"
    assert procedural.is_procedural_name("proc_box_s12")
    assert not procedural.is_procedural_name("proc_sofa_s0")
    with pytest.raises(UnknownFurnitureError):
        from_name("proc_sofa_s0")


def test_unknown_family_raises_value_error_listing_families() -> None:
    with pytest.raises(ValueError, match="unknown furniture family 'sofa'") as info:
        generate("sofa", 0)
    for family in FAMILIES:
        assert family in str(info.value)


def test_sites_per_part_parameter() -> None:
    f = generate("table", 0, sites_per_part=8)
    assert f.sites_per_part == 8 and all(len(p.sites) == 8 for p in f.parts)
    assert sum(p.n_real_sites for p in f.parts) == 8
    with pytest.raises(ValueError, match="sites_per_part=3"):
        generate("table", 0, sites_per_part=3)  # the top has 4 real sites


@pytest.mark.parametrize("family", list(FAMILIES))
def test_export_round_trip_is_exact(family: str, tmp_path) -> None:
    """Exact comparison, in order: the generated meshes are already what trimesh reads
    back from a binary STL (float32 vertices, merged), so vertices and faces are equal."""
    original = generate(family, 1)
    path = export_mjcf(original, tmp_path / "out")
    assert path == tmp_path / "out" / f"{original.name}.xml"
    loaded = load_mjcf(path, sites_per_part=original.sites_per_part)
    assert loaded.name == original.name
    assert loaded.part_names == original.part_names
    assert loaded.seed == original.seed
    for p, q in zip(original.parts, loaded.parts, strict=True):
        assert np.array_equal(p.mesh.vertices, q.mesh.vertices)
        assert np.array_equal(p.mesh.faces, q.mesh.faces)
        assert np.allclose(p.target_pose, q.target_pose, atol=1e-9, rtol=0)
        assert [s.name for s in p.sites] == [s.name for s in q.sites]
        assert [s.is_fake for s in p.sites] == [s.is_fake for s in q.sites]
        assert [s.group for s in p.sites] == [s.group for s in q.sites]
        for s, t in zip(p.sites, q.sites, strict=True):
            assert np.allclose(s.pose, t.pose, atol=1e-9, rtol=0)


def test_export_leaves_no_temporary_files_and_overwrites(tmp_path) -> None:
    table = generate("table", 0)
    export_mjcf(table, tmp_path)
    export_mjcf(generate("chair", 0), tmp_path)
    again = export_mjcf(table, tmp_path)  # overwrite an earlier export
    assert sorted(os.listdir(tmp_path)) == sorted(
        ["proc_table_s0.xml", "proc_table_s0", "proc_chair_s0.xml", "proc_chair_s0"]
    )
    assert sorted(os.listdir(tmp_path / "proc_table_s0")) == sorted(
        f"{name}.stl" for name in table.part_names
    )
    assert load_mjcf(again).part_names == table.part_names


def test_failed_export_leaves_nothing(tmp_path, monkeypatch) -> None:
    def broken(self, *args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(trimesh.Trimesh, "export", broken)
    with pytest.raises(OSError, match="disk full"):
        export_mjcf(generate("box", 0), tmp_path)
    assert os.listdir(tmp_path) == []
