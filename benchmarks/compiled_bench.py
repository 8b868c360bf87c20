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

Run: ``python benchmarks/compiled_bench.py [--furniture liden ...] [--wrong 1]
[--only sampling|icp]``. The first run in a fresh environment compiles the loops (about
a minute; cached after).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from env_step import REFERENCE_MS, Options, _child, _env, _replay, _sequences, agreement

from assemblerl.oracle import split_actions
from assemblerl.presets import SHORT_NAMES
from assemblerl.reward.scoring import CloudScorer


def sampling(furniture: list[str], opts: Options, repeat: int = 5) -> None:
    """The sampling table (see the module docstring)."""
    print(f"{'furniture':<11}{'states':>7}{'numpy ms':>9}{'numba ms':>9}{'x':>6}{'same':>6}")
    for short in furniture:
        env = _env(SHORT_NAMES[short], "official")
        sampler, scorer = env.scorer.sampler, env.scorer
        states = []
        rng = np.random.default_rng(1)
        for seq in _sequences(env, opts):
            for depth, action in enumerate(seq):
                _replay(env, seq[:depth])
                assert env.state is not None
                wrong = split_actions(env.ground_truth, env.state)[1]
                picks = rng.choice(wrong, min(opts.n_wrong, len(wrong)), replace=False)
                states += [_child(env, int(a)) for a in [action, *picks]]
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--furniture", nargs="+", default=list(REFERENCE_MS))
    parser.add_argument("--wrong", type=int, default=1, help="wrong actions per state")
    parser.add_argument("--only", choices=("sampling", "icp"), help="one of the two tables")
    args = parser.parse_args()
    opts = Options(n_sequences=1, n_wrong=args.wrong, repeat=1, random_steps=0, modes=())
    if args.only != "icp":
        sampling(args.furniture, opts)
    if args.only == "sampling":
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
