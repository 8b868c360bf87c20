"""The placement graph: every (part, pose) a correct step can reach, and the exact,
early-deciding geometric tests the counts need (see the package docstring)."""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from assemblerl.complexity.rules import site_allowed
from assemblerl.errors import AssemblerlError
from assemblerl.furniture.model import Furniture, Site
from assemblerl.furniture.shape import PartCloud, centre_distance, mean_nn
from assemblerl.geometry.transforms import invert_pose, transform_points
from assemblerl.groundtruth import GroundTruth


class CountTimeLimitError(AssemblerlError, RuntimeError):
    """An exhaustive count stopped at its time limit: names the furniture, the limit and
    how far the search got (placement nodes built, placements tried)."""

    def __init__(self, furniture: str, limit: float, nodes: int, placements: int) -> None:
        self.furniture, self.limit = furniture, limit
        self.nodes, self.placements = nodes, placements
        super().__init__(
            f"{furniture}: the exhaustive count passed its {limit:g} s limit ({nodes:,} "
            f"placement nodes built, {placements:,} placements tried)"
        )


class PlacementGraph:
    """The placement graph of the fast exhaustive search (see the package docstring).

    1. **Placement graph.** A node is a part at a pose; poses are computed exactly as
       :meth:`AssemblyState.apply` does, from the target poses
       (``T_free = T_fixed @ S_fixed @ inv(S_free)``), and identified by the pose relative
       to the seed rounded to 1e-6 (the key of the plain search). The children of a node
       are the correct placements of another part joined to it by some site pair. Only
       nodes on chains of distinct parts from the seed can occur; they are all built.
    2. **Conflicts.** judge_part's test that a part does not lie on an earlier attached part
       of the same shape is evaluated once for every ordered pair of such nodes.
    3. **Count.** Depth-first over the states (placed nodes, used sites), memoised on a key
       that drops what can no longer matter: a free site from which no unplaced part can
       be placed, and the pose of a placed part that can neither receive a part nor block
       one (then only "placed" is kept). This is exact: the count from a state depends on
       nothing else.
    4. **Interchangeable parts** (optional, on by default). Two parts with the same shape
       class, bit-identical site poses and identical site labels are swapped by a
       permutation of the parts; if that permutation maps the placement graph and the
       conflicts onto themselves exactly (checked on the built graph, not assumed), then
       every state has the same count as its image, states are memoised up to these
       permutations, and attaching one of k unplaced interchangeable parts is counted once,
       times k.
    """

    def __init__(
        self,
        furniture: Furniture,
        truth: GroundTruth | None,
        rule: str,
        interchangeable: bool = True,
    ) -> None:
        self.furniture = furniture
        self.truth = truth
        self.rule = rule
        self.geometric = rule != "label"
        self.interchangeable = interchangeable
        self.progress = 0  # print search statistics every this many states (0: never)
        self._start = time.perf_counter()
        self.time_limit: float | None = None  # seconds from the start (None: no limit)
        self.allowed = site_allowed(furniture, rule)
        n, s = furniture.n_parts, furniture.sites_per_part
        self.n, self.s = n, s
        parts = furniture.parts
        self.site_pose = [[site.pose for site in p.sites] for p in parts]
        self.site_inv = [[invert_pose(site.pose) for site in p.sites] for p in parts]
        self.seed_world = furniture.target_poses()[furniture.seed]
        self.classes = truth.classes if self.geometric else list(range(n))
        self.pose_cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self.ok_cache: dict[tuple[int, bytes], int] = {}
        self.full = truth.full_mask if self.geometric else 1
        if self.geometric:
            self._prepare_bounds()
        # the placement graph
        self.node_index: dict[tuple[int, bytes], int] = {}
        self.node_part: list[int] = []
        self.node_key: list[bytes] = []
        self.node_mask: dict[int, int] = {}  # seed symmetries under which a node is correct
        self.children: list[list[tuple[int, int, int, int]] | None] = []
        self.built = 0  # candidate placements examined

    # ---- placements -------------------------------------------------------------------

    def _prepare_bounds(self) -> None:
        truth = self.truth
        clouds = truth.clouds
        self.box_lo = [c.reference.min(axis=0) for c in clouds]
        self.box_hi = [c.reference.max(axis=0) for c in clouds]
        targets = self.furniture.target_poses()
        t_seed_inv = np.linalg.inv(self.seed_world)
        self.candidates: list[tuple[list[int], np.ndarray, np.ndarray, np.ndarray]] = []
        self.candidate_sym: list[list[int]] = []
        for part in range(self.n):
            slots, poses, syms = [], [], []
            for q in truth.candidate_slots(part):
                for gi, g in enumerate(truth.seed_symmetries):
                    slots.append(q)
                    syms.append(gi)
                    poses.append(g @ t_seed_inv @ targets[q])
            lo = np.array([self.box_lo[q] for q in slots]).reshape(-1, 1, 3)
            hi = np.array([self.box_hi[q] for q in slots]).reshape(-1, 1, 3)
            self.candidates.append((slots, np.array(poses).reshape(-1, 4, 4), lo, hi))
            self.candidate_sym.append(syms)

    @staticmethod
    def _box_bound(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, cap: float) -> np.ndarray:
        """(M,) mean over points (M, n, 3) of min(distance to the box [lo, hi], cap): a lower
        bound of the truncated mean distance to any point set inside the box."""
        excess = np.maximum(np.maximum(lo - points, points - hi), 0.0)
        return np.minimum(np.sqrt((excess * excess).sum(axis=2)), cap).mean(axis=1)

    def _placement_mask(self, part: int, key: bytes) -> int:
        """``GroundTruth.placement_mask(part, rel)``: the seed symmetries under which the
        part fills an equivalent slot. Every (slot, seed symmetry) target is first bounded
        from below (exact as a bound), the survivors are measured with the ground truth's
        own distance."""
        hit = self.ok_cache.get((part, key))
        if hit is not None:
            return hit
        truth = self.truth
        rel = self.pose_cache[key][1]
        slots, targets, lo, hi = self.candidates[part]
        syms = self.candidate_sym[part]
        ok = 0
        if slots:
            cloud = truth.clouds[part]
            cap = truth.config.cap * cloud.diagonal
            tol = truth.tolerance(part)
            rel_ab = np.linalg.solve(targets, rel[None])  # part frame -> slot frame
            pts = np.matmul(cloud.query[None], rel_ab[:, :3, :3].transpose(0, 2, 1))
            bound = self._box_bound(pts + rel_ab[:, None, :3, 3], lo, hi, cap)
            survivors = np.flatnonzero(bound <= tol)
            if survivors.size:
                rel_ba = np.linalg.inv(rel_ab[survivors])
                pts_ba = np.stack(
                    [
                        truth.clouds[slots[m]].query @ r[:3, :3].T + r[:3, 3]
                        for m, r in zip(survivors, rel_ba, strict=True)
                    ]
                )
                bound_ba = self._box_bound(pts_ba, self.box_lo[part], self.box_hi[part], cap)
                survivors = survivors[bound_ba <= tol]
            for m in survivors[np.argsort(bound[survivors], kind="stable")]:
                if ok >> syms[m] & 1:
                    continue
                if within(
                    cloud, rel, truth.clouds[slots[m]], targets[m], cap, tol, truth.config.centre
                ):
                    ok |= 1 << syms[m]
            if ok and truth.config.symmetry == "part":
                ok = truth.full_mask
        self.ok_cache[(part, key)] = ok
        return ok

    def _overlaps(self, later: int, earlier: list[int]) -> set[int]:
        """judge_part's test for node ``later`` against each of the nodes ``earlier`` (same
        shape, attached before it): the set of those it lies on. Pairs are first bounded
        from below by the box bound, the survivors measured exactly."""
        if not earlier:
            return set()
        truth = self.truth
        a = self.node_part[later]
        cloud = truth.clouds[a]
        cap = truth.config.cap * cloud.diagonal
        tol = truth.tolerance(a)
        world_a = self.pose_cache[self.node_key[later]][0]
        worlds = np.array([self.pose_cache[self.node_key[u]][0] for u in earlier])
        rel_ab = np.linalg.solve(worlds, world_a[None])  # later's frame -> earlier's frame
        pts = np.matmul(cloud.query[None], rel_ab[:, :3, :3].transpose(0, 2, 1))
        parts = [self.node_part[u] for u in earlier]
        lo = np.array([self.box_lo[b] for b in parts])[:, None]
        hi = np.array([self.box_hi[b] for b in parts])[:, None]
        bound = self._box_bound(pts + rel_ab[:, None, :3, 3], lo, hi, cap)
        # the ground truth's centroid test (two parts closer than its slot gap take one slot)
        centres = np.array(
            [
                centre_distance(cloud, world_a, truth.clouds[b], w)
                for b, w in zip(parts, worlds, strict=True)
            ]
        )
        out = {earlier[i] for i in np.flatnonzero(centres < truth.slot_gaps[a])}
        for i in np.flatnonzero(bound <= tol):
            u = earlier[i]
            if u not in out and within(cloud, world_a, truth.clouds[parts[i]], worlds[i], cap, tol):
                out.add(u)
        return out

    # ---- the placement graph ----------------------------------------------------------

    def _pose(self, world: np.ndarray) -> bytes:
        rel = np.linalg.solve(self.seed_world, world)
        key = np.round(rel, 6).tobytes()
        if key not in self.pose_cache:
            self.pose_cache[key] = (world, rel)
        return key

    def _node(self, part: int, key: bytes) -> int:
        index = self.node_index.get((part, key))
        if index is None:
            index = self.node_index[(part, key)] = len(self.node_part)
            self.node_part.append(part)
            self.node_key.append(key)
            self.children.append(None)
        return index

    def _children(self, node: int) -> list[tuple[int, int, int, int]]:
        """(site k of this node's part, other part q, site m of q, child node) for every
        correct placement of q joined to this node by (k, m)."""
        out = self.children[node]
        if out is not None:
            return out
        self.check_time()
        out = []
        p = self.node_part[node]
        world = self.pose_cache[self.node_key[node]][0]
        seed = self.furniture.seed
        for k in range(self.s):
            base = world @ self.site_pose[p][k]
            for q in range(self.n):
                if q == p or q == seed:
                    continue
                for m in range(self.s):
                    if not self.allowed[p, k, q, m]:
                        continue
                    self.built += 1
                    key = self._pose(base @ self.site_inv[q][m])
                    mask = self._placement_mask(q, key) if self.geometric else 1
                    if mask:
                        child = self._node(q, key)
                        self.node_mask[child] = mask
                        out.append((k, q, m, child))
        self.children[node] = out
        return out

    def _build(self) -> list[int]:
        """All nodes on chains of distinct parts from the seed (node 0)."""
        seed = self.furniture.seed
        root = self._node(seed, self._pose(self.seed_world))
        self.node_mask[root] = self.full
        seen = {(root, 1 << seed)}
        frontier = list(seen)
        nodes = {root}
        while frontier:
            nxt = []
            for node, path in frontier:
                for _, q, _, child in self._children(node):
                    if path >> q & 1:
                        continue
                    item = (child, path | 1 << q)
                    if item not in seen:
                        seen.add(item)
                        nxt.append(item)
                        nodes.add(child)
            frontier = nxt
        return sorted(nodes)

    # ---- interchangeable parts ------------------------------------------------------

    def _candidate_groups(self) -> list[list[int]]:
        f = self.furniture
        groups: list[list[int]] = []

        def same(p: int, q: int) -> bool:
            if f.seed in (p, q) or self.classes[p] != self.classes[q]:
                return False

            # what the rule reads of a site besides its pose: labels, or only the fake flag
            def tag(site: Site) -> tuple:
                if self.rule in ("label", "geometric+label"):
                    return (site.group, site.is_fake)
                return (site.is_fake,) if self.rule == "real-sites" else ()

            return all(
                np.array_equal(a.pose, b.pose) and tag(a) == tag(b)
                for a, b in zip(f.parts[p].sites, f.parts[q].sites, strict=True)
            )

        for p in range(self.n):
            for g in groups:
                if self.interchangeable and all(same(p, q) for q in g):
                    g.append(p)
                    break
            else:
                groups.append([p])
        return groups

    def _is_automorphism(self, perm: list[int], nodes: list[int], conflicts: dict) -> bool:
        """Whether relabelling parts by ``perm`` maps nodes, children and conflicts onto
        themselves (so every state and its image have the same count)."""

        def image(node: int) -> int:
            return self.node_index.get((perm[self.node_part[node]], self.node_key[node]), -1)

        for node in nodes:
            self.check_time()
            other = image(node)
            if other not in conflicts or self.node_mask.get(other) != self.node_mask[node]:
                return False
            mapped = {(k, perm[q], m, image(c)) for k, q, m, c in self.children[node] or ()}
            if mapped != set(self.children[other] or ()):
                return False
            if {image(c) for c in conflicts[node]} != conflicts[other]:
                return False
        return True

    # ---- everything the counts need ----------------------------------------------------

    def prepare(self) -> tuple[list[int], dict[int, set[int]], list[list[int]], int]:
        """Build the graph: (nodes, conflicts, interchangeable groups, root node).
        ``conflicts[v]``: nodes u such that v, attached after u, lies on it."""
        f = self.furniture
        n = self.n
        seed = f.seed
        nodes = self._build()
        if self.progress:
            self.report(f"graph: {len(nodes)} nodes, {self.built:,} placements tried")
        node_part = self.node_part
        # conflicts[v] = nodes u such that v, attached after u, lies on it
        same_class = [
            [q for q in range(n) if q not in (p, seed) and self.classes[q] == self.classes[p]]
            for p in range(n)
        ]
        by_part: dict[int, list[int]] = {p: [] for p in range(n)}
        for v in nodes:
            by_part[node_part[v]].append(v)
        conflicts: dict[int, set[int]] = {v: set() for v in nodes}
        if self.geometric:
            for v in nodes:
                self.check_time()
                if node_part[v] == seed:
                    continue
                others = [u for o in same_class[node_part[v]] for u in by_part[o]]
                conflicts[v] = self._overlaps(v, others)
        if self.progress:
            self.report(f"conflicts: {sum(map(len, conflicts.values())):,}")
        # make every candidate group of size > 1 that passes the automorphism test
        groups: list[list[int]] = []
        for g in self._candidate_groups():
            if len(g) > 1:
                ok = True
                for a, b in itertools.pairwise(g):
                    perm = list(range(n))
                    perm[a], perm[b] = b, a
                    if not self._is_automorphism(perm, nodes, conflicts):
                        ok = False
                        break
                if not ok:
                    groups.extend([p] for p in g)
                    continue
            groups.append(g)
        root = self.node_index[(seed, self._pose(self.seed_world))]
        return nodes, conflicts, groups, root

    def check_time(self) -> None:
        """:class:`CountTimeLimitError` once ``time_limit`` seconds have passed since the
        graph was made (the build and the counts call it as they go)."""
        if self.time_limit is not None and time.perf_counter() - self._start > self.time_limit:
            raise CountTimeLimitError(
                self.furniture.name, self.time_limit, len(self.node_part), self.built
            )

    def report(self, message: str) -> None:
        """Print search statistics to stderr (when ``progress`` is set)."""
        elapsed = time.perf_counter() - self._start
        print(f"[{self.furniture.name}] {message}, {elapsed:.0f} s", file=sys.stderr, flush=True)


