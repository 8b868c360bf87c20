"""Cost of an environment step on the paper's furniture, and whether the fast
registration keeps Alg. 1's decisions (timings only: no asserts).

For every furniture of ``/work/shared/furniture/assemblerl`` (paper presets: 5000 or
10000 points) and registration mode, the attaching steps are the ground-truth oracle's:
correct orders (:func:`~assemblerl.oracle.correct_sequences`) and, at every state along
them, a few wrong attaching actions (:func:`~assemblerl.oracle.split_actions`). Each is
timed through ``AssemblyEnv.step``, up to the end of the episode (a correct step Alg. 1
gives -10 ends it, as on Liden, and the states after it are not timed, as in the audit):

* ``step``: uncached (its score evicted first): median and p90 ms, wall clock, and the
  CPU ms of the scoring alone (``score``; the rest of a step is ground truth for
  ``info`` and the observation);
* ``cached``: the same step again (its score now cached), and the scorer's lookup
  alone (``hit``);
* ``invalid``: an action that attaches nothing;
* ``random``: steps per second of a uniformly random policy over the whole action space
  (valid and invalid), cache on, as in training;
* ``peak``: the process's peak resident memory so far (``ru_maxrss``);
* ``floor``: what any exact implementation on these KD-tree queries must spend on the
  step's score however few ICP iterations it makes: drawing P^t, one exact pass of P^t
  to P^T at the final pose (the last ICP iteration's, which the measures reuse), and
  the tree of P^t with the pass of P^T to it (incompleteness). ``x max`` is the Open3D
  time over it: the largest speed-up an implementation on these queries could reach.

Reference: the official implementation (Open3D ICP) measured on this machine, median ms
per attaching step; ``x`` is its time over our uncached ``step`` median.

With ``--open3d`` (needs Open3D): ``o3d here``, the official code's reward computation
(:func:`open3d_step`: mesh union, sampling, ICP and distances with Open3D) timed on the
same states in the same run, interleaved with ours, because this shared machine's speed
changes by up to 2x between sessions; ``o3d smp``, its mesh union and sampling alone;
``x here``, ``o3d here`` over our uncached ``step`` median.

Agreement: on the same audit states, the decisions of Alg. 1 (incompleteness decreased?
incorrectness <= n_th?) of ``official`` mode against the exact full-resolution reference
(``ScorerConfig(fast=None)``: plain ICP to Open3D's convergence on all points), and of
``robust`` mode against ``global`` mode, with the largest measure differences.

Run: ``python benchmarks/env_step.py [--furniture lack] [--repeat 2] [--quick] [--open3d]
[--backend numpy]``. The
machine is shared: timings are noisy, CPU time (``score``) less so.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import resource
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from assemblerl.assembly.actions import decode
from assemblerl.assembly.state import AssemblyState
from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.furniture.model import Furniture
from assemblerl.geometry.icp import BACKENDS, resolve_backend
from assemblerl.geometry.measures import build_tree
from assemblerl.geometry.transforms import transform_points
from assemblerl.oracle import correct_sequences, split_actions
from assemblerl.presets import SHORT_NAMES
from assemblerl.provenance import machine_line
from assemblerl.reward.scoring import CloudScorer, Score, decisions

LIBRARY = Path("/work/shared/furniture/assemblerl")
REFERENCE_MS = {
    "agne": 67,
    "bernhard": 97,
    "bertil": 69,
    "ivar_chair": 57,
    "mikael": 76,
    "ivar_shelf": 90,
    "liden": 92,
    "swivel": 76,
    "klubbo": 178,
    "lack": 242,
    "tvunit": 210,
}
"""Official implementation (Open3D), median ms per attaching step, on this machine."""
REFERENCE_PEAK_MB = 600


@dataclasses.dataclass(frozen=True)
class Options:
    n_sequences: int
    n_wrong: int
    repeat: int
    random_steps: int
    modes: tuple[str, ...]
    open3d: bool = False
    backend: str = "auto"


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    """Wall and CPU seconds of one call."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def _env(name: str, mode: str, backend: str = "auto") -> AssemblyEnv:
    return AssemblyEnv(
        furniture=name,
        library=str(LIBRARY),
        registration=mode,
        reward="assemblerl",
        icp_backend=backend,
    )


