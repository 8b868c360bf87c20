"""Issue 4's learning table: steps and wall-clock until the deterministic policy first
assembles the furniture correctly (SR_a = 1 by the geometric ground truth).

Every (algorithm, furniture, reward, seed) is an ordinary run directory of an experiment
grid (``assemblerl.experiments``), so a killed table resumes and finished runs are skipped.

Usage::

    python benchmarks/learning_table.py --out learning --steps 2048 --seeds 3 \\
        [--furniture proc_table_s0 lack agne ivar_chair tvunit] \\
        [--rewards assemblerl assemblerl-plus] [--algos maskable_ppo ppo] [--workers 1] \\
        [--set n_points=3000 learning_rate=1e-3 ...]

Prints one markdown row per (furniture, reward, algorithm): runs solved, first-solved step
and wall-clock second per seed ("-" = not solved within the budget).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from assemblerl.provenance import pin_vector_path

# as the assemblerl command does, before any module loads PyTorch and runs its first
# operation: PyTorch's AVX2 kernels where the CPU has AVX2, unless ATEN_CPU_CAPABILITY is set
pin_vector_path()

from assemblerl.experiments import make_grid, run_grid  # noqa: E402
from assemblerl.training import TrainConfig  # noqa: E402

DEFAULT_LIBRARY = Path(__file__).resolve().parents[2] / "shared" / "furniture" / "assemblerl"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="learning")
    parser.add_argument("--library", default=str(DEFAULT_LIBRARY))
    parser.add_argument(
        "--furniture", nargs="*", default=["proc_table_s0", "lack", "agne", "ivar_chair", "tvunit"]
    )
    parser.add_argument("--rewards", nargs="*", default=["assemblerl", "assemblerl-plus"])
    parser.add_argument("--algos", nargs="*", default=["maskable_ppo", "ppo"])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=2048)
    parser.add_argument("--eval-every", type=int, default=128)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="further TrainConfig fields"
    )
    args = parser.parse_args()
    print("| furniture | reward | algorithm | solved | first solved: steps | seconds |")
    print("|---|---|---|---|---|---|")
    for furniture in args.furniture:
        for reward in args.rewards:
            for algo in args.algos:
                base = TrainConfig(
                    library=args.library,
                    steps=args.steps,
                    masked=algo == "maskable_ppo",
                    eval_every=args.eval_every,
                    stop_when_solved=True,
                ).with_overrides(args.set)
                cells = make_grid([1], args.seeds, [furniture], [reward])
                start = time.perf_counter()
                results = run_grid(cells, Path(args.out) / algo, base, workers=args.workers)
                steps = [r.summary.get("first_solved_step") for r in results]
                secs = [r.summary.get("first_solved_seconds") for r in results]
                solved = sum(s is not None for s in steps)
                print(
                    f"| {furniture} | {reward} | {algo} | {solved}/{len(results)} "
                    f"| {', '.join('-' if s is None else str(s) for s in steps)} "
                    f"| {', '.join('-' if s is None else f'{s:.0f}' for s in secs)} |"
                    f"  <!-- {time.perf_counter() - start:.0f} s -->",
                    flush=True,
                )


if __name__ == "__main__":
    main()
