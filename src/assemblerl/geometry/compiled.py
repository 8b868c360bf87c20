"""The ICP loops compiled with numba: the numpy code's results, 1.7-3.7x faster per score.

:func:`assemblerl.geometry.icp.icp` (and the coarse-to-fine stages of
:mod:`assemblerl.geometry.refine`) run here when the ICP config's ``backend`` resolves to
``"numba"`` (the default ``"auto"`` does when numba is installed, as it is with the
package). Semantics are those of the numpy loop, step for step: Open3D's stopping rule,
Anderson acceleration with its safeguard, the reflection-guarded Kabsch fit; the voxel
stage of :func:`~assemblerl.geometry.refine.voxel_icp` likewise.

Why hand-written rather than a library: the numpy loop spends most of its time in
Python between small array operations and in one KD-tree call per iteration, and
neither pykdtree nor scipy's cKDTree can be called from compiled code. So the nearest
neighbours are compiled too, and stay exact:

* a KD-tree of the target (:func:`_build_tree`, :func:`_knn`); its distances are
  computed with the same formula as pykdtree's and agree with it bitwise;
* a grid of candidate lists (:func:`_build_grid`): for a query ``q`` in a cell of side
  ``h`` whose centre ``c`` has its nearest target point ``t``, ``|q - NN(q)| <= |q - t|
  <= U``, the largest distance from ``t`` to the cell, so ``NN(q)`` is among the target
  points within ``U`` of the cell; those are the cell's list. Cells farther than
  ``band`` from the target, cells with too many candidates and queries off the grid
  use the KD-tree;
* within one ICP loop every point remembers where it was last searched, its nearest
  target point then, and a radius around that place free of other target points (the
  second nearest in its cell's list or the cell's limit ``U``, whichever is closer; the
  second nearest by the KD-tree off the grid). While the point stays within that
  radius minus its distance to the remembered neighbour, the neighbour is still the
  nearest (triangle inequality) and no search is made. Late ICP iterations move points
  by fractions of a millimetre, so most of their passes cost one distance per point:
  scores of the paper's audit states are 1.01-1.35x faster, with the same results
  (session 11; ``python benchmarks/compiled_bench.py --only remember``). Far from the
  target that radius is thin, so a point the KD-tree answered also keeps its
  ``FAR_NEIGHBOURS`` nearest target points: the nearest of them is its nearest while
  the point stays within the last one's distance minus its motion (session 12);
* the pass over the points is one sequential loop; only the KD-tree searches run in
  parallel, when a pass has many (see :func:`_nearest` for why it is written out as it
  is). Session 12's rewrite of the pass (and the kept far neighbours) made the ICP loop
  1.2-3.2x faster on the ICP calls of the audit states, every result bitwise the same
  (``python benchmarks/compiled_bench.py --only against --against 72a1307 --wrong 2``).

Every sum is sequential and every point is answered on its own, so results do not
depend on the number of threads. Ties (two target points at exactly the same distance)
may be broken differently than by pykdtree, as with cKDTree; distances are the same. On
a flat valley of the ICP objective (a board sliding on its face) a difference in the
last bit can move the iteration at which the stopping rule holds:
``benchmarks/compiled_bench.py`` prints how often that happened.

Costs: compiling takes about a minute in a fresh environment; numba caches the machine
code (in ``__pycache__`` beside this file, or its user cache directory where that is
read-only), after which loading takes about a second. Building the grid of
a target cloud takes about a second (once per target; :func:`compiled_target` keeps the
last few); its memory is the lists plus 4 bytes per cell for the limits the remembered
neighbours use (at most 16 MB); an ICP loop's memory of neighbours is about 100 bytes
per source point.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections import OrderedDict

import numpy as np

from assemblerl.geometry.icp import ICPConfig, ICPResult

try:  # numba is a dependency of the package; without it the numpy loops run
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

STACK = 128
"""Depth of the KD-tree search stack (a balanced tree of 1e6 points needs 40)."""
LEAF_SIZE = 12
"""Points per KD-tree leaf."""
MAX_CANDIDATES = 4096
"""A grid cell with more candidates than this is left to the KD-tree."""
FAR_NEIGHBOURS = 8
"""A point off the grid remembers this many nearest target points (see :func:`_nearest`)."""
PARALLEL_SEARCHES = 256
"""A nearest-neighbour pass with at least this many KD-tree searches (points off the
grid) spreads them over numba's threads; fewer run in the calling thread, where they
cost less than starting the threads would."""
REMEMBER = True
"""Whether the ICP loop remembers every point's nearest neighbour between its passes
(see the module docstring). Speed only: results are the same either way (read at each
call, so a benchmark or test can compare)."""


def available() -> bool:
    """Whether numba can be imported (the compiled loops can run)."""
    return numba is not None


if numba is not None:
    if "NUMBA_THREADING_LAYER" not in os.environ:
        # numba's OpenMP layer and pykdtree's bundled OpenMP runtime spin against each
        # other (pykdtree then runs about 2x slower); the workqueue layer does not
        numba.config.THREADING_LAYER = "workqueue"
    _THREADS = os.environ.get("OMP_NUM_THREADS", "")
    if _THREADS.isdigit() and int(_THREADS) >= 1:
        # one knob for both: a process told to use one core (an experiment worker)
        # keeps numba on one too
        numba.set_num_threads(min(int(_THREADS), numba.config.NUMBA_NUM_THREADS))

    jit = njit(cache=True, fastmath=False)
    jit_inline = njit(cache=True, fastmath=False, inline="always")
    jit_parallel = njit(cache=True, fastmath=False, parallel=True)

    # ------------------------------------------------------------------- KD-tree

    @jit
    def _build_tree(points, leafsize):
        """Nodes with bounding boxes; a leaf holds a contiguous range of the reordered
        points. Returns (pts reordered, perm to original indices, lo, hi, left, right,
        start, end)."""
        n = points.shape[0]
        perm = np.arange(n)
        maxnodes = 2 * (n // max(leafsize // 2, 1) + 1) + 1
        lo = np.empty((maxnodes, 3))
        hi = np.empty((maxnodes, 3))
        left = np.full(maxnodes, -1, dtype=np.int64)
        right = np.full(maxnodes, -1, dtype=np.int64)
        start = np.zeros(maxnodes, dtype=np.int64)
        end = np.zeros(maxnodes, dtype=np.int64)
        stack = np.empty(maxnodes, dtype=np.int64)
        nnodes = 1
        start[0], end[0] = 0, n
        stack[0] = 0
        sp = 1
        while sp > 0:
            sp -= 1
            node = stack[sp]
            s, e = start[node], end[node]
            for d in range(3):
                lo[node, d] = np.inf
                hi[node, d] = -np.inf
            for i in range(s, e):
                p = perm[i]
                for d in range(3):
                    v = points[p, d]
                    lo[node, d] = min(lo[node, d], v)
                    hi[node, d] = max(hi[node, d], v)
            if e - s <= leafsize:
                continue
            dim = 0
            width = hi[node, 0] - lo[node, 0]
            for d in range(1, 3):
                if hi[node, d] - lo[node, d] > width:
                    width = hi[node, d] - lo[node, d]
                    dim = d
            if width <= 0.0:
                continue  # all points equal: a leaf
            sub = perm[s:e].copy()
            vals = np.empty(e - s)
            for i in range(e - s):
                vals[i] = points[sub[i], dim]
            order = np.argsort(vals, kind="mergesort")
            for i in range(e - s):
                perm[s + i] = sub[order[i]]
            mid = s + (e - s) // 2
            a, b = nnodes, nnodes + 1
            nnodes += 2
            left[node], right[node] = a, b
            start[a], end[a] = s, mid
            start[b], end[b] = mid, e
            stack[sp] = a
            stack[sp + 1] = b
            sp += 2
        pts = np.empty((n, 3))
        for i in range(n):
            for d in range(3):
                pts[i, d] = points[perm[i], d]
        return (
            pts,
            perm,
            lo[:nnodes].copy(),
            hi[:nnodes].copy(),
            left[:nnodes].copy(),
            right[:nnodes].copy(),
            start[:nnodes].copy(),
            end[:nnodes].copy(),
        )

    @jit_inline
    def _gap2(q, low, high):
        """Squared distance of q to the interval [low, high]."""
        v = low - q
        if v > 0.0:
            return v * v
        v = q - high
        return v * v if v > 0.0 else 0.0

    @jit_inline
    def _box_distance2(q0, q1, q2, lo, hi, node):
        """Squared distance of a point to a node's bounding box."""
        return (
            _gap2(q0, lo[node, 0], hi[node, 0])
            + _gap2(q1, lo[node, 1], hi[node, 1])
            + _gap2(q2, lo[node, 2], hi[node, 2])
        )

    @jit
    def _knn(q0, q1, q2, k, bound2, tree, best_d2, best_i, snode, sdist):
        """The k nearest points strictly within sqrt(bound2) of q: fills best_d2
        (squared, ascending) and best_i (original indices, -1 when none); returns how
        many were found."""
        pts, perm, lo, hi, left, right, start, end = tree
        for j in range(k):
            best_d2[j] = bound2
            best_i[j] = -1
        snode[0] = 0
        sdist[0] = _box_distance2(q0, q1, q2, lo, hi, 0)
        sp = 1
        while sp > 0:
            sp -= 1
            node = snode[sp]
            if sdist[sp] >= best_d2[k - 1]:
                continue
            while left[node] >= 0:
                a, b = left[node], right[node]
                da = _box_distance2(q0, q1, q2, lo, hi, a)
                db = _box_distance2(q0, q1, q2, lo, hi, b)
                if da <= db:
                    near, far, dn, df = a, b, da, db
                else:
                    near, far, dn, df = b, a, db, da
                if df < best_d2[k - 1]:
                    snode[sp] = far
                    sdist[sp] = df
                    sp += 1
                if dn >= best_d2[k - 1]:
                    node = -1
                    break
                node = near
            if node < 0:
                continue
            for i in range(start[node], end[node]):
                x = q0 - pts[i, 0]
                y = q1 - pts[i, 1]
                z = q2 - pts[i, 2]
                d2 = x * x + y * y + z * z
                if d2 < best_d2[k - 1]:
                    j = k - 1
                    while j > 0 and best_d2[j - 1] > d2:
                        best_d2[j] = best_d2[j - 1]
                        best_i[j] = best_i[j - 1]
                        j -= 1
                    best_d2[j] = d2
                    best_i[j] = perm[i]
        found = 0
        for j in range(k):
            if best_i[j] >= 0:
                found += 1
        return found

    @jit
    def _radius_collect(q0, q1, q2, r2, tree, out, snode):
        """Tree-order indices of all points within sqrt(r2) of q (at most len(out)
        stored); returns how many there are."""
        pts, _, lo, hi, left, right, start, end = tree
        count = 0
        sp = 1
        snode[0] = 0
        while sp > 0:
            sp -= 1
            node = snode[sp]
            if _box_distance2(q0, q1, q2, lo, hi, node) > r2:
                continue
            if left[node] >= 0:
                snode[sp] = left[node]
                snode[sp + 1] = right[node]
                sp += 2
                continue
            for i in range(start[node], end[node]):
                x = q0 - pts[i, 0]
                y = q1 - pts[i, 1]
                z = q2 - pts[i, 2]
                if x * x + y * y + z * z <= r2:
                    if count < out.shape[0]:
                        out[count] = i
                    count += 1
        return count

    # ------------------------------------------------------------------- the grid

    @jit
    def _keep_near_box(out, n, cell, origin, h, limit, pts):
        """Keep (in place, sorted) the candidates within ``limit`` of the cell's box."""
        kept = 0
        limit2 = limit * limit
        for j in range(n):
            t = out[j]
            d2 = 0.0
            for d in range(3):
                low = origin[d] + cell[d] * h
                v = pts[t, d]
                if v < low:
                    d2 += (low - v) ** 2
                elif v > low + h:
                    d2 += (v - low - h) ** 2
            if d2 <= limit2:
                out[kept] = t
                kept += 1
        out[:kept].sort()
        return kept

    @jit
    def _cell_candidates(
        index, dims, origin, h, band, tree, target, out, best_d2, best_i, snode, sdist
    ):
        """Candidate list (tree-order indices) of grid cell ``index`` into ``out``: its
        length (-1 when the cell is left to the KD-tree: farther than ``band`` from the
        target, or too many candidates) and the distance from the cell beyond which
        every target point not in the list lies."""
        cell = np.empty(3, dtype=np.int64)
        cell[0] = index // (dims[1] * dims[2])
        cell[1] = (index // dims[2]) % dims[1]
        cell[2] = index % dims[2]
        centre = np.empty(3)
        for d in range(3):
            centre[d] = origin[d] + (cell[d] + 0.5) * h
        found = _knn(
            centre[0], centre[1], centre[2], 1, band * band, tree, best_d2, best_i, snode, sdist
        )
        if found == 0:
            return -1, 0.0
        # U: the largest distance from the centre's nearest point t to the cell, a bound
        # of every query's nearest distance in it; every candidate lies within U of the
        # box, hence within U + h*sqrt(3)/2 of the centre
        u2 = 0.0
        for d in range(3):
            e = abs(target[best_i[0], d] - centre[d]) + 0.5 * h
            u2 += e * e
        limit = math.sqrt(u2) + 1e-9
        reach = (limit + 0.5 * h * math.sqrt(3.0) + 1e-9) ** 2
        n = _radius_collect(centre[0], centre[1], centre[2], reach, tree, out, snode)
        if n > out.shape[0]:
            return -1, 0.0
        return _keep_near_box(out, n, cell, origin, h, limit, tree[0]), limit

    @jit
    def _search_buffers():
        """Scratch arrays of one thread's k-NN searches (k <= ``FAR_NEIGHBOURS``): best
        distances, best indices, and the node and distance stacks."""
        best_d2 = np.empty(FAR_NEIGHBOURS)
        best_i = np.empty(FAR_NEIGHBOURS, dtype=np.int64)
        return best_d2, best_i, np.empty(STACK, dtype=np.int64), np.empty(STACK)

    @jit
    def _grid_chunk(c, chunks, dims, origin, h, band, tree, target, counts, start, lists, limits):
        """One chunk of cells of a grid pass: their candidate counts (``lists`` empty)
        or, in the second pass, their candidate lists and limits (rounded down to
        float32, so still a bound)."""
        fill = len(lists) > 0
        n_cells = len(counts)
        best_d2, best_i, snode, sdist = _search_buffers()
        out = np.empty(MAX_CANDIDATES, dtype=np.int64)
        for index in range(c * n_cells // chunks, (c + 1) * n_cells // chunks):
            if fill and counts[index] <= 0:
                continue
            m, limit = _cell_candidates(
                index, dims, origin, h, band, tree, target, out, best_d2, best_i, snode, sdist
            )
            if not fill:
                counts[index] = m
                continue
            for j in range(m):
                lists[start[index] + j] = out[j]
            limits[index] = np.float32(limit * (1.0 - 1e-6))

    @jit_parallel
    def _build_grid(origin, h, dims, band, tree, target):
        """Candidate lists of every cell: (start (cells + 1,), indices (tree order),
        near (cells,) bool, limits (cells,) float32: every target point not in a
        cell's list is farther than that from the cell)."""
        n_cells = dims[0] * dims[1] * dims[2]
        counts = np.full(n_cells, -1, dtype=np.int64)
        start = np.zeros(n_cells + 1, dtype=np.int64)
        chunks = 256
        none = np.empty(0, dtype=np.int32)
        limits = np.zeros(n_cells, dtype=np.float32)
        for c in prange(chunks):
            _grid_chunk(c, chunks, dims, origin, h, band, tree, target, counts, start, none, limits)
        for index in range(n_cells):
            start[index + 1] = start[index] + max(counts[index], 0)
        lists = np.empty(start[n_cells], dtype=np.int32)
        if len(lists):
            for c in prange(chunks):
                _grid_chunk(
                    c, chunks, dims, origin, h, band, tree, target, counts, start, lists, limits
                )
        return start, lists, counts >= 0, limits

    @jit
    def _nearest(moved, grid, tree, dist, idx, ref, ref_t, ref_lb, far_t, far_r):
        """Exact nearest target point of every row of ``moved`` into dist, idx (original
        indices), with the per-point cache ``ref``, ``ref_t``, ``ref_lb``, ``far_t``,
        ``far_r`` (:func:`_new_cache`; empty arrays for none; arrays, not a tuple:
        numba's parallel loops did not write through a tuple).

        The cache: for every point, where it was last searched (``ref``), its nearest
        target point then (``ref_t``, tree order) and a distance ``lb`` from ``ref``
        within which no other target point lies (``ref_lb``, 0 when unset: the second
        nearest in the cell's list or the cell's limit, whichever is closer; the second
        nearest by the KD-tree off the grid). A point that moved by ``m`` from ``ref``
        and is within ``lb - m`` of that target point still has it as its nearest
        (triangle inequality), so its distance is computed without a search; the
        distance is the same expression as a search's, so results do not change.

        Far from the target that radius is thin (many target points lie at nearly the
        same distance), so a point searched by the KD-tree also keeps its
        ``FAR_NEIGHBOURS`` nearest target points (``far_t``, tree order) and the distance
        of the last of them (``far_r``; 0 when unset): every other target point is at
        least ``far_r`` from ``ref``, hence at least ``far_r - m`` from the point, so the
        nearest of the kept ones is the nearest if it lies within ``far_r - m``. Late ICP
        iterations move points by fractions of a millimetre, often within that margin.

        One sequential pass answers the remembered points and the points on the grid;
        the rest take the KD-tree (:func:`_search_far`), in parallel when there are
        ``PARALLEL_SEARCHES`` or more. Why the pass is written out in this loop rather
        than as an inlined per-point function: that form, with its early returns, ran
        several times slower sequentially (why, we did not establish; numba's reference
        counting of the grid's arrays, kept per point, is our guess), and the scan
        keeps the second nearest without a branch (``min``/``max`` give the same values
        as the branches, without their mispredictions). Both, with the kept far
        neighbours, are session 12's speed-up of the loop (module docstring)."""
        origin, inv_h, dims, start, lists, near, limits, inverse = grid
        pts, perm = tree[0], tree[1]
        cached = ref_lb.shape[0] > 0
        n_kept = min(FAR_NEIGHBOURS, pts.shape[0])
        n = moved.shape[0]
        far = np.empty(n, dtype=np.int64)
        n_far = 0
        for i in range(n):
            p0, p1, p2 = moved[i, 0], moved[i, 1], moved[i, 2]
            if cached and ref_lb[i] > 0.0:
                x = p0 - ref[i, 0]
                y = p1 - ref[i, 1]
                z = p2 - ref[i, 2]
                m = math.sqrt(x * x + y * y + z * z)
                t = ref_t[i]
                x = p0 - pts[t, 0]
                y = p1 - pts[t, 1]
                z = p2 - pts[t, 2]
                d = math.sqrt(x * x + y * y + z * z)
                if d + m + 1e-12 <= ref_lb[i]:  # the margin covers the rounding of d and m
                    dist[i] = d
                    idx[i] = perm[t]
                    continue
                if far_r[i] > 0.0:
                    best = np.inf
                    arg = -1
                    for j in range(n_kept):
                        t = far_t[i, j]
                        x = p0 - pts[t, 0]
                        y = p1 - pts[t, 1]
                        z = p2 - pts[t, 2]
                        d2 = x * x + y * y + z * z
                        if d2 < best:
                            best = d2
                            arg = t
                    d = math.sqrt(best)
                    if d + m + 1e-12 <= far_r[i]:
                        dist[i] = d
                        idx[i] = perm[arg]
                        continue
            fx = math.floor((p0 - origin[0]) * inv_h)
            fy = math.floor((p1 - origin[1]) * inv_h)
            fz = math.floor((p2 - origin[2]) * inv_h)
            if 0.0 <= fx < dims[0] and 0.0 <= fy < dims[1] and 0.0 <= fz < dims[2]:
                cell = (int(fx) * dims[1] + int(fy)) * dims[2] + int(fz)
                if near[cell]:
                    best = np.inf
                    second = np.inf
                    arg = -1
                    for j in range(start[cell], start[cell + 1]):
                        t = lists[j]
                        x = p0 - pts[t, 0]
                        y = p1 - pts[t, 1]
                        z = p2 - pts[t, 2]
                        d2 = x * x + y * y + z * z
                        second = min(second, max(best, d2))
                        if d2 < best:
                            best = d2
                            arg = t
                    dist[i] = math.sqrt(best)
                    idx[i] = perm[arg]
                    if cached:
                        ref[i, 0], ref[i, 1], ref[i, 2] = p0, p1, p2
                        ref_t[i] = arg
                        ref_lb[i] = min(math.sqrt(second), np.float64(limits[cell]))
                        far_r[i] = 0.0
                    continue
            far[n_far] = i
            n_far += 1
        cache = (ref, ref_t, ref_lb, far_t, far_r)
        if n_far >= PARALLEL_SEARCHES:
            _search_far_parallel(far[:n_far], moved, tree, inverse, dist, idx, *cache)
        elif n_far > 0:
            _search_far(0, n_far, far, moved, tree, inverse, dist, idx, *cache)

    @jit
    def _search_far(lo, hi, far, moved, tree, inverse, dist, idx, ref, ref_t, ref_lb, far_t, far_r):
        """KD-tree searches of the points ``far[lo:hi]`` of :func:`_nearest` (with a
        cache, of the ``FAR_NEIGHBOURS`` nearest, which it keeps)."""
        n_target = tree[0].shape[0]
        cached = ref_lb.shape[0] > 0 and n_target > 1
        k = min(FAR_NEIGHBOURS, n_target) if cached else 1
        best_d2, best_i, snode, sdist = _search_buffers()
        for f in range(lo, hi):
            i = far[f]
            p0, p1, p2 = moved[i, 0], moved[i, 1], moved[i, 2]
            _knn(p0, p1, p2, k, np.inf, tree, best_d2, best_i, snode, sdist)
            dist[i] = math.sqrt(best_d2[0])
            idx[i] = best_i[0]
            if cached:
                ref[i, 0], ref[i, 1], ref[i, 2] = p0, p1, p2
                ref_t[i] = inverse[best_i[0]]
                ref_lb[i] = math.sqrt(best_d2[1])
                for j in range(k):
                    far_t[i, j] = inverse[best_i[j]]
                # every target point not kept is at least the last kept one's distance
                # away; when all are kept, none is left out
                far_r[i] = math.sqrt(best_d2[k - 1]) if k < n_target else np.inf

    @jit_parallel
    def _search_far_parallel(
        far, moved, tree, inverse, dist, idx, ref, ref_t, ref_lb, far_t, far_r
    ):
        """:func:`_search_far` of all of ``far`` in chunks over numba's threads (each
        point is answered on its own, so results do not depend on the threads)."""
        n = far.shape[0]
        chunks = 8
        for c in prange(chunks):
            _search_far(
                c * n // chunks,
                (c + 1) * n // chunks,
                far,
                moved,
                tree,
                inverse,
                dist,
                idx,
                ref,
                ref_t,
                ref_lb,
                far_t,
                far_r,
            )

    @jit
    def _new_cache(n):
        """A cache of :func:`_nearest` for n points, empty (every point searched);
        n = 0 for no cache."""
        return (
            np.empty((n, 3)),
            np.zeros(n, dtype=np.int64),
            np.zeros(n),
            np.empty((n, FAR_NEIGHBOURS), dtype=np.int64),
            np.zeros(n),
        )

    # ------------------------------------------------------------------- ICP pieces

    @jit
    def _transform(pose, src, out):
        for i in range(src.shape[0]):
            x, y, z = src[i, 0], src[i, 1], src[i, 2]
            for a in range(3):
                out[i, a] = x * pose[a, 0] + y * pose[a, 1] + z * pose[a, 2] + pose[a, 3]

    @jit
    def _stats(dist, max_d):
        """Open3D's fitness and inlier rmse, and the energy (mean squared distance,
        outliers counted at ``max_d``)."""
        count = 0
        total = 0.0
        for i in range(dist.shape[0]):
            if dist[i] <= max_d:
                count += 1
                total += dist[i] * dist[i]
        rmse = math.sqrt(total / count) if count else 0.0
        fitness = count / dist.shape[0]
        return fitness, rmse, fitness * rmse * rmse + (1.0 - fitness) * max_d * max_d

    @jit
    def _kabsch(n, c_src, c_dst, cross):
        """Rigid transform from n pairs' centroids and sum of outer products src x dst."""
        out = np.eye(4)
        cov = np.empty((3, 3))
        for a in range(3):
            for b in range(3):
                cov[a, b] = cross[a, b] - n * (c_src[a] * c_dst[b])
        u, _, vt = np.linalg.svd(cov)
        if np.linalg.det(u @ vt) < 0.0:  # reflection guard
            for b in range(3):
                vt[2, b] = -vt[2, b]
        rot = vt.T @ u.T
        for a in range(3):
            for b in range(3):
                out[a, b] = rot[a, b]
            out[a, 3] = c_dst[a] - (
                rot[a, 0] * c_src[0] + rot[a, 1] * c_src[1] + rot[a, 2] * c_src[2]
            )
        return out

    @jit
    def _fit_pairs(moved, target, dist, idx, max_d):
        """Unweighted Kabsch of the pairs within ``max_d`` (identity when none)."""
        n = 0
        c_src = np.zeros(3)
        c_dst = np.zeros(3)
        cross = np.zeros((3, 3))
        for i in range(moved.shape[0]):
            if dist[i] <= max_d:
                n += 1
                t = idx[i]
                for a in range(3):
                    c_src[a] += moved[i, a]
                    c_dst[a] += target[t, a]
                    for b in range(3):
                        cross[a, b] += moved[i, a] * target[t, b]
        if n == 0:
            return np.eye(4)
        c_src /= n
        c_dst /= n
        return _kabsch(n, c_src, c_dst, cross)

    @jit
    def _rotvec_near_pi(m):
        """Rotation vector of m by the quaternion route (scipy's ``as_rotvec``)."""
        dec = np.array([m[0, 0], m[1, 1], m[2, 2], m[0, 0] + m[1, 1] + m[2, 2]])
        choice = int(np.argmax(dec))
        q = np.empty(4)
        if choice != 3:
            i = choice
            j = (i + 1) % 3
            k = (j + 1) % 3
            q[i] = 1.0 - dec[3] + 2.0 * m[i, i]
            q[j] = m[j, i] + m[i, j]
            q[k] = m[k, i] + m[i, k]
            q[3] = m[k, j] - m[j, k]
        else:
            q[0] = m[2, 1] - m[1, 2]
            q[1] = m[0, 2] - m[2, 0]
            q[2] = m[1, 0] - m[0, 1]
            q[3] = 1.0 + dec[3]
        q /= np.sqrt(np.sum(q * q))
        if q[3] < 0.0:
            q = -q
        norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
        angle = 2.0 * math.atan2(norm, q[3])
        if angle <= 1e-3:
            a2 = angle * angle
            scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
        else:
            scale = angle / math.sin(angle / 2.0)
        return scale * q[:3]

    @jit
    def _rotation_vector(rot):
        """As :func:`assemblerl.geometry.icp._rotation_vector`."""
        skew = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
        angle = math.acos(min(max((rot[0, 0] + rot[1, 1] + rot[2, 2] - 1.0) / 2.0, -1.0), 1.0))
        if angle < 1e-6:
            return 0.5 * skew
        if angle > math.pi - 1e-3:
            return _rotvec_near_pi(rot)
        return angle / (2.0 * math.sin(angle)) * skew

    @jit
    def _rotation_matrix(vec):
        """As :func:`assemblerl.geometry.icp._rotation_matrix` (Rodrigues)."""
        angle = math.sqrt(vec[0] * vec[0] + vec[1] * vec[1] + vec[2] * vec[2])
        k = np.array([[0.0, -vec[2], vec[1]], [vec[2], 0.0, -vec[0]], [-vec[1], vec[0], 0.0]])
        if angle < 1e-12:
            return np.eye(3) + k
        k /= angle
        return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)

    @jit
    def _params(pose, init_inv):
        rel = pose @ init_inv
        out = np.empty(6)
        out[:3] = _rotation_vector(rel[:3, :3].copy())
        out[3:] = rel[:3, 3]
        return out

    @jit
    def _evaluate(pose, src, grid, tree, target, moved, dist, idx, max_d, cache):
        _transform(pose, src, moved)
        _nearest(moved, grid, tree, dist, idx, *cache)
        return _stats(dist, max_d)

    @jit
    def _icp_loop(
        src, target, grid, tree, init, max_d, max_iter, rel_fit, rel_rmse, history, remember
    ):
        """The loop of :func:`assemblerl.geometry.icp._icp`, step for step."""
        n = src.shape[0]
        moved, dist, idx = np.empty((n, 3)), np.empty(n), np.empty(n, dtype=np.int64)
        moved_n, dist_n, idx_n = np.empty((n, 3)), np.empty(n), np.empty(n, dtype=np.int64)
        pose = init.copy()
        cache = _new_cache(n if remember else 0)  # every evaluation moves the same points
        fit, rmse, energy = _evaluate(pose, src, grid, tree, target, moved, dist, idx, max_d, cache)
        width = max(history, 1)
        init_inv = np.linalg.inv(init)
        dg = np.zeros((6, width))
        df = np.zeros((6, width))
        n_hist = 0
        has_last = False
        last_g = np.zeros(6)
        last_f = np.zeros(6)
        n_iter = 0
        converged = False
        while n_iter < max_iter and not converged:
            plain = _fit_pairs(moved, target, dist, idx, max_d) @ pose
            trial = plain
            accelerated = False
            if history > 0:  # Anderson acceleration (icp._Anderson)
                g = _params(plain, init_inv)
                f = g - _params(pose, init_inv)
                if has_last:
                    if n_hist == width:
                        for c in range(width - 1):
                            dg[:, c] = dg[:, c + 1]
                            df[:, c] = df[:, c + 1]
                        n_hist -= 1
                    dg[:, n_hist] = g - last_g
                    df[:, n_hist] = f - last_f
                    n_hist += 1
                last_g[:] = g
                last_f[:] = f
                has_last = True
                if n_hist > 0:
                    rcond = 2.220446049250313e-16 * max(6, n_hist)  # numpy's default
                    theta = np.linalg.lstsq(np.ascontiguousarray(df[:, :n_hist]), f, rcond)[0]
                    x = g - np.ascontiguousarray(dg[:, :n_hist]) @ theta
                    rel = np.eye(4)
                    rel[:3, :3] = _rotation_matrix(x[:3].copy())
                    rel[:3, 3] = x[3:]
                    trial = rel @ init
                    accelerated = True
            fit_n, rmse_n, energy_n = _evaluate(
                trial, src, grid, tree, target, moved_n, dist_n, idx_n, max_d, cache
            )
            if accelerated and not energy_n <= energy:  # safeguard: the plain step
                n_hist = 0
                has_last = False
                trial = plain
                fit_n, rmse_n, energy_n = _evaluate(
                    trial, src, grid, tree, target, moved_n, dist_n, idx_n, max_d, cache
                )
                accelerated = False
            n_iter += 1
            converged = abs(fit - fit_n) < rel_fit and abs(rmse - rmse_n) < rel_rmse
            if converged and accelerated:  # only a plain step may meet the stopping rule
                n_hist = 0
                has_last = False
                converged = False
            pose = trial
            fit, rmse, energy = fit_n, rmse_n, energy_n
            moved, moved_n = moved_n, moved
            dist, dist_n = dist_n, dist
            idx, idx_n = idx_n, idx
        return pose, fit, rmse, n_iter, converged, energy, dist.copy()

    # ------------------------------------------------------------------- voxel stage

    @jit
    def _voxel_lookup(moved, origin, inv, upper, table, out):
        """TargetIndex.nearest_index: clipped voxel of every point (truncation toward
        zero, as ``astype``), then the table."""
        for i in range(moved.shape[0]):
            flat = 0
            for d in range(3):
                v = int((moved[i, d] - origin[d]) * inv)
                v = min(max(v, 0), upper[d])
                flat = flat * (upper[d] + 1) + v
            out[i] = table[flat]

    @jit
    def _fit_all(src, points, nearest):
        """Unweighted Kabsch of src against points[nearest] (icp._rigid_fit_uniform)."""
        return _fit_pairs(src, points, np.zeros(src.shape[0]), nearest, np.inf)

    @jit
    def _voxel_loop(source, starts, points, origin, inv, upper, table, iterations, tolerance):
        """The loop of :func:`assemblerl.geometry.refine.voxel_icp`."""
        n_starts, k = starts.shape[0], source.shape[0]
        poses = starts.copy()
        moved = np.empty((n_starts, k, 3))
        new = np.empty((k, 3))
        for s in range(n_starts):
            _transform(poses[s], source, moved[s])
        active = np.ones(n_starts, dtype=np.bool_)
        previous = np.empty((n_starts, k), dtype=np.int64)
        current = np.empty(k, dtype=np.int64)
        first = True
        for _ in range(iterations):
            step = 0.0
            any_active = False
            for s in range(n_starts):
                if not active[s]:
                    continue
                _voxel_lookup(moved[s], origin, inv, upper, table, current)
                if not first:
                    same = True
                    for i in range(k):
                        if current[i] != previous[s, i]:
                            same = False
                            break
                    if same:  # at a fixed point: no longer iterated
                        active[s] = False
                        continue
                any_active = True
                poses[s] = _fit_all(moved[s], points, current) @ poses[s]
                _transform(poses[s], source, new)
                for i in range(k):
                    for d in range(3):
                        step = max(step, abs(new[i, d] - moved[s, i, d]))
                moved[s] = new
                previous[s] = current
            first = False
            if not any_active or step < tolerance:
                break
        return poses


class CompiledTarget:
    """Exact nearest neighbours of one target cloud in compiled code (KD-tree and grid
    of candidate lists, see the module docstring), and the ICP loop against it.

    :param points: (m, 3) float target cloud (copied).
    :param cell: grid cell side, metres; enlarged so the grid has at most ``max_cells``.
    :param band: cells farther than this from the target are left to the KD-tree.
    :param padding: the grid covers the target's box grown by this, metres.
    """

    def __init__(
        self,
        points: np.ndarray,
        cell: float = 0.005,
        band: float = 0.06,
        padding: float = 0.1,
        max_cells: int = 4_000_000,
    ) -> None:
        if not available():
            raise RuntimeError("the compiled backend needs numba: pip install numba")
        pts = np.array(points, dtype=np.float64, order="C")
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"points must have shape (m, 3), m >= 1, got {pts.shape}")
        self.points = pts
        self.tree = _build_tree(pts, LEAF_SIZE)
        origin = pts.min(axis=0) - padding
        size = pts.max(axis=0) + padding - origin
        cell = max(cell, float(np.prod(size) / max_cells) ** (1.0 / 3.0))
        dims = np.maximum(np.ceil(size / cell).astype(np.int64), 1)
        start, lists, near, limits = _build_grid(origin, cell, dims, band, self.tree, pts)
        inverse = np.empty(len(pts), dtype=np.int64)
        inverse[self.tree[1]] = np.arange(len(pts))
        self.cell = cell
        self.grid = (origin, 1.0 / cell, dims, start, lists, near, limits, inverse)

    def nearest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (n,) and indices (n,) of the nearest target point of every row of
        ``queries`` (n, 3)."""
        q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        dist, idx = np.empty(len(q)), np.empty(len(q), dtype=np.int64)
        if len(q):
            _nearest(q, self.grid, self.tree, dist, idx, *_new_cache(0))
        return dist, idx

    def icp(self, source: np.ndarray, config: ICPConfig, init: np.ndarray) -> ICPResult:
        """:func:`assemblerl.geometry.icp._icp` of ``source`` onto this target."""
        src = np.ascontiguousarray(source, dtype=np.float64)
        pose, fit, rmse, n_iter, converged, energy, dist = _icp_loop(
            src,
            self.points,
            self.grid,
            self.tree,
            np.ascontiguousarray(init, dtype=np.float64),
            float(config.max_correspondence_distance),
            int(config.max_iterations),
            float(config.relative_fitness),
            float(config.relative_rmse),
            int(config.anderson),
            REMEMBER,
        )
        return ICPResult(
            pose, float(fit), float(rmse), int(n_iter), bool(converged), math.sqrt(energy), dist
        )


def voxel_icp(source, starts, index, iterations: int, tolerance: float) -> np.ndarray:
    """:func:`assemblerl.geometry.refine.voxel_icp` in compiled code (same arguments)."""
    return _voxel_loop(
        np.ascontiguousarray(source, dtype=np.float64),
        np.ascontiguousarray(starts, dtype=np.float64),
        np.ascontiguousarray(index.points, dtype=np.float64),
        np.asarray(index.origin, dtype=np.float64),
        1.0 / index.spacing,
        np.asarray(index.upper, dtype=np.int64),
        index.nearest,
        int(iterations),
        float(tolerance),
    )


_TARGETS: OrderedDict[bytes, CompiledTarget] = OrderedDict()
_BY_ID: dict[int, tuple[np.ndarray, bytes]] = {}
KEEP_TARGETS = 4
"""Compiled targets kept (up to ~50 MB each for the paper's furniture)."""


def compiled_target(points: np.ndarray) -> CompiledTarget:
    """The :class:`CompiledTarget` of ``points``, built on first use and kept for the
    last ``KEEP_TARGETS`` clouds (by content: two scorers of one furniture share it).

    An array seen before is taken by identity, without hashing its content again, only
    if it is read-only and owns its data (as the scorers' P^T): the content of any other
    array may have changed in place since."""
    seen = _BY_ID.get(id(points))
    frozen = not points.flags.writeable and points.flags.owndata
    if seen is not None and seen[0] is points and frozen:
        key = seen[1]
    else:
        data = np.ascontiguousarray(points, dtype=np.float64)
        key = hashlib.blake2b(data.tobytes(), digest_size=16).digest() + bytes(
            str(data.shape), "ascii"
        )
        _BY_ID[id(points)] = (points, key)
        if len(_BY_ID) > 8 * KEEP_TARGETS:
            _BY_ID.pop(next(iter(_BY_ID)))
    hit = _TARGETS.get(key)
    if hit is None:
        hit = _TARGETS[key] = CompiledTarget(points)
        if len(_TARGETS) > KEEP_TARGETS:
            _TARGETS.popitem(last=False)
    _TARGETS.move_to_end(key)
    return hit
