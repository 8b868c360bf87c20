"""Area-weighted uniform sampling of points on triangle meshes.

The paper (Sect. III-E) samples a FIXED number of points from the mesh of the partial
assembly, so attaching a part spreads the same number of points over more area; the
density change is part of the reward's behaviour. :class:`PartSampler` reproduces that:
it precomputes every part's face table once and then draws ``n`` points over the union
of any set of posed parts, area-weighted, deterministically for a given seed.

Why hand-written rather than :func:`trimesh.sample.sample_surface`: trimesh recomputes
the per-face edge vectors and the cumulative area table of the whole mesh on every call
and samples one mesh at a time, so the union of posed parts would need a concatenated
(copied, transformed) mesh per environment step. Here the tables are built once per part
in its own frame (rigid poses preserve area) and only the drawn points are transformed.
The face areas themselves come from trimesh.

The face lookup and the barycentric combination run compiled with numba when it is
installed (:mod:`assemblerl.geometry.compiled_sampling`); the random numbers are numpy's
either way and the points are bitwise the same.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
import trimesh

from assemblerl.geometry.icp import resolve_backend

Seed = int | np.random.Generator | None


class MeshLike(Protocol):
    """Anything with ``vertices`` (V, 3) and ``faces`` (F, 3), e.g. :class:`trimesh.Trimesh`."""

    vertices: np.ndarray
    faces: np.ndarray


@dataclass(frozen=True, eq=False)
class FaceTable:
    """Per-face data of one triangle mesh, in the mesh's own frame.

    Attributes
    ----------
    origins : (F, 3) float
        First vertex of every face.
    edges : (F, 2, 3) float
        Edge vectors ``v1 - v0`` and ``v2 - v0`` of every face.
    cumulative_area : (F,) float
        Running sum of the face areas; the last entry is the total area.
    """

    origins: np.ndarray
    edges: np.ndarray
    cumulative_area: np.ndarray

    @classmethod
    def from_arrays(cls, vertices: np.ndarray, faces: np.ndarray) -> FaceTable:
        """Build the table of a mesh.

        Parameters
        ----------
        vertices : (V, 3) float
        faces : (F, 3) int
            Indices into ``vertices``; ``F >= 1``.

        Raises
        ------
        ValueError
            On wrong shapes, out-of-range indices or a non-finite area.
        """
        verts = np.asarray(vertices, dtype=np.float64)
        tris = np.asarray(faces)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {verts.shape}")
        if tris.ndim != 2 or tris.shape[1] != 3 or len(tris) == 0:
            raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {tris.shape}")
        if not np.issubdtype(tris.dtype, np.integer):
            raise ValueError(f"faces must be integer indices, got dtype {tris.dtype}")
        if tris.min() < 0 or tris.max() >= len(verts):
            raise ValueError(
                f"face indices must lie in [0, {len(verts)}), got [{tris.min()}, {tris.max()}]"
            )
        corners = verts[tris]  # (F, 3, 3)
        cumulative = np.cumsum(trimesh.triangles.area(corners))
        if not np.isfinite(cumulative[-1]):
            raise ValueError("mesh has a non-finite surface area")
        edges = corners[:, 1:] - corners[:, :1]
        return cls(corners[:, 0].copy(), edges, cumulative)

    @classmethod
    def from_mesh(cls, mesh: MeshLike) -> FaceTable:
        """Build the table of a :class:`trimesh.Trimesh` (or anything with vertices/faces)."""
        return cls.from_arrays(mesh.vertices, mesh.faces)

    @property
    def area(self) -> float:
        """Total surface area."""
        return float(self.cumulative_area[-1])

    @cached_property
    def buckets(self) -> np.ndarray:
        """Bucket table of the compiled face lookup (built on first use)."""
        from assemblerl.geometry.compiled_sampling import face_buckets

        return face_buckets(self.cumulative_area)

    def draw(self, n: int, rng: np.random.Generator, backend: str = "auto") -> np.ndarray:
        """``n`` uniform points on the surface, in the mesh frame.

        ``backend``: ``"numpy"``, ``"numba"`` or ``"auto"`` (numba when it can be
        imported), as :attr:`~assemblerl.geometry.icp.ICPConfig.backend`; the points
        are the same with either.

        Returns
        -------
        points : (n, 3) float
        """
        if n == 0:
            return np.empty((0, 3))
        if self.area <= 0.0:
            raise ValueError("cannot sample a mesh with zero surface area")
        cum = self.cumulative_area
        keys = rng.random(n) * cum[-1]
        if resolve_backend(backend) == "numba":
            from assemblerl.geometry.compiled_sampling import draw_faces

            return draw_faces(cum, self.buckets, self.origins, self.edges, keys, rng.random((n, 2)))
        # face i is hit when cum[i-1] <= u < cum[i]: probability area_i / total area
        face = np.searchsorted(cum, keys, side="right")
        np.minimum(face, len(cum) - 1, out=face)
        uv = rng.random((n, 2))
        outside = uv.sum(axis=1) > 1.0  # fold the unit square onto the triangle
        uv[outside] = 1.0 - uv[outside]
        edges = self.edges[face]
        return self.origins[face] + uv[:, :1] * edges[:, 0] + uv[:, 1:] * edges[:, 1]


def _rng(seed: Seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _check_count(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"number of points must be a non-negative integer, got {n!r}")
    return int(n)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: Seed = None) -> np.ndarray:
    """Area-weighted uniform sample of a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    n : int
        Number of points.
    rng : numpy Generator, int seed or None

    Returns
    -------
    points : (n, 3) float
        Points on the surface, in the frame of ``vertices``.
    """
    return FaceTable.from_arrays(vertices, faces).draw(_check_count(n), _rng(rng))


class PartSampler:
    """Fixed-size, area-weighted point clouds of sets of posed rigid parts.

    The face tables of all parts are computed once. :meth:`sample` first splits the
    ``n`` points among the chosen parts with one multinomial draw over their areas, then
    draws faces inside each part by its cumulative area table: together this is exactly
    area-weighted uniform sampling of the union of the parts' surfaces.

    Determinism: the cloud depends only on the set of parts, their poses, ``n`` and the
    seed (parts are put in increasing index order first, so the order they are given in
    does not matter).

    Parameters
    ----------
    meshes : sequence of meshes (``vertices`` (V, 3), ``faces`` (F, 3)), one per part,
        each in its part frame.
    backend : str
        Of :meth:`FaceTable.draw` (same points with any).
    """

    def __init__(self, meshes: Sequence[MeshLike], backend: str = "auto") -> None:
        if len(meshes) == 0:
            raise ValueError("PartSampler needs at least one mesh")
        self.backend = resolve_backend(backend)
        self._tables = tuple(FaceTable.from_mesh(m) for m in meshes)
        self._areas = np.array([t.area for t in self._tables])
        self._areas.setflags(write=False)

    @property
    def n_parts(self) -> int:
        return len(self._tables)

    @property
    def areas(self) -> np.ndarray:
        """(n_parts,) float surface area of every part."""
        return self._areas

    def _order(self, parts: Sequence[int], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        index = np.asarray(parts, dtype=np.int64).reshape(-1)
        pose = np.asarray(poses, dtype=np.float64)
        if len(index) == 0:
            raise ValueError("need at least one part to sample")
        if index.min() < 0 or index.max() >= self.n_parts:
            raise ValueError(f"part indices must lie in [0, {self.n_parts}), got {index.tolist()}")
        if len(np.unique(index)) != len(index):
            raise ValueError(f"part indices must be distinct, got {index.tolist()}")
        if pose.shape != (len(index), 4, 4):
            raise ValueError(f"poses must have shape ({len(index)}, 4, 4), got {pose.shape}")
        order = np.argsort(index)
        return index[order], pose[order]

    def sample_labeled(
        self, parts: Sequence[int], poses: np.ndarray, n: int, seed: Seed = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`sample`, also returning the part index of every point.

        Returns
        -------
        points : (n, 3) float
            Grouped by part, parts in increasing index order.
        labels : (n,) int
            Part index of every point.
        """
        n = _check_count(n)
        index, pose = self._order(parts, poses)
        areas = self._areas[index]
        total = areas.sum()
        if not total > 0.0:
            raise ValueError(f"parts {index.tolist()} have zero total surface area")
        rng = _rng(seed)
        counts = rng.multinomial(n, areas / total)
        points = np.empty((n, 3))
        start = 0
        for part, matrix, count in zip(index, pose, counts, strict=True):
            local = self._tables[part].draw(int(count), rng, self.backend)
            points[start : start + count] = local @ matrix[:3, :3].T + matrix[:3, 3]
            start += count
        return points, np.repeat(index, counts)

    def sample(
        self, parts: Sequence[int], poses: np.ndarray, n: int, seed: Seed = None
    ) -> np.ndarray:
        """``n`` points spread area-weighted over the union of the posed parts.

        Parameters
        ----------
        parts : sequence of k distinct part indices
        poses : (k, 4, 4) float
            Pose of every part in ``parts`` (same order), mapping the part frame to the
            world frame.
        n : int
            Total number of points, whatever the number of parts.
        seed : int, numpy Generator or None
            Same seed, parts and poses give the same cloud.

        Returns
        -------
        points : (n, 3) float
        """
        return self.sample_labeled(parts, poses, n, seed)[0]