@contextmanager
def deep_recursion(n_parts: int) -> Iterator[None]:
    """Room for the counts' recursion (one frame per attached part, a few per frame)."""
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * n_parts + 100))
    try:
        yield
    finally:
        sys.setrecursionlimit(limit)


def _mean_within(points: np.ndarray, cloud: PartCloud, cap: float, tol: float) -> bool:
    """Whether ``mean_nn(points, cloud.tree, cap) <= tol``, decided early when possible (a
    far query is slow): distances are first taken only up to ``u = min(cap, 2 tol)``, in
    chunks; the running sum of ``min(d, u)`` over the points seen, divided by all points,
    is a lower bound of the mean (reject as soon as it exceeds ``tol``); counting the far
    points as ``cap`` gives an upper bound (accept). Otherwise the exact mean decides."""
    n = len(points)
    u = min(cap, 2.0 * tol)
    limit = tol * n
    low = 0.0
    high = 0.0
    for start in range(0, n, _CHUNK):
        chunk = points[start : start + _CHUNK]
        dist, _ = cloud.tree.query(chunk, distance_upper_bound=u, workers=1)
        near = dist < u
        low += float(np.where(near, dist, u).sum())
        if low > limit:
            return False
        high += float(np.where(near, dist, cap).sum())
    if high <= limit:
        return True
    return mean_nn(points, cloud.tree, cap) <= tol


_CHUNK = 64


def within(
    a: PartCloud,
    pose_a: np.ndarray,
    b: PartCloud,
    pose_b: np.ndarray,
    cap: float,
    tol: float,
    centre: float | None = None,
) -> bool:
    """``cloud_distance(a, pose_a, b, pose_b, cap) <= tol``, the same test, decided faster;
    with ``centre``, also the ground truth's centroid term (centroid distance / ``centre``
    <= ``tol``), i.e. its placement error <= ``tol``."""
    rel_ab = np.linalg.solve(pose_b, pose_a)
    centre_a = rel_ab[:3, :3] @ a.centre + rel_ab[:3, 3]
    centres = float(np.linalg.norm(centre_a - b.centre))
    if centre is not None and centres > centre * tol:
        return False
    if centres - a.radius - b.radius > cap:
        return cap <= tol
    if not _mean_within(transform_points(rel_ab, a.query), b, cap, tol):
        return False
    return _mean_within(transform_points(np.linalg.inv(rel_ab), b.query), a, cap, tol)
