"""The measures behind ``assemblerl-plus``'s decisions on a saved reward audit.

For every furniture of a pickle written by ``benchmarks/reward_audit.py --save``: the
smallest new-surface shares (``gain``) of the correct steps, and the measures of every
step the reward misjudged (a correct step rejected, a wrong one accepted) or rejected by
the new-surface share alone, as fractions of the furniture's size where they are
lengths. This is how the constants of :class:`~assemblerl.reward.plus.PlusConfig` are
checked against the audit.

``--features`` instead asks whether other per-part measures would separate the steps
the reward must tell apart: the correct and the wrong steps that pass checks 1 and 2
(only check 3 can reject those). For every furniture and candidate measure it prints
the range over each group and how many steps a single threshold must misjudge at best;
then, per measure, the one threshold for all furniture in place of check 3 that brings
the most furniture to 95/95 (steps that fail checks 1 or 2 count as rejected). The
candidates (all from the registered clouds, no ground truth):

* ``gain@c``: check 3's new-surface share with a cover radius of ``c`` x D;
* ``nearest``: of the target points within check 3's cover of the new part, the share
  whose nearest point of P^t is the new part's;
* ``dratio``: over the same target points, mean distance to P^t over mean distance to
  the other parts (both capped at the cover radius): how much the new part brings them
  closer;
* ``mratio``: the new part's median distance to P^T over the median of the other parts'
  medians (is it placed worse than the assembly it joins?);
* ``count``: the number of target points only the new part explains (check 3's
  numerator) over the number P^T has on a surface of the new part's area (its area
  share times the size of P^T): a share of the part's own size rather than of the
  target points near it, so a small part is not judged by the large ones it touches
  (audits saved before this measure existed carry no areas and skip it);
* ``refined``: the new part's median distance to P^T (over D) after a rigid ICP of its
  points alone onto P^T (pairs within check 1's far distance, at most
  ``REFINE_ITERATIONS`` steps): the site frames leave correct parts up to ~2 cm off
  their targets, so does a small motion of its own bring the part onto the target
  surface, and a wrong one not?

Run: ``python benchmarks/reward_audit.py --registration robust --rewards assemblerl-plus
--save audit.pkl && python benchmarks/plus_checks.py audit.pkl [--features]``
"""

from __future__ import annotations

import argparse
import pickle
from dataclasses import dataclass, field

import numpy as np

from assemblerl.audit import AuditStep, AuditSummary
from assemblerl.geometry.icp import ICPConfig, icp
from assemblerl.geometry.measures import build_tree
from assemblerl.geometry.transforms import transform_points
from assemblerl.reward.plus import PartCheck, PlusConfig, check_part, new_surface_share

GAIN_COVERS = (0.003, 0.005, 0.008, 0.015)
"""Cover radii (fractions of D) of the ``gain@c`` candidates; 0.015 is check 3's."""
REFINE_ITERATIONS = 60
"""At most this many ICP steps of the ``refined`` candidate's per-part refinement."""


def _measures(c: PartCheck, scale: float) -> str:
    return (
        f"median {c.median / scale:.4f} D, far {c.far_share:.3f}, "
        f"earlier far {c.worst_earlier_far_share:.3f}, gain {c.gain_share:.2f}"
    )


def features(step: AuditStep, config: PlusConfig) -> dict[str, float]:
    """The candidate measures of ``step``'s new part (see the module docstring)."""
    score, scale = step.score, step.scale
    assert score is not None and score.points is not None and score.target is not None
    mine = score.labels == step.attached
    points, target = score.points.astype(np.float64), score.target
    if mine.all() or not mine.any():
        return {}
    others = build_tree(points[~mine])
    out = {
        f"gain@{cover}": new_surface_share(points[mine], others, target, cover * scale)
        for cover in GAIN_COVERS
    }
    to_mine = build_tree(points[mine]).query(target, k=1)[0]
    to_others = others.query(target, k=1)[0]
    radius = config.cover * scale
    near = to_mine < radius
    if near.any():
        # the nearest point of P^t is the new part's where it is nearer than the others'
        out["nearest"] = float(np.mean(to_mine[near] < to_others[near]))
        capped_all = np.minimum(np.minimum(to_mine[near], to_others[near]), radius)
        out["dratio"] = float(np.mean(capped_all) / np.mean(np.minimum(to_others[near], radius)))
    if step.area_share:
        explained = np.sum(near & (to_others >= radius))
        out["count"] = float(explained / (len(target) * step.area_share))
    other_medians = [
        np.median(score.part_distances(int(q))) for q in np.unique(score.labels[~mine])
    ]
    median = np.median(score.part_distances(step.attached))
    out["mratio"] = float(median / max(np.median(other_medians), 1e-12))
    target_tree = build_tree(target)
    refine = ICPConfig(
        max_iterations=REFINE_ITERATIONS, max_correspondence_distance=config.far * scale
    )
    moved = transform_points(
        icp(points[mine], target_tree, target, refine).transformation, points[mine]
    )
    out["refined"] = float(np.median(target_tree.query(moved, k=1)[0])) / scale
    return out


