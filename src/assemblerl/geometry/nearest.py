"""Exact nearest neighbours of moving query points with few tree searches.

:class:`CachedNearest` answers the nearest-target-point queries of an ICP loop exactly
while skipping most KD-tree searches once the pose moves little.
"""

from __future__ import annotations

import numpy as np

from assemblerl.geometry.kdtree import Tree


class CachedNearest:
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
    less than that distance. A point searched again after moving more than ``motion``
    since its last search keeps only its 2 nearest (a cheaper search: while the pose
    still moves fast the k nearest would be stale at the next step anyway).
    """

    def __init__(
        self,
        tree: Tree,
        target: np.ndarray,
        max_distance: float,
        k: int = 6,
        radius: float = 0.05,
        motion: float = np.inf,
    ) -> None:
        self._tree, self._k, self._radius, self._motion = tree, max(k, 2), radius, motion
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
                fast = moved[stale] > self._motion  # still moving fast: 2 nearest only
                for rows, k in ((stale[fast], 2), (stale[~fast], self._k)):
                    if len(rows):
                        self._search(rows, points, k)
                dist[stale], index[stale] = self._closest(points[stale], self._cand[stale])
        return dist, np.where(index == self._none, -1, index)
