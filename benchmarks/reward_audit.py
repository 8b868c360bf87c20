"""Reward audit of the paper's 11 furniture (or any), both registration modes.

Prints per furniture and reward: the share of geometrically correct steps given +5
("accepted") and the share of wrong attaching steps rejected (-5 or -10), and the
per-step incompleteness / incorrectness along the first correct order.

Run: ``python benchmarks/reward_audit.py [--library ../shared/furniture/assemblerl]
[--furniture lack] [--registration robust official] [--save audit.pkl] [--points 10000]``;
procedural names (``--furniture proc_table_s1 proc_chair_s0``) come from the built-in
library. ``--points`` replaces the presets' number of points of P^t and P^T.
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path

from assemblerl.audit import audit_furniture, summarize
from assemblerl.presets import SHORT_NAMES

DEFAULT_LIBRARY = Path(__file__).resolve().parents[2] / "shared" / "furniture" / "assemblerl"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--library", default=str(DEFAULT_LIBRARY))
    parser.add_argument("--furniture", nargs="*", default=list(SHORT_NAMES))
    parser.add_argument("--registration", nargs="*", default=["robust", "official"])
    parser.add_argument("--rewards", nargs="*", default=["assemblerl", "assemblerl-plus"])
    parser.add_argument("--orders", type=int, default=3)
    parser.add_argument("--wrong", type=int, default=8)
    parser.add_argument("--save", help="pickle every audited step (with scores) here")
    parser.add_argument(
        "--points", type=int, help="points of P^t and P^T instead of the presets' (all furniture)"
    )
    args = parser.parse_args()
    if args.orders < 1 or args.wrong < 0:
        parser.error(f"--orders must be >= 1 and --wrong >= 0, got {args.orders}, {args.wrong}")
    rows, saved = [], {}
    print("| furniture | registration | reward | correct accepted | wrong rejected | s |")
    print("|---|---|---|---|---|---|")
    for name in args.furniture:
        for mode in args.registration:
            start = time.perf_counter()
            steps = audit_furniture(
                name,
                args.rewards,
                mode,
                args.library,
                n_orders=args.orders,
                n_wrong=args.wrong,
                n_points=args.points,  # None: the presets'
            )
            seconds = time.perf_counter() - start
            saved[(name, mode)] = steps
            for s in summarize(name, mode, steps):
                rows.append(s)
                print(
                    f"| {name} | {mode} | {s.reward_name} | {s.accepted}/{s.n_correct} "
                    f"({100 * s.accepted_share:.0f}%) | {s.rejected}/{s.n_wrong} "
                    f"({100 * s.rejected_share:.0f}%) | {seconds:.0f} |",
                    flush=True,
                )
            first = [
                s for s in steps if s.correct and s.order == 0 and s.reward_name == args.rewards[0]
            ]
            print(
                f"|  | {mode} | per step (order 0): incompleteness "
                + " ".join(f"{1000 * s.incompleteness:.1f}mm" for s in first)
                + "; incorrectness "
                + " ".join(str(s.incorrectness) for s in first)
                + " |  |  |  |",
                flush=True,
            )
    if args.save:
        with open(args.save, "wb") as fh:
            pickle.dump(saved, fh)


if __name__ == "__main__":
    main()
