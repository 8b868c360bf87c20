"""Exact nearest neighbours in a fixed 3-D cloud: the KD-tree every measure and ICP uses.

:class:`PointTree` answers the queries this package makes (k nearest, optionally within
a distance bound) with the subset of :class:`scipy.spatial.cKDTree`'s API it needs, so
any function taking a tree accepts either. It wraps :mod:`pykdtree` rather than scipy:
on this package's queries (5000-10000 surface points, queries on or near the surface)
pykdtree returns the same neighbours a median 1.6x faster on one thread, and spreads a
query over the cores with OpenMP (2.1x on 2 cores); ``benchmarks/kdtree_bench.py`` prints
the ratios. Results do not depend on the number of threads (each query point is
answered on its own), so runs stay reproducible; ``OMP_NUM_THREADS`` sets it.

Ties (two target points at exactly the same distance) may be broken differently than
by cKDTree; distances are the same.
"""

from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree
from scipy.spatial import cKDTree


class PointTree:
    """KD-tree of an (n, 3) cloud with cKDTree's ``query`` conventions.

    :param points: (n, 3) float64 cloud, n >= 1 (copied).
    :param leafsize: points per leaf (32 measured fastest on these clouds).
    """

    def __init__(self, points: np.ndarray, leafsize: int = 32) -> None:
        self.data = np.array(points, dtype=np.float64, order="C")
        if self.data.ndim != 2 or len(self.data) == 0:
            raise ValueError(f"PointTree needs a non-empty (n, d) array, got {self.data.shape}")
        self.data.setflags(write=False)
        self.n, self.m = self.data.shape
        self._tree = KDTree(self.data, leafsize=leafsize)

    def __reduce__(self) -> tuple:  # pickled by its points (the C tree is not picklable)
        return (PointTree, (self.data,))

    def query(
        self,
        x: np.ndarray,
        k: int = 1,
        distance_upper_bound: float = np.inf,
        workers: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices of the ``k`` nearest points of every row of ``x``
        (shape ``x.shape[:-1]`` for k = 1, else with a last axis of k), nearest first.
        Neighbours not within ``distance_upper_bound`` (strictly) come back as distance
        inf and index ``n``, as with cKDTree. ``workers`` is accepted for cKDTree
        compatibility and ignored (see the module docstring for threads)."""
        del workers
        pts = np.asarray(x, dtype=np.float64)
        out = (*pts.shape[:-1], *(() if k == 1 else (k,)))
        flat = np.ascontiguousarray(pts.reshape(-1, self.m))
        if len(flat) == 0:
            return np.empty(out), np.empty(out, dtype=np.int64)
        bound = None if np.isinf(distance_upper_bound) else float(distance_upper_bound)
        dist, index = self._tree.query(flat, k=k, distance_upper_bound=bound)
        index = index.astype(np.int64)
        if k > self.n:
            # without a bound pykdtree fills the missing neighbours with garbage (huge
            # distances, index 2**32 - 1): make them cKDTree's inf and n
            missing = index >= self.n
            dist[missing], index[missing] = np.inf, self.n
        return dist.reshape(out), index.reshape(out)


Tree = PointTree | cKDTree
"""A tree any function of this package accepts."""
