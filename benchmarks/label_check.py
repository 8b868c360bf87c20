"""Label check of every furniture of a library: do the files' labelled real sites rebuild
their assembled poses within the ground truth's tolerance? (:mod:`assemblerl.sitecheck`)

Usage: python benchmarks/label_check.py [--library ../shared/furniture/ikea]
[--sites-per-part 10] [NAME ...]

Prints one markdown row per furniture: parts, whether the greedy label assembly from the
seed (the paper preset's, else the largest part) is correct, its worst step (error and
tolerance, mm) and the parts no labelled site reaches.
"""

from __future__ import annotations

import argparse

from assemblerl.furniture.library import list_furniture, load_furniture
from assemblerl.furniture.mjcf import DEFAULT_SITES_PER_PART
from assemblerl.presets import with_preset_seed
from assemblerl.sitecheck import check_label_assembly


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("names", nargs="*", help="default: every furniture of --library")
    parser.add_argument("--library", default="../shared/furniture/ikea")
    parser.add_argument("--sites-per-part", type=int, default=DEFAULT_SITES_PER_PART)
    args = parser.parse_args()
    print(
        "| furniture | parts | label assembly | worst step | error mm | tolerance mm | unreached |"
    )
    print("|---|---|---|---|---|---|---|")
    passed = 0
    names = args.names or list_furniture(args.library)
    for name in names:
        furniture = with_preset_seed(load_furniture(name, args.library, args.sites_per_part))
        check = check_label_assembly(furniture)
        passed += check.ok
        worst = check.worst
        wrong = [s.part for s in check.steps if not s.correct]
        verdict = "correct" if check.ok else "incomplete"
        if wrong:
            verdict = "wrong: " + ", ".join(wrong)
        cells = (
            ("-", "-", "-")
            if worst is None
            else (worst.part, f"{1000 * worst.error:.1f}", f"{1000 * worst.tolerance:.1f}")
        )
        print(
            f"| {furniture.name} | {furniture.n_parts} | {verdict} | {' | '.join(cells)} "
            f"| {', '.join(check.unreached) or '-'} |",
            flush=True,
        )
    print(f"\n{passed} of {len(names)} assemble correctly by their labelled sites")


if __name__ == "__main__":
    main()
