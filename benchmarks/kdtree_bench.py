"""Nearest-neighbour queries: pykdtree (:class:`~assemblerl.geometry.kdtree.PointTree`)
against scipy's cKDTree on the paper furniture's target clouds (timings only: no asserts).

For each furniture (paper preset size, 5000 or 10000 points) the queries are the target
itself resampled (points on the surface, as a registered partial cloud), the same moved
off the surface by Gaussian noise of 5 mm, 3 cm and 20 cm (an ICP still converging, a
wrong part), with k = 1 unbounded (measures), k = 6 within 5 cm and k = 2 unbounded (the
ICP's cached searches). Every pair of answers is checked equal. ``ck`` is cKDTree as the
package built it before (64-point leaves, sliding midpoint), ``pk`` PointTree; ``x`` is
ck / pk. Threads: pykdtree uses ``OMP_NUM_THREADS`` (all cores when unset), cKDTree one.

Run: ``python benchmarks/kdtree_bench.py [--furniture agne ...]`` and, for one thread,
``OMP_NUM_THREADS=1 python benchmarks/kdtree_bench.py``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from assemblerl.furniture.library import load_furniture
from assemblerl.geometry.kdtree import PointTree
from assemblerl.geometry.sampling import PartSampler
from assemblerl.presets import PAPER_PRESETS, SHORT_NAMES
from assemblerl.provenance import machine_line

LIBRARY = "/work/shared/furniture/assemblerl"
QUERIES = (("surface", 0.0), ("5mm", 0.005), ("3cm", 0.03), ("20cm", 0.2))
KINDS = ((1, np.inf), (6, 0.05), (2, np.inf))


def _ms(repeat: int, fn: Callable[..., object], *args: object, **kwargs: object) -> float:
    """Best wall-clock ms of ``repeat`` calls of ``fn(*args, **kwargs)``."""
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn(*args, **kwargs)
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--furniture", nargs="*", default=list(SHORT_NAMES))
    parser.add_argument("--repeat", type=int, default=5, help="best of this many runs")
    args = parser.parse_args()
    threads = os.environ.get("OMP_NUM_THREADS", "unset (all cores)")
    print(machine_line())
    print(f"OMP_NUM_THREADS: {threads}; ms per query of the whole cloud, best of {args.repeat}")
    head = " ".join(f"{q}:k{k}".rjust(16) for q, _ in QUERIES for k, _ in KINDS)
    print(f"{'furniture':11s} {'pts':>5s} {head}   build")
    ratios = []
    for short in args.furniture:
        name = SHORT_NAMES[short]
        preset = PAPER_PRESETS[name]
        furniture = load_furniture(name, LIBRARY)
        sampler = PartSampler([p.mesh for p in furniture.parts])
        poses = furniture.target_poses()
        target = sampler.sample(range(furniture.n_parts), poses, preset.n_points, seed=0)
        ck = cKDTree(target, leafsize=64, balanced_tree=False, compact_nodes=False)
        pk = PointTree(target)
        surface = sampler.sample(range(furniture.n_parts), poses, preset.n_points, seed=1)
        rng = np.random.default_rng(0)
        cells = []
        for _, noise in QUERIES:
            q = surface + rng.normal(0.0, noise, surface.shape)
            for k, bound in KINDS:
                a = ck.query(q, k=k, distance_upper_bound=bound)
                b = pk.query(q, k=k, distance_upper_bound=bound)
                if not (np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])):
                    raise SystemExit(f"{short}: answers differ ({noise}, k={k})")
                bounded = {"k": k, "distance_upper_bound": bound}
                t_ck = _ms(args.repeat, ck.query, q, **bounded)
                t_pk = _ms(args.repeat, pk.query, q, **bounded)
                ratios.append(t_ck / t_pk)
                cells.append(f"{t_ck:5.2f}/{t_pk:5.2f}={t_ck / t_pk:3.1f}x")
        b_ck = _ms(args.repeat, cKDTree, target, leafsize=64, balanced_tree=False)
        b_pk = _ms(args.repeat, PointTree, target)
        print(
            f"{short:11s} {len(target):5d} {' '.join(c.rjust(16) for c in cells)}"
            f"   {b_ck:.2f}/{b_pk:.2f}"
        )
    print(
        f"ck/pk over all cells: median {np.median(ratios):.2f}x, "
        f"range {min(ratios):.2f}-{max(ratios):.2f}x"
    )


if __name__ == "__main__":
    main()
