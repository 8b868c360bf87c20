"""The measures behind ``assemblerl-plus``'s decisions on a saved reward audit.

For every furniture of a pickle written by ``benchmarks/reward_audit.py --save``: the
smallest new-surface shares (``gain``) of the correct steps, and the measures of every
step the reward misjudged (a correct step rejected, a wrong one accepted) or rejected by
the new-surface share alone, as fractions of the furniture's size where they are
lengths. This is how the constants of :class:`~assemblerl.reward.plus.PlusConfig` are
checked against the audit.

Run: ``python benchmarks/reward_audit.py --registration robust --rewards assemblerl-plus
--save audit.pkl && python benchmarks/plus_checks.py audit.pkl``
"""

from __future__ import annotations

import argparse
import pickle

from assemblerl.reward.plus import PartCheck, PlusConfig, check_part


def _measures(c: PartCheck, scale: float) -> str:
    return (
        f"median {c.median / scale:.4f} D, far {c.far_share:.3f}, "
        f"earlier far {c.worst_earlier_far_share:.3f}, gain {c.gain_share:.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("audit", help="pickle of benchmarks/reward_audit.py --save")
    parser.add_argument("--lowest", type=int, default=3, help="lowest gains shown")
    args = parser.parse_args()
    with open(args.audit, "rb") as fh:
        saved = pickle.load(fh)
    config = PlusConfig()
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