def _replay(env: AssemblyEnv, prefix: list[int]) -> bool:
    """Reset and play ``prefix``; False if it ended the episode (no step follows it)."""
    env.reset(seed=0)
    for action in prefix:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            return False
    return True


def _child(env: AssemblyEnv, action: int) -> AssemblyState:
    f = env.furniture
    assert env.state is not None
    return env.state.apply(f, decode(action, f.n_parts, f.sites_per_part))[0]


def audit_actions(
    env: AssemblyEnv, state: AssemblyState, action: int, rng: np.random.Generator, opts: Options
) -> list[int]:
    """The audit's actions at ``state``: the correct ``action`` first, then
    ``opts.n_wrong`` distinct wrong attaching actions drawn by ``rng``."""
    wrong = split_actions(env.ground_truth, state)[1]
    picks = rng.choice(wrong, min(opts.n_wrong, len(wrong)), replace=False)
    return [action, *(int(w) for w in picks)]


def _sequences(env: AssemblyEnv, opts: Options) -> list[list[int]]:
    env.reset(seed=0)
    assert env.state is not None
    rng = np.random.default_rng(0)
    return list(correct_sequences(env.ground_truth, env.state, rng, opts.n_sequences))


def time_steps(env: AssemblyEnv, sequences: list[list[int]], opts: Options) -> dict[str, list]:
    """Timings (seconds) of the audit steps of ``env`` (see the module docstring)."""
    keys = ("step", "score", "cached", "hit", "floor", "open3d", "open3d_sampling")
    out: dict[str, list] = {k: [] for k in keys}
    with_open3d = opts.open3d and env.scorer.config.registration == "official"
    rng = np.random.default_rng(1)
    for seq in sequences:
        for depth, action in enumerate(seq):
            if not _replay(env, seq[:depth]):
                break  # an episode never reaches the states past its end (as in the audit)
            assert env.state is not None
            for a in audit_actions(env, env.state, action, rng, opts):
                for _ in range(opts.repeat):
                    _replay(env, seq[:depth])
                    child = _child(env, a)
                    env.scorer.evict(child)
                    out["score"].append(_timed(lambda c=child: env.scorer.score(c))[1])
                    out["floor"].append(floor(env.scorer, child))
                    if with_open3d:
                        whole, sampling = open3d_step(env.scorer, child)
                        out["open3d"].append(whole)
                        out["open3d_sampling"].append(sampling)
                    env.scorer.evict(child)
                    out["step"].append(_timed(lambda a=a: env.step(a))[0])
                    _replay(env, seq[:depth])
                    out["cached"].append(_timed(lambda a=a: env.step(a))[0])
                    out["hit"].append(_timed(lambda c=child: env.scorer.score(c))[0])
    return out


def floor(scorer: CloudScorer, state: AssemblyState) -> float:
    """Wall seconds of the exact work any registration's score of ``state`` needs (see
    the module docstring), at the pose the scorer's registration found."""
    pose = scorer.score(state).transformation
    start = time.perf_counter()
    source = scorer.sample_partial(state)[0]
    moved = transform_points(pose, source)
    scorer.target_tree.query(moved, k=1)
    build_tree(moved).query(scorer.target, k=1)
    return time.perf_counter() - start


_OPEN3D_MESHES: dict[int, tuple[Furniture, list]] = {}
"""Open3D meshes of every part of a furniture (part frames), by ``id`` of the furniture
(kept with it, so a reused ``id`` of a furniture gone is not taken for it)."""


def _open3d_meshes(furniture: Furniture) -> list:
    import open3d as o3d  # optional: only with --open3d

    hit = _OPEN3D_MESHES.get(id(furniture))
    if hit is None or hit[0] is not furniture:
        meshes = [
            o3d.geometry.TriangleMesh(
                o3d.utility.Vector3dVector(np.array(p.mesh.vertices, dtype=np.float64)),
                o3d.utility.Vector3iVector(np.array(p.mesh.faces, dtype=np.int32)),
            )
            for p in furniture.parts
        ]
        hit = _OPEN3D_MESHES[id(furniture)] = (furniture, meshes)
    return hit[1]