def best_threshold(correct: list[float], wrong: list[float]) -> tuple[int, str]:
    """Fewest steps misjudged by one threshold on a measure (either direction), and the
    direction that achieves it ("correct >=" or "correct <=")."""
    values = np.array([*correct, *wrong])
    is_ok = np.array([True] * len(correct) + [False] * len(wrong))
    best = (len(values), "")
    for cut in np.unique(values):
        for sign, label in ((1, "correct >="), (-1, "correct <=")):
            accept = sign * values >= sign * cut
            best = min(best, (int(np.sum(accept != is_ok)), label))
    return best


@dataclass
class _Furniture:
    """One furniture's steps for the candidate measures: the measures of the steps that
    pass checks 1 and 2, by ground truth, and the counts of all its steps."""

    correct: list[dict[str, float]] = field(default_factory=list)
    wrong: list[dict[str, float]] = field(default_factory=list)
    n_correct: int = 0
    n_wrong: int = 0


def _meets(f: _Furniture, key: str, cut: float, sign: int) -> bool:
    """The audit goal (95/95) with check 3 replaced by ``sign * measure >= sign * cut``."""
    accepted = sum(sign * m[key] >= sign * cut for m in f.correct if key in m)
    passed_wrong = sum(sign * m[key] >= sign * cut for m in f.wrong if key in m)
    summary = AuditSummary("", "", "", f.n_correct, accepted, f.n_wrong, f.n_wrong - passed_wrong)
    return summary.meets_goal


def print_features(saved: dict, config: PlusConfig) -> None:
    table: dict[str, _Furniture] = {}
    for (name, mode), steps in saved.items():
        f = table.setdefault(f"{name} ({mode})", _Furniture())
        for s in steps:
            if s.reward_name != "assemblerl-plus" or s.score is None or s.attached is None:
                continue
            f.n_correct += s.correct
            f.n_wrong += not s.correct
            if check_part(s.score, s.attached, s.scale, config).placed_well(s.scale, config):
                (f.correct if s.correct else f.wrong).append(features(s, config))
    keys = list(dict.fromkeys(k for f in table.values() for m in f.correct + f.wrong for k in m))
    for name, f in table.items():
        print(f"{name}: correct vs wrong steps, of those passing checks 1-2")
        for key in keys:
            ok = [m[key] for m in f.correct if key in m]
            bad = [m[key] for m in f.wrong if key in m]
            if not ok or not bad:
                print(f"  {key:10s} correct {len(ok)}, wrong {len(bad)}: nothing to separate")
                continue
            errors, label = best_threshold(ok, bad)
            print(
                f"  {key:10s} correct {min(ok):.4f}-{max(ok):.4f} (n={len(ok)}), "
                f"wrong {min(bad):.4f}-{max(bad):.4f} (n={len(bad)}); "
                f"one threshold misjudges >= {errors} ({label})"
            )
    print("one threshold for all furniture, in place of check 3: most furniture meeting 95/95")
    for key in keys:
        values = np.unique(
            [m[key] for f in table.values() for m in f.correct + f.wrong if key in m]
        )
        best = max(
            (sum(_meets(f, key, cut, sign) for f in table.values()), cut, sign)
            for cut in values
            for sign in (1, -1)
        )
        count, cut, sign = best
        print(
            f"  {key:10s} {count} of {len(table)} with correct {'>=' if sign > 0 else '<='} "
            f"{cut:.3f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("audit", help="pickle of benchmarks/reward_audit.py --save")
    parser.add_argument("--lowest", type=int, default=3, help="lowest gains shown")
    parser.add_argument("--features", action="store_true", help="candidate measures instead")
    args = parser.parse_args()
    with open(args.audit, "rb") as fh:
        saved = pickle.load(fh)
    config = PlusConfig()
    if args.features:
        print_features(saved, config)
        return
    for (name, mode), steps in saved.items():
        rows = [
            (s, check_part(s.score, s.attached, s.scale, config))
            for s in steps
            if s.reward_name == "assemblerl-plus" and s.score is not None and s.attached is not None
        ]
        gains = sorted(round(c.gain_share, 2) for s, c in rows if s.correct)
        print(f"{name} ({mode}): lowest gains of correct steps {gains[: args.lowest]}")
        for s, c in rows:
            if (s.reward > 0) != s.correct:
                kind = "correct rejected" if s.correct else "wrong accepted"
            elif not s.correct and c.placed_well(s.scale, config):
                kind = "wrong rejected by the new-surface share alone"
            else:
                continue
            print(f"  {kind} (depth {s.depth}): {_measures(c, s.scale)}")


if __name__ == "__main__":
    main()
