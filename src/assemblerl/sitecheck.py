"""Do a furniture's labelled sites rebuild its assembled poses?

A file's real sites carry group labels (``leg-table`` joins ``table-leg``). Joining the
parts by them, from the seed, should put every part in its slot; if the site frames are
a little off, the errors add up along the chain of joins and the ground truth (which
judges a part against its slot relative to the seed) may call the file's own assembly
wrong, so that no policy can reach SR_a = 1. This check plays one such assembly: at
every step, among the label-matching joins of a free real site of the assembly to a real
site of a part not yet in it, the one that places the part best (smallest placement error
over tolerance, a correct one first). Greedy, not exhaustive: a furniture it passes can
be assembled correctly by its labels; one it fails may still have a correct label
sequence in another order (the exhaustive ``label`` / ``geometric+label`` counts of
:mod:`assemblerl.complexity` decide that, at a far higher cost).
"""

from __future__ import annotations

from dataclasses import dataclass

from assemblerl.assembly.actions import Action
from assemblerl.assembly.state import AssemblyState
from assemblerl.furniture.model import Furniture
from assemblerl.groundtruth import GroundTruth


@dataclass(frozen=True)
class LabelStep:
    """One join of the label assembly: ``part`` (by ``site``) to ``joined_to`` (by
    ``other_site``), its placement error and tolerance (metres) and whether the ground
    truth calls the step correct."""

    part: str
    site: int
    joined_to: str
    other_site: int
    error: float
    tolerance: float
    correct: bool


@dataclass(frozen=True)
class SiteCheck:
    """The label assembly of a furniture: its steps and the parts no labelled site
    reaches."""

    furniture: str
    steps: tuple[LabelStep, ...]
    unreached: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """Every part placed, every step correct."""
        return not self.unreached and all(step.correct for step in self.steps)

    @property
    def worst(self) -> LabelStep | None:
        """The step with the largest error relative to its tolerance."""
        return max(self.steps, key=lambda s: s.error / s.tolerance, default=None)

    def summary(self) -> str:
        """One line: what the check found."""
        worst = self.worst
        extent = (
            ""
            if worst is None
            else f" (worst: {worst.part}, {1000 * worst.error:.1f} mm of "
            f"{1000 * worst.tolerance:.1f} mm)"
        )
        if self.unreached:
            return (
                f"label check: {len(self.unreached)} part(s) no labelled site reaches from "
                f"the seed: {', '.join(self.unreached)}{extent}"
            )
        wrong = [s.part for s in self.steps if not s.correct]
        if wrong:
            return (
                "label check: joining the labelled sites from the seed places "
                f"{', '.join(wrong)} where the ground truth calls it wrong{extent}"
            )
        return f"label check: the labelled sites place every part within tolerance{extent}"


def check_label_assembly(furniture: Furniture, truth: GroundTruth | None = None) -> SiteCheck:
    """Play the greedy label assembly of ``furniture`` from its seed (see the module
    docstring) and judge every step with ``truth`` (default: the geometric ground truth)."""
    truth = GroundTruth(furniture) if truth is None else truth
    parts = furniture.parts
    state = AssemblyState.initial(furniture)
    steps: list[LabelStep] = []
    while not state.complete:
        candidates = []
        for fixed in state.assembled_parts:
            for k, site in enumerate(parts[fixed].sites):
                if state.site_used[fixed, k] or site.is_fake:
                    continue
                for free in range(furniture.n_parts):
                    if state.in_assembly[free]:
                        continue
                    for m, other in enumerate(parts[free].sites):
                        if not site.label_matches(other):
                            continue
                        i, j, ki, kj = (fixed, free, k, m) if fixed < free else (free, fixed, m, k)
                        after, _ = state.apply(furniture, Action(i, j, ki, kj))
                        rel = after.relative_poses(furniture)[free]
                        error, _ = truth.placement_error(free, rel)
                        tol = truth.tolerance(free)
                        candidates.append((error / tol, error, tol, fixed, k, free, m, after))
        if not candidates:
            break
        candidates.sort(key=lambda c: c[0])  # stable: the first of equal errors
        chosen = next((c for c in candidates if truth.last_step_correct(c[7])), None)
        correct = chosen is not None
        _, error, tol, fixed, k, free, m, state = chosen or candidates[0]
        steps.append(LabelStep(parts[free].name, m, parts[fixed].name, k, error, tol, correct))
    unreached = tuple(parts[p].name for p in range(furniture.n_parts) if not state.in_assembly[p])
    return SiteCheck(furniture.name, tuple(steps), unreached)
