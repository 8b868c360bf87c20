"""Table I: combinatorial complexity of the paper's 11 furniture, ours against the paper.

Usage: python benchmarks/table1_counts.py [--library ../shared/furniture/assemblerl] [NAME ...]

Prints one markdown row per furniture as soon as it is counted. Columns (all exhaustive
counts of correct action sequences from the paper's seed part (its preset), see
:mod:`assemblerl.complexity`):

- ``assembly``: the geometric ground truth as SR_a uses it (one seed symmetry for the whole
  assembly);
- ``part``: each part may use its own seed symmetry (the convention of the paper's hand
  count, e.g. Lack 9216);
- ``real sites``: ``assembly`` restricted to real (non-distractor) sites;
- ``label``: label rule only (``a-b`` with ``b-a``), no geometry;
- ``assemblies``: distinct final assemblies of the ``assembly`` count;
- ``sym``: seed symmetries found;
- ``pairs``: site pairs that place a part correctly next to its neighbour at its target
  pose (real-real + with a distractor); ``--explain`` lists the distractor ones.

``--no-assemblies`` skips the distinct-assembly count (a state search: minutes on Liden);
``--seed-rule area`` counts from the largest part instead of the preset's seed (Liden's
row in the README: ``--seed-rule area --no-assemblies shelf_liden_0922``; from its preset
seed ``9_part9`` the search does not finish in half an hour). ``--time-limit S`` gives
each count S seconds (default 120, as ``assemblerl library show --count-limit``; 0 lets
every count run to its end); a cell past it reads ``stopped (N nodes)``, the placement
nodes built by then (the cheaper ``real sites`` and ``label`` counts often finish when
the others do not). So the default run ends: its Liden row, from ``9_part9``, says how far
each count got.
``--all`` counts every furniture of ``--library``, ``--sites-per-part`` pads with
generated distractors (the IKEA originals: ``--library ../shared/furniture/ikea --all
--sites-per-part 10 --time-limit 20 --no-assemblies``); a furniture with generated
distractors gets no paper figure, which counted the paper's own files.
"""

from __future__ import annotations

import argparse
import time

from assemblerl.complexity import (
    CountTimeLimitError,
    correct_site_pairs,
    count_correct_sequences,
    n_sequences,
)
from assemblerl.furniture.library import list_furniture, load_furniture
from assemblerl.furniture.mjcf import DEFAULT_SITES_PER_PART, GENERATED_SITE
from assemblerl.groundtruth import GroundTruth, GroundTruthConfig
from assemblerl.presets import resolve_name, with_preset_seed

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
    parser.add_argument(
        "--all", action="store_true", help="every furniture of --library in place of NAMES"
    )
    parser.add_argument(
        "--sites-per-part",
        type=int,
        default=DEFAULT_SITES_PER_PART,
        help="sites per part, distractors pad the real ones (IKEA originals: 10 fits all 35)",
    )
    parser.add_argument(
        "--time-limit",
        type=float,
        default=120.0,
        help="seconds each count may take (0: no limit); past it the cell says how far "
        "the search got",
    )
    parser.add_argument("--explain", action="store_true", help="list distractor pairs")
    parser.add_argument("--no-assemblies", action="store_true")
    parser.add_argument(
        "--progress", type=int, default=0, help="print search statistics every N entries"
    )
    parser.add_argument(
        "--seed-rule",
        choices=["preset", "area"],
        default="preset",
        help="seed part: the paper preset's (default) or the largest by surface area",
    )
    args = parser.parse_args()
    if not args.time_limit >= 0:
        parser.error(f"--time-limit must be >= 0 seconds, got {args.time_limit}")
    names = list_furniture(args.library) if args.all else args.names
    print(
        "| furniture | parts | paper correct / all | ours: assembly | part | real sites "
        "| label | assemblies | sym | pairs | all (Eq. 3) | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for given in names:
        # short paper names (lack) and paths work: the row and the paper's numbers go by
        # the XML name
        furniture = load_furniture(resolve_name(given), args.library, args.sites_per_part)
        name = furniture.name
        if args.seed_rule == "preset":
            furniture = with_preset_seed(furniture)  # the paper's seed part
        start = time.perf_counter()
        limit = args.time_limit or None
        strict = GroundTruth(furniture, GroundTruthConfig(symmetry="assembly"))
        loose = GroundTruth(furniture, GroundTruthConfig(symmetry="part"))
        generated = any(GENERATED_SITE in s.name for part in furniture.parts for s in part.sites)
        # the paper counted its own files' sites: no figure for distractors we generated
        paper = PAPER.get(name) if not generated else None
        n, correct, total = paper or (furniture.n_parts, "-", "-")
        main_count = _count(furniture, strict, progress=args.progress, time_limit=limit)
        part = _count(furniture, loose, time_limit=limit)
        real = _count(furniture, strict, rule="real-sites", time_limit=limit)
        label = _count(furniture, None, rule="label", time_limit=limit)
        assemblies = "-"
        if not args.no_assemblies and isinstance(main_count, int):
            try:  # the state search can take far longer than the count (Liden)
                finals = count_correct_sequences(
                    furniture, strict, method="states", assemblies=True, time_limit=limit
                )
            except CountTimeLimitError as exc:
                assemblies = _cell(exc)
            else:
                assert finals.correct == main_count
                assemblies = f"{finals.assemblies:,}"
        pairs = correct_site_pairs(furniture, strict)
        n_real = sum(p.real for p in pairs)
        seconds = time.perf_counter() - start
        cells = " | ".join(_cell(c) for c in (main_count, part, real, label))
        print(
            f"| {name} | {n} | {correct} / {total} | {cells} | {assemblies} "
            f"| {len(strict.seed_symmetries)} | {n_real} + {len(pairs) - n_real} "
            f"| {n_sequences(furniture.n_parts, furniture.sites_per_part):.3g} "
            f"| {seconds:.0f} |",
            flush=True,
        )
        if args.explain:
            _explain(furniture, pairs)


def _count(furniture, truth, **options) -> int | CountTimeLimitError:
    """The number of correct sequences, or the error of a count stopped at its limit."""
    try:
        return count_correct_sequences(furniture, truth, **options).correct
    except CountTimeLimitError as exc:
        return exc


def _cell(count: int | CountTimeLimitError) -> str:
    if isinstance(count, CountTimeLimitError):
        return f"stopped ({count.nodes:,} nodes)"
    return f"{count:,}"


def _explain(furniture, pairs) -> None:
    parts = furniture.parts
    for p in pairs:
        if p.real:
            continue
        a = parts[p.fixed].sites[p.site_fixed]
        b = parts[p.free].sites[p.site_free]
        print(
            f"    {parts[p.fixed].name}:{a.name.split(',')[-1]} + "
            f"{parts[p.free].name}:{b.name.split(',')[-1]}: {1000 * p.error:.1f} mm"
        )


if __name__ == "__main__":
    main()