def open3d_step(scorer: CloudScorer, state: AssemblyState) -> tuple[float, float]:
    """Wall seconds of the official code's reward computation of ``state`` with Open3D,
    and of its sampling alone. As the official code does it: copy every part's mesh in
    the seed's component, move it to its current pose and add it to one mesh, sample
    ``n_points`` from that mesh (``sample_points_uniformly``), register the cloud onto
    P^T from the current pose (``registration_icp``, 5 m, at most 2000 iterations), then
    the two ``compute_point_cloud_distance`` passes. Built on Open3D's API here, not
    copied from the official code."""
    import open3d as o3d  # optional: only with --open3d

    reg = o3d.pipelines.registration
    meshes = _open3d_meshes(scorer.furniture)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(scorer.target)))
    start = time.perf_counter()
    union = o3d.geometry.TriangleMesh()
    for part in state.assembled_parts:
        union += copy.deepcopy(meshes[part]).transform(np.array(state.poses[part]))
    source = union.sample_points_uniformly(scorer.config.n_points)
    sampled = time.perf_counter()
    result = reg.registration_icp(
        source,
        target,
        scorer.config.icp.max_correspondence_distance,
        np.eye(4),
        reg.TransformationEstimationPointToPoint(),
        reg.ICPConvergenceCriteria(max_iteration=scorer.config.icp.max_iterations),
    )
    source.transform(result.transformation)
    source.compute_point_cloud_distance(target)
    target.compute_point_cloud_distance(source)
    return time.perf_counter() - start, sampled - start


def time_invalid(env: AssemblyEnv, n: int = 30) -> list[float]:
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    invalid = np.flatnonzero(~env.action_masks())
    times = []
    for action in rng.choice(invalid, n):
        env.reset(seed=0)
        times.append(_timed(lambda a=int(action): env.step(a))[0])
    return times


def random_policy(env: AssemblyEnv, n_steps: int) -> float:
    """Steps per second of a uniformly random policy (valid and invalid actions)."""
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - start)


# ---------------------------------------------------------------------- agreement


@dataclasses.dataclass
class Agreement:
    steps: int = 0
    incompleteness: int = 0
    incorrectness: int = 0
    both: int = 0
    ref_right: int = 0
    """Steps the reference judged right (correct step +5, wrong step not +5)..."""
    both_where_right: int = 0
    """...and of those, the steps with both decisions equal."""
    near_ties: int = 0
    """Disagreements where the reference's incompleteness change was below 1e-4 m."""
    ref_cpu: list = dataclasses.field(default_factory=list)
    """CPU seconds of the reference's scores of the audit steps."""
    d_incompleteness: float = 0.0
    """Largest |difference| of incompleteness, correct steps (metres)."""
    d_incorrectness: int = 0
    """Largest |difference| of incorrectness, correct steps (points)."""
    d_incorrectness_any: int = 0
    """Largest |difference| of incorrectness, any step (points)."""
    d_pose: float = 0.0
    """Largest |difference| of a registration's matrix entries, any step."""
    iterations_differ: int = 0
    """Steps whose final ICP stages made different numbers of iterations."""
    fast_wall: list = dataclasses.field(default_factory=list)
    """Wall seconds of ``fast``'s scores of the audit steps..."""
    ref_wall: list = dataclasses.field(default_factory=list)
    """...and of the reference's."""

    def add(self, fast: tuple[Score, Score], ref: tuple[Score, Score], n_th: int, ok: bool):
        a, b = decisions(*fast, n_th), decisions(*ref, n_th)
        self.steps += 1
        m, r = fast[1].measures, ref[1].measures
        self.d_incorrectness_any = max(
            self.d_incorrectness_any, abs(m.incorrectness - r.incorrectness)
        )
        self.d_pose = max(
            self.d_pose, float(np.abs(fast[1].transformation - ref[1].transformation).max())
        )
        self.iterations_differ += fast[1].n_iterations != ref[1].n_iterations
        self.incompleteness += a[0] == b[0]
        self.incorrectness += a[1] == b[1]
        self.both += a == b
        if (b == (True, True)) == ok:
            self.ref_right += 1
            self.both_where_right += a == b
        change = ref[1].measures.incompleteness - ref[0].measures.incompleteness
        self.near_ties += a[0] != b[0] and abs(change) < 1e-4
        if ok:
            self.d_incompleteness = max(
                self.d_incompleteness, abs(m.incompleteness - r.incompleteness)
            )
            self.d_incorrectness = max(self.d_incorrectness, abs(m.incorrectness - r.incorrectness))


