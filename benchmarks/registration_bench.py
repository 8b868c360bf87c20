"""Timings of the geometry layer on 5000 and 10000 point clouds (no asserts).

A table made of trimesh primitives (a box top, four cylinder legs and a shelf) is
sampled as the target; the partial assembly (top, two legs) is resampled with another
seed and displaced, as the reward sees it:

* ``step``: a small offset (1 deg, 1 cm): the partial assembly registered at the previous
  step, plus a new part;
* ``reset``: the official code's initial placement scale (~8 deg, ~20 cm);
* ``robust_register``: any pose.

``fast_icp`` is the coarse-to-fine ICP of the scorer's ``official`` and ``robust`` modes
(voxel-lookup steps on a subsample, Anderson ICP on a larger one, exact full
resolution).

Run: ``python benchmarks/registration_bench.py`` (tree queries are single-threaded).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from assemblerl.geometry.measures import build_tree, compute_measures
from assemblerl.geometry.registration import (
    ICPConfig,
    TargetIndex,
    fast_icp,
    icp,
    robust_register,
)
from assemblerl.geometry.sampling import PartSampler
from assemblerl.geometry.transforms import make_pose, random_pose, transform_points
from assemblerl.provenance import machine_line

PARTIAL = (0, 1, 2)


def _table() -> tuple[PartSampler, np.ndarray]:
    meshes = [trimesh.creation.box((1.2, 0.6, 0.04))]
    poses = [make_pose((0.0, 0.0, 0.72))]
    for x in (-0.55, 0.55):
        for y in (-0.25, 0.25):
            meshes.append(trimesh.creation.cylinder(radius=0.025, height=0.7, sections=24))
            poses.append(make_pose((x, y, 0.35)))
    meshes.append(trimesh.creation.box((1.1, 0.5, 0.02)))
    poses.append(make_pose((0.0, 0.0, 0.2)))
    return PartSampler(meshes), np.stack(poses)


def _offset(rng: np.random.Generator, degrees: float, metres: float) -> np.ndarray:
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    rot = Rotation.from_rotvec(np.deg2rad(degrees) * axis / np.linalg.norm(axis)).as_matrix()
    return make_pose(metres * shift / np.linalg.norm(shift), rot)


def _ms(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def _cases(n: int, rng: np.random.Generator) -> list[tuple[str, Callable[[], object], str]]:
    sampler, poses = _table()
    target = sampler.sample(range(len(poses)), poses, n, seed=501)
    tree = build_tree(target)
    index = TargetIndex.build(target, tree)
    source0 = sampler.sample(PARTIAL, poses[list(PARTIAL)], n, seed=7)
    cases: list[tuple[str, Callable[[], object], str]] = [
        ("build_tree (target)", lambda: build_tree(target), ""),
        ("TargetIndex.build (once per target)", lambda: TargetIndex.build(target, tree), ""),
        ("PartSampler.sample (3 parts)", lambda: sampler.sample(PARTIAL, poses[:3], n, 1), ""),
    ]

    def add_icp(name: str, source: np.ndarray, config: ICPConfig) -> None:
        result = icp(source, tree, target, config)
        note = f"{result.n_iterations} it, rmse {1e3 * result.inlier_rmse:.2f} mm"
        cases.append((name, lambda: icp(source, tree, target, config), note))

    for name, degrees, metres in (("step", 1.0, 0.01), ("reset", 8.0, 0.2)):
        source = transform_points(_offset(rng, degrees, metres), source0)
        add_icp(f"icp {name} plain (Open3D loop)", source, ICPConfig())
        add_icp(f"icp {name} anderson=5", source, ICPConfig(anderson=5))
        fast = fast_icp(source, tree, target, index=index)
        note = f"{fast.n_iterations} full-res it, rmse {1e3 * fast.inlier_rmse:.2f} mm"
        cases.append(
            (f"fast_icp {name}", lambda s=source: fast_icp(s, tree, target, index=index), note)
        )
    result = icp(source, tree, target)
    partial = transform_points(result.transformation, source)
    cases.append(("compute_measures", lambda: compute_measures(partial, target, tree), ""))
    cases.append(
        (
            "compute_measures (ICP distances)",
            lambda: compute_measures(partial, target, tree, partial_to_target=result.distances),
            "",
        )
    )
    far = transform_points(random_pose(rng, 1.0), source0)
    robust = robust_register(far, tree, target, index=index)
    note = f"rmse {1e3 * robust.inlier_rmse:.2f} mm"
    cases.append(
        (
            "robust_register (random pose)",
            lambda: robust_register(far, tree, target, index=index),
            note,
        )
    )
    return cases


def main(repeat: int = 5) -> None:
    rng = np.random.default_rng(0)
    print(machine_line())
    print(f"{'points':>7} {'case':<36} {'ms/call':>8}  notes")
    for n in (5000, 10000):
        for name, fn, note in _cases(n, rng):
            print(f"{n:>7} {name:<36} {_ms(fn, repeat):8.1f}  {note}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=5, help="median of this many calls")
    main(parser.parse_args().repeat)
