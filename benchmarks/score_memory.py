"""Memory of the score cache: bytes one cached score holds, per reward (no asserts).

A score keeps its per-point arrays (registered P^t, distances to P^T, the part of every
point) only when the env's reward reads them (``Reward.reads_clouds``). For each
furniture and reward this collects the states of random valid attaching steps (fixed
seeds), empties the env's cache, scores them again under ``tracemalloc`` and prints the
traced bytes per cached score and what a full cache (``cache_size`` scores) would take.

Run: ``python benchmarks/score_memory.py [--furniture proc_table_s0 ...] [--points 10000]
[--reward assemblerl --reward assemblerl-plus] [--library DIR]``.
"""

from __future__ import annotations

import argparse
import tracemalloc

import numpy as np

from assemblerl.env.assembly_env import AssemblyEnv


def states_of_random_steps(env: AssemblyEnv, episodes: int, depth: int, seed: int) -> list:
    """States after up to ``depth`` random valid attaching steps, ``episodes`` times."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        env.reset(seed=seed)
        for _ in range(depth):
            action = int(rng.choice(np.flatnonzero(env.action_masks())))
            _, _, terminated, truncated, _ = env.step(action)
            out.append(env.state)
            if terminated or truncated:
                break
    return out


def bytes_per_score(env: AssemblyEnv, states: list) -> tuple[int, float]:
    """Distinct scores computed and traced bytes each, the cache emptied first."""
    env.scorer.clear_cache()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for state in states:
        env.scorer.score(state)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    n = env.scorer.stats.misses
    return n, (after - before) / max(n, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--furniture", nargs="+", default=["proc_table_s0"])
    parser.add_argument("--reward", action="append", default=None)
    parser.add_argument("--points", type=int, default=10000)
    parser.add_argument("--library", default=None)
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--depth", type=int, default=3)
    args = parser.parse_args()
    rewards = args.reward or ["assemblerl", "assemblerl-plus"]
    columns = (
        "furniture", "points", "reward", "keeps clouds", "scores", "bytes per score",
        "full cache MB",
    )  # fmt: skip
    print("| " + " | ".join(columns) + " |")
    print("|---" * len(columns) + "|")
    for name in args.furniture:
        for reward in rewards:
            env = AssemblyEnv(name, reward=reward, library=args.library, n_points=args.points)
            states = states_of_random_steps(env, args.episodes, args.depth, seed=0)
            n, each = bytes_per_score(env, states)
            full = each * env.scorer.config.cache_size / 1e6
            keep = env.scorer.config.keep_clouds
            print(f"| {name} | {args.points} | {reward} | {keep} | {n} | {each:.0f} | {full:.1f} |")


if __name__ == "__main__":
    main()