def agreement(
    env: AssemblyEnv, fast: CloudScorer, ref: CloudScorer, sequences: list[list[int]], opts
) -> Agreement:
    """Decisions of ``fast`` against ``ref`` on the audit states. In official mode the
    assembly follows the reference's registration after a step within n_th (as the
    env does), and both scorers see the same states."""
    f, n_th = env.furniture, env.preset.n_th
    official = ref.config.registration == "official"
    result = Agreement()
    rng = np.random.default_rng(1)
    for seq in sequences:
        env.reset(seed=0)
        state = env.state
        assert state is not None
        parents = fast.score(state), ref.score(state)
        for action in seq:
            for a in audit_actions(env, state, action, rng, opts):
                child = state.apply(f, decode(a, f.n_parts, f.sites_per_part))[0]
                wall, cpu = time.perf_counter(), time.process_time()
                reference = ref.score(child)
                result.ref_cpu.append(time.process_time() - cpu)
                result.ref_wall.append(time.perf_counter() - wall)
                wall = time.perf_counter()
                scores = fast.score(child), reference
                result.fast_wall.append(time.perf_counter() - wall)
                result.add((parents[0], scores[0]), (parents[1], scores[1]), n_th, a == action)
            state = state.apply(f, decode(action, f.n_parts, f.sites_per_part))[0]
            parents = fast.score(state), ref.score(state)
            if official and parents[1].measures.incorrectness <= n_th:
                poses = state.poses.copy()
                poses[state.in_assembly] = parents[1].transformation @ poses[state.in_assembly]
                state = dataclasses.replace(state, poses=poses)
    return result


# ---------------------------------------------------------------------- report


