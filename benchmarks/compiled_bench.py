"""The compiled ICP backend (numba) against the numpy one on the paper's furniture:
speed, and whether anything but the last bits changes (timings only: no asserts).

For every furniture of ``/work/shared/furniture/assemblerl`` (paper presets) and
registration mode, the audit states of ``benchmarks/env_step.py`` (correct orders and
wrong attaching actions at every state along them) are scored by two scorers that
differ only in ``ICPConfig.backend``. Printed per furniture and mode: median wall ms per
uncached score with each backend and their ratio; then how many states differ in ICP
iterations, the largest pose difference, the largest incorrectness difference (points)
and the number of Alg. 1 decisions that differ.

Run: ``python benchmarks/compiled_bench.py [--furniture liden ...] [--wrong 1]``. The
first run in a fresh environment compiles the loops (about a minute; cached after).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from env_step import REFERENCE_MS, Options, _child, _env, _replay, _sequences

from assemblerl.assembly.state import AssemblyState
from assemblerl.env.assembly_env import AssemblyEnv
from assemblerl.oracle import split_actions
from assemblerl.presets import SHORT_NAMES
from assemblerl.reward.scoring import CloudScorer, Score, decisions


def audit_pairs(short: str, mode: str, n_wrong: int) -> tuple[list, int, AssemblyEnv]:
    """(parent, child) states of one correct order and ``n_wrong`` wrong actions per
    state, the preset's n_th and the (numpy-backend) env that made them."""
    env = _env(SHORT_NAMES[short], mode, "numpy")
    rng = np.random.default_rng(1)
    pairs: list[tuple[AssemblyState, AssemblyState]] = []
    for seq in _sequences(env, Options(1, n_wrong, 1, 0, (mode,))):
        for depth, action in enumerate(seq):
            _replay(env, seq[:depth])
            assert env.state is not None
            parent = env.state
            wrong = split_actions(env.ground_truth, parent)[1]
            picks = rng.choice(wrong, min(n_wrong, len(wrong)), replace=False)
            pairs += [(parent, _child(env, int(a))) for a in [action, *picks]]
    return pairs, env.preset.n_th, env


def score_all(env: AssemblyEnv, backend: str, pairs: list, n_th: int) -> tuple[list, list[float]]:
    """Scores, Alg. 1 decisions and wall seconds of every child with one backend."""
    cfg = env.scorer.config
    scorer = CloudScorer(
        env.furniture, dataclasses.replace(cfg, icp=dataclasses.replace(cfg.icp, backend=backend))
    )
    scorer.score(pairs[0][0])  # anchors, indices, compiled target: not timed
    out, times = [], []
    for parent, child in pairs:
        before = scorer.score(parent)
        start = time.perf_counter()
        score = scorer.score(child)
        times.append(time.perf_counter() - start)
        out.append((score, decisions(before, score, n_th)))
    return out, times


def compare(a: list[tuple[Score, tuple]], b: list[tuple[Score, tuple]]) -> tuple:
    """States whose ICP iterations differ, largest pose difference, largest
    incorrectness difference, and decisions that differ."""
    pairs = list(zip(a, b, strict=True))
    iterations = sum(x.n_iterations != y.n_iterations for (x, _), (y, _) in pairs)
    pose = max(float(np.abs(x.transformation - y.transformation).max()) for (x, _), (y, _) in pairs)
    points = max(
        abs(x.measures.incorrectness - y.measures.incorrectness) for (x, _), (y, _) in pairs
    )
    decided = sum(p != q for (_, p), (_, q) in pairs)
    return iterations, pose, points, decided


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--furniture", nargs="+", default=list(REFERENCE_MS))
    parser.add_argument("--wrong", type=int, default=1, help="wrong actions per state")
    args = parser.parse_args()
    print(
        f"{'furniture':<11}{'mode':<9}{'states':>7}{'numpy ms':>9}{'numba ms':>9}{'x':>6}"
        f"{'its!=':>6}{'max|dT|':>9}{'|dcor|':>7}{'dec!=':>6}"
    )
    for short in args.furniture:
        for mode in ("official", "robust"):
            pairs, n_th, env = audit_pairs(short, mode, args.wrong)
            slow, t_slow = score_all(env, "numpy", pairs, n_th)
            fast, t_fast = score_all(env, "numba", pairs, n_th)
            its, pose, points, decided = compare(slow, fast)
            a, b = 1e3 * np.median(t_slow), 1e3 * np.median(t_fast)
            print(
                f"{short:<11}{mode:<9}{len(pairs):7d}{a:9.1f}{b:9.1f}{a / b:6.2f}"
                f"{its:6d}{pose:9.1e}{points:7d}{decided:6d}",
                flush=True,
            )


if __name__ == "__main__":
    main()
