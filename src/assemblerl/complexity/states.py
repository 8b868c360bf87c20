"""The count as a memoised depth-first search over states (placed nodes, used sites)."""

from __future__ import annotations

import math
from collections import Counter

from assemblerl.complexity.graph import PlacementGraph, deep_recursion


def state_count(  # noqa: C901 (one recursive kernel; its closures share the memo)
    graph: PlacementGraph,
    nodes: list[int],
    conflicts: dict[int, set[int]],
    root: int,
    groups: list[list[int]],
    assemblies: bool = False,
) -> tuple[int, int, int]:
    """(correct sequences, memo entries, distinct final assemblies or -1)."""
    f = graph.furniture
    n, s = graph.n, graph.s
    seed = f.seed
    node_part = graph.node_part
    group_of = [0] * n
    for gi, g in enumerate(groups):
        for p in g:
            group_of[p] = gi
    # the same pose held by another member of a group is the same node for the memo
    index, keys = graph.node_index, graph.node_key
    canon = {v: index[(groups[group_of[node_part[v]]][0], keys[v])] for v in nodes}
    # per node: bit masks for the memo key
    reach = {  # reach[v][k]: parts that can be placed from site k of node v
        v: [sum({1 << q for kk, q, _, _ in graph.children[v] or () if kk == k}) for k in range(s)]
        for v in nodes
    }
    blocks = {  # parts having a node that would lie on v
        v: sum({1 << node_part[w] for w in nodes if v in conflicts[w]}) for v in nodes
    }
    conflict_mask = {v: sum(1 << u for u in conflicts[v]) for v in nodes}
    kids = {v: graph.children[v] or [] for v in nodes}

    keep_dead = assemblies
    placed = [-1] * n
    used = [0] * n
    placed[seed] = root
    memo: dict[tuple, int] = {}
    finals: set[tuple] = set()
    full = (1 << s) - 1

    def part_key(p: int, unplaced: int) -> tuple:
        v = placed[p]
        if v < 0:
            return (-1, 0)
        live = sum(1 << k for k in range(s) if not used[p] >> k & 1 and reach[v][k] & unplaced)
        if not live and not keep_dead and not blocks[v] & unplaced:
            return (-2, 0)
        return (canon[v], live)

    def state_key(unplaced: int) -> tuple:
        return tuple(
            part_key(g[0], unplaced)
            if len(g) == 1
            else tuple(sorted(part_key(p, unplaced) for p in g))
            for g in groups
        )

    node_mask = graph.node_mask

    def count(n_placed: int, unplaced: int, placed_nodes: int, mask: int) -> int:
        if n_placed == n:
            finals.add(tuple(tuple(sorted(canon[placed[p]] for p in g)) for g in groups))
            return 1
        key = (state_key(unplaced), mask)
        hit = memo.get(key)
        if hit is not None:
            return hit
        total = 0
        for p in range(n):
            v = placed[p]
            if v < 0 or used[p] == full:
                continue
            for k, q, m, child in kids[v]:
                if used[p] >> k & 1 or not unplaced >> q & 1:
                    continue
                g = groups[group_of[q]]
                if len(g) > 1:
                    free = [r for r in g if placed[r] < 0]
                    if free[0] != q:
                        continue  # counted with the first free member, times len(free)
                    mult = len(free)
                else:
                    mult = 1
                if conflict_mask[child] & placed_nodes:
                    continue
                joint = mask & node_mask[child]
                if not joint:
                    continue
                placed[q], used[q] = child, 1 << m
                used[p] |= 1 << k
                total += mult * count(
                    n_placed + 1, unplaced & ~(1 << q), placed_nodes | 1 << child, joint
                )
                used[p] &= ~(1 << k)
                placed[q], used[q] = -1, 0
        memo[key] = total
        graph.check_time()
        if graph.progress and len(memo) % graph.progress == 0:
            graph.report(f"{len(memo):,} states, {len(nodes):,} nodes")
        return total

    with deep_recursion(n):
        all_parts = (1 << n) - 1
        correct = count(1, all_parts & ~(1 << seed), 1 << root, graph.full)
    n_assemblies = 0 if keep_dead else -1
    for final in finals if keep_dead else ():
        labelled = 1
        for group_nodes in final:
            labelled *= _arrangements(group_nodes)
        n_assemblies += labelled
    return correct, len(memo), n_assemblies


def _arrangements(items: tuple) -> int:
    """Distinct orderings of a multiset (the labelled versions of an unlabelled group)."""
    out = math.factorial(len(items))
    for c in Counter(items).values():
        out //= math.factorial(c)
    return out