def _ms(values: list[float], q: float = 50) -> float:
    return 1e3 * float(np.percentile(values, q)) if values else float("nan")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run(short: str, opts: Options) -> tuple[list[str], list[str]]:
    name = SHORT_NAMES[short]
    rows, agree_rows = [], []
    ref_ms = REFERENCE_MS[short]
    here = here_sampling = float("nan")  # Open3D on the same states (official pass)
    for mode in opts.modes:
        env = _env(name, mode, opts.backend)
        sequences = _sequences(env, opts)
        t = time_steps(env, sequences, opts)
        invalid = time_invalid(env)
        rate = random_policy(env, opts.random_steps)
        step = _ms(t["step"])
        if t["open3d"]:
            here, here_sampling = _ms(t["open3d"]), _ms(t["open3d_sampling"])
        rows.append(
            f"{short:<11}{env.preset.n_points:>6} {mode:<9}{step:8.1f}{_ms(t['step'], 90):7.1f}"
            f"{_ms(t['score']):8.1f}{_ms(t['cached']):8.2f}{1e6 * np.median(t['hit']):7.1f}"
            f"{_ms(invalid):8.2f}{rate:8.0f}{ref_ms:6d}{ref_ms / step:6.1f}{_peak_mb():7.0f}"
            f"{_ms(t['floor']):7.1f}{ref_ms / _ms(t['floor']):7.1f}"
            + (f"{here:9.1f}{here_sampling:8.1f}{here / step:7.1f}" if opts.open3d else "")
        )
        if mode in ("official", "robust"):
            cfg = env.scorer.config
            ref_cfg = (
                dataclasses.replace(cfg, fast=None)
                if mode == "official"
                else dataclasses.replace(cfg, registration="global")
            )
            ref = CloudScorer(env.furniture, ref_cfg)
            fast = CloudScorer(env.furniture, cfg)
            a = agreement(env, fast, ref, sequences, opts)
            label = "official vs exact" if mode == "official" else "robust vs global"
            agree_rows.append(
                f"{short:<11}{label:<19}{a.steps:6d}{a.incompleteness:6d}{a.incorrectness:6d}"
                f"{a.both:6d}{a.near_ties:6d}{a.both_where_right:5d}/{a.ref_right:<4d}"
                f"{a.d_incompleteness:10.1e}{a.d_incorrectness:7d}{_ms(a.ref_cpu):8.1f}"
            )
    return rows, agree_rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--furniture", action="append", help="short paper name(s); default all")
    parser.add_argument("--repeat", type=int, default=1, help="timings per audit step")
    parser.add_argument("--quick", action="store_true", help="1 order, 1 wrong action per state")
    parser.add_argument("--global", dest="with_global", action="store_true", help="time global")
    parser.add_argument(
        "--backend", default="auto", choices=BACKENDS, help="ICP backend (ICPConfig.backend)"
    )
    parser.add_argument(
        "--open3d",
        action="store_true",
        help="also time the official code's reward step (Open3D) on the same states",
    )
    args = parser.parse_args()
    modes = ("official", "robust", "global") if args.with_global else ("official", "robust")
    opts = Options(
        n_sequences=1 if args.quick else 2,
        n_wrong=1 if args.quick else 2,
        repeat=args.repeat,
        random_steps=60 if args.quick else 200,
        modes=modes,
        open3d=args.open3d,
        backend=args.backend,
    )
    if args.open3d:
        try:
            import open3d  # noqa: F401
        except ImportError as err:
            raise SystemExit(
                f"--open3d needs Open3D: pip install open3d (and libusb-1.0-0 on Debian): {err}"
            ) from err
    names = args.furniture or list(REFERENCE_MS)
    unknown = sorted(set(names) - set(REFERENCE_MS))
    if unknown:
        raise SystemExit(f"unknown furniture {unknown}; valid: {sorted(REFERENCE_MS)}")
    print(machine_line())
    print(f"ICP backend: {resolve_backend(args.backend)}")
    print(
        f"{'furniture':<11}{'pts':>6} {'mode':<9}{'step':>8}{'p90':>7}{'score':>8}"
        f"{'cached':>8}{'hit':>7}{'invalid':>8}{'rand/s':>8}{'o3d':>6}{'x':>6}{'peakMB':>7}"
        f"{'floor':>7}{'x max':>7}"
        + (f"{'o3d here':>9}{'o3d smp':>8}{'x here':>7}" if args.open3d else "")
    )
    print(
        f"{'':<11}{'':>6} {'':<9}{'ms':>8}{'ms':>7}{'cpu ms':>8}{'ms':>8}{'us':>7}{'ms':>8}"
        f"{'':>8}{'ms':>6}{'':>6}{'':>7}{'ms':>7}{'':>7}"
        + (f"{'ms':>9}{'ms':>8}{'':>7}" if args.open3d else "")
    )
    all_agree = []
    for short in names:
        rows, agree_rows = run(short, opts)
        for row in rows:
            print(row, flush=True)
        all_agree += agree_rows
    print(f"\nreference peak memory of the official implementation: ~{REFERENCE_PEAK_MB} MB")
    print("\nAlg. 1 decisions on the same audit states (counts of equal decisions)")
    print(
        f"{'furniture':<11}{'pair':<19}{'steps':>6}{'inc':>6}{'cor':>6}{'both':>6}{'ties':>6}"
        f"{'right':>10}{'max|dinc|':>10}{'|dcor|':>7}{'ref ms':>8}"
    )
    print(
        "inc/cor/both: steps with equal decisions; ties: incompleteness disagreements where"
        " the reference's change was < 0.1 mm;\nright: equal decisions / steps the reference"
        " judged right (ground truth); max|dinc| (m), |dcor| (points): correct steps;"
        "\nref ms: median CPU ms of the reference's score (exact plain ICP / global search)"
    )
    for row in all_agree:
        print(row)


if __name__ == "__main__":
    main()
