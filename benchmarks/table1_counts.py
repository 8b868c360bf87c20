"""Table I: combinatorial complexity of the paper's 11 furniture, ours against the paper.

Usage: python benchmarks/table1_counts.py [--library ../shared/furniture/assemblerl] [NAME ...]
Prints one markdown row per furniture as soon as it is counted.
"""

from __future__ import annotations

import argparse
import time

from assemblerl.complexity import count_correct_sequences
from assemblerl.furniture.library import load_furniture

PAPER = {  # name: (parts, correct, total) as printed in Table I of the paper
    "chair_agne_0007": (3, "2", "518 (sic; Eq. 3 gives 5184)"),
    "chair_bernhard_0146": (3, "2", "5184"),
    "swivel_chair_0700": (3, "1", "5184"),
    "chair_bertil_0148": (5, "12", "0.9e9"),
    "chair_ivar_0668": (5, "136", "0.9e9"),
    "desk_mikael_1064": (4, "8", "1.7e6"),
    "table_klubbo_0743": (5, "8", "0.9e9"),
    "table_lack_0825": (5, "9216", "0.9e9"),
    "tvunit_0406": (5, "104", "0.9e9"),
    "shelf_ivar_0678": (6, "14400", "0.8e12"),
    "shelf_liden_0922": (11, "2e7", "4.8e28"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("names", nargs="*", default=list(PAPER))
    parser.add_argument("--library", default="../shared/furniture/assemblerl")
    args = parser.parse_args()
    print("| furniture | parts | paper correct / all | ours correct / all | states | seconds |")
    print("|---|---|---|---|---|---|")
    for name in args.names:
        furniture = load_furniture(name, args.library)
        start = time.perf_counter()
        result = count_correct_sequences(furniture)
        seconds = time.perf_counter() - start
        n, correct, total = PAPER.get(name, (furniture.n_parts, "-", "-"))
        print(
            f"| {name} | {n} | {correct} / {total} | {result.correct:,} / {result.total:.3g} "
            f"| {result.states:,} | {seconds:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
