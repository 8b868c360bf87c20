"""The compiled ICP backend (numba) against the numpy one on the paper's furniture:
speed, and whether anything but the last bits changes (timings only: no asserts).

For every furniture of ``/work/shared/furniture/assemblerl`` (paper presets) and
registration mode, the audit states of ``benchmarks/env_step.py --quick`` (one correct
order, wrong attaching actions at every state along it) are scored by two scorers that
differ only in ``ICPConfig.backend``, with ``env_step.agreement`` (numba as the fast
scorer, numpy as the reference). Printed per furniture and mode: median wall ms per
uncached score with each backend and their ratio; then how many steps differ in ICP
iterations, the largest pose difference, the largest incorrectness difference (points,
any step) and the number of steps whose Alg. 1 decisions differ.

Before that, the compiled surface sampling
(:mod:`assemblerl.geometry.compiled_sampling`): on the same states, P^t drawn by the
scorer's sampler with each backend, interleaved; median wall ms per draw, their ratio,
and whether every cloud was bitwise the same.

Then the compiled loop's remembered neighbours (``compiled.REMEMBER``): the same states
scored with and without, interleaved, 3 times each: median CPU ms per uncached score,
their ratio, and whether every score (iterations, pose, distances) was bitwise the same.

With ``--against REV`` (a git revision of this repository), a fourth table: the compiled
ICP loop of REV's :mod:`assemblerl.geometry.compiled` against this checkout's, on the ICP
calls that scoring the same states makes in both modes (recorded once, then replayed on
both modules interleaved, ``--repeat`` times each): per furniture and mode, the calls,
the sum of their fastest wall ms with each module, the ratio, and whether every result
(pose, distances, iterations) was bitwise the same. It measures a change to the compiled
loops with everything else held fixed.

Run: ``python benchmarks/compiled_bench.py [--furniture liden ...] [--wrong 1]
[--only sampling|remember|icp|against] [--against REV [--repeat 3]]``. The first run in a
fresh environment compiles the loops (about a minute; cached after; REV's module is
compiled once per revision, in ``~/.cache/assemblerl/compiled_at``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
from env_step import (
    REFERENCE_MS,
    Options,
    _child,
    _env,
    _replay,
    _sequences,
    agreement,
    audit_actions,
)

from assemblerl.assembly.state import AssemblyState
from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.geometry import compiled
from assemblerl.presets import SHORT_NAMES
from assemblerl.provenance import machine_line
from assemblerl.reward.scoring import CloudScorer


def _states(env: AssemblyEnv, opts: Options) -> list[AssemblyState]:
    """The audit states of ``env``: along one correct order, the correct child and
    ``opts.n_wrong`` wrong children of every state."""
    states = []
    rng = np.random.default_rng(1)
    for seq in _sequences(env, opts):
        for depth, action in enumerate(seq):
            _replay(env, seq[:depth])
            assert env.state is not None
            states += [_child(env, a) for a in audit_actions(env, env.state, action, rng, opts)]
    return states


def _same(a: object, b: object) -> bool:
    """Whether two registrations (scores or ICP results) have the same iterations, pose
    and distances, bitwise."""
    return (
        a.n_iterations == b.n_iterations
        and np.array_equal(a.transformation, b.transformation)
        and np.array_equal(a.distances, b.distances)
    )


def sampling(furniture: list[str], opts: Options, repeat: int = 5) -> None:
    """The sampling table (see the module docstring)."""
    print(f"{'furniture':<11}{'states':>7}{'numpy ms':>9}{'numba ms':>9}{'x':>6}{'same':>6}")
    for short in furniture:
        env = _env(SHORT_NAMES[short], "official")
        sampler, scorer = env.scorer.sampler, env.scorer
        states = _states(env, opts)
        wall: dict[str, list[float]] = {"numpy": [], "numba": []}
        same = True
        for state in states:
            clouds = {}
            for _ in range(repeat):
                for backend in wall:
                    sampler.backend = backend
                    start = time.perf_counter()
                    clouds[backend] = scorer.sample_partial(state)
                    wall[backend].append(time.perf_counter() - start)
            same &= all(np.array_equal(a, b) for a, b in zip(*clouds.values(), strict=True))
        slow, fast = 1e3 * np.median(wall["numpy"]), 1e3 * np.median(wall["numba"])
        print(
            f"{short:<11}{len(states):7d}{slow:9.2f}{fast:9.2f}{slow / fast:6.1f}"
            f"{'yes' if same else 'NO':>6}",
            flush=True,
        )


def remember(furniture: list[str], opts: Options, repeat: int = 3) -> None:
    """The remembered-neighbours table (see the module docstring)."""
    print(f"{'furniture':<11}{'mode':<9}{'states':>7}{'without':>8}{'with':>8}{'x':>6}{'same':>6}")
    for short in furniture:
        for mode in ("official", "robust"):
            env = _env(SHORT_NAMES[short], mode)
            scorer = env.scorer
            states = _states(env, opts)
            cpu: dict[bool, list[float]] = {False: [], True: []}
            same = True
            try:
                for _ in range(repeat):
                    for state in states:
                        scores = {}
                        for flag in cpu:
                            compiled.REMEMBER = flag
                            scorer.evict(state)
                            start = time.process_time()
                            scores[flag] = scorer.score(state)
                            cpu[flag].append(time.process_time() - start)
                        same &= _same(scores[False], scores[True])
            finally:
                compiled.REMEMBER = True
            slow, fast = 1e3 * np.median(cpu[False]), 1e3 * np.median(cpu[True])
            print(
                f"{short:<11}{mode:<9}{len(states):7d}{slow:8.1f}{fast:8.1f}{slow / fast:6.2f}"
                f"{'yes' if same else 'NO':>6}",
                flush=True,
            )


def module_at(rev: str) -> ModuleType:
    """:mod:`assemblerl.geometry.compiled` as it was at git revision ``rev``, imported
    under a name of its own (its numba cache beside it, so it compiles once)."""
    root = Path(__file__).resolve().parents[1]
    sha = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "--verify", f"{rev}^{{commit}}"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    name = f"compiled_at_{sha[:12]}"
    folder = Path.home() / ".cache" / "assemblerl" / "compiled_at" / sha[:12]
    path = folder / f"{name}.py"
    if not path.exists():
        source = subprocess.run(
            ["git", "-C", str(root), "show", f"{sha}:src/assemblerl/geometry/compiled.py"],
            check=True,
            capture_output=True,
        ).stdout
        folder.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(".part")
        partial.write_bytes(source)
        partial.replace(path)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def _recorded_icp_calls() -> Iterator[list[tuple]]:
    """Every ``CompiledTarget.icp`` call made inside: (target points, source, config,
    init)."""
    calls: list[tuple] = []
    icp = compiled.CompiledTarget.icp

    def record(self, source, config, init):
        calls.append((self.points, np.array(source), config, np.array(init)))
        return icp(self, source, config, init)

    compiled.CompiledTarget.icp = record
    try:
        yield calls
    finally:
        compiled.CompiledTarget.icp = icp


def against(furniture: list[str], opts: Options, rev: str, repeat: int) -> None:
    """The table of REV's compiled loop against this checkout's (module docstring)."""
    old = module_at(rev)
    print(f"compiled loop of {rev} (old) against this checkout's (new)")
    print(f"{'furniture':<11}{'mode':<9}{'calls':>6}{'old ms':>8}{'new ms':>8}{'x':>6}{'same':>6}")
    ratios = []
    for short in furniture:
        for mode in ("official", "robust"):
            env = _env(SHORT_NAMES[short], mode)
            with _recorded_icp_calls() as calls:
                for state in _states(env, opts):
                    env.scorer.evict(state)
                    env.scorer.score(state)
            wall = np.zeros((2, len(calls)))
            same = True
            for k, (points, source, config, init) in enumerate(calls):
                targets = (old.compiled_target(points), compiled.compiled_target(points))
                same &= _same(*(t.icp(source, config, init) for t in targets))
                times: list[list[float]] = [[], []]
                for _ in range(repeat):
                    for j, target in enumerate(targets):
                        start = time.perf_counter()
                        target.icp(source, config, init)
                        times[j].append(time.perf_counter() - start)
                wall[:, k] = [min(t) for t in times]
            slow, fast = 1e3 * wall.sum(axis=1)
            ratios.append(slow / fast)
            print(
                f"{short:<11}{mode:<9}{len(calls):6d}{slow:8.1f}{fast:8.1f}{slow / fast:6.2f}"
                f"{'yes' if same else 'NO':>6}",
                flush=True,
            )
    print(f"x: {min(ratios):.2f}-{max(ratios):.2f}, median {np.median(ratios):.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--furniture", nargs="+", default=list(REFERENCE_MS))
    parser.add_argument("--wrong", type=int, default=1, help="wrong actions per state")
    parser.add_argument(
        "--only",
        choices=("sampling", "remember", "icp", "against"),
        help="one of the tables",
    )
    parser.add_argument("--against", metavar="REV", help="git revision for the fourth table")
    parser.add_argument("--repeat", type=int, default=3, help="replays of each call (--against)")
    args = parser.parse_args()
    if args.only == "against" and not args.against:
        parser.error("--only against needs --against REV")
    opts = Options(n_sequences=1, n_wrong=args.wrong, repeat=1, random_steps=0, modes=())
    print(machine_line())
    if args.against and args.only in (None, "against"):
        against(args.furniture, opts, args.against, args.repeat)
        if args.only == "against":
            return
    if args.only in (None, "sampling"):
        sampling(args.furniture, opts)
    if args.only in (None, "remember"):
        remember(args.furniture, opts)
    if args.only not in (None, "icp"):
        return
    print(
        f"{'furniture':<11}{'mode':<9}{'steps':>6}{'numpy ms':>9}{'numba ms':>9}{'x':>6}"
        f"{'its!=':>6}{'max|dT|':>9}{'|dcor|':>7}{'dec!=':>6}"
    )
    for short in args.furniture:
        for mode in ("official", "robust"):
            env = _env(SHORT_NAMES[short], mode, "numpy")
            cfg = env.scorer.config
            scorers = {
                backend: CloudScorer(
                    env.furniture,
                    dataclasses.replace(cfg, icp=dataclasses.replace(cfg.icp, backend=backend)),
                )
                for backend in ("numba", "numpy")
            }
            a = agreement(env, scorers["numba"], scorers["numpy"], _sequences(env, opts), opts)
            slow, fast = 1e3 * np.median(a.ref_wall), 1e3 * np.median(a.fast_wall)
            print(
                f"{short:<11}{mode:<9}{a.steps:6d}{slow:9.1f}{fast:9.1f}{slow / fast:6.2f}"
                f"{a.iterations_differ:6d}{a.d_pose:9.1e}{a.d_incorrectness_any:7d}"
                f"{a.steps - a.both:6d}",
                flush=True,
            )


if __name__ == "__main__":
    main()
