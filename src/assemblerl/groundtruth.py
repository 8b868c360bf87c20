"""Ground truth of an assembly, for evaluation and the strong-supervision baselines only.

The learner never sees any of this. Two notions:

- **label** correctness, from the IKEA site names: a connection is label-correct when both
  sites are real and their group pairs are each other's reverse (``table-leg`` with
  ``leg-table``); this is the rule of the official AssembleRL supervised baseline;
- **geometric** correctness (what SR_con and SR_a use): an attached part is correct when,
  relative to the seed, it lies where an equivalent part lies in the target. "Equivalent"
  means the same shape within tolerance (identical legs are interchangeable, and because
  placements are compared as surfaces, a symmetric part may sit flipped); the seed's own
  symmetries give equally valid targets (a table top turned over is the same table top).

Placements are compared with the symmetric mean surface distance of
:func:`assemblerl.furniture.shape.cloud_distance`, accepted below
``GroundTruthConfig.placement`` times the part's bounding-box diagonal. The tolerance is
needed because paired sites of the IKEA XMLs do not coincide exactly in the assembled pose
(0 to 23 mm apart), so a correct sequence joined by site frames builds a furniture
slightly off its target; it still rejects a part attached at a wrong site.

Each part is judged on its own (its seed symmetry and its target slot are chosen per
part, slots are not shared): this is what makes the paper's count for Lack, 9216 correct
sequences, come out (see the README's Table I section for what that implies).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from assemblerl.assembly.state import AssemblyState, Connection
from assemblerl.furniture.model import Furniture
from assemblerl.furniture.shape import (
    PartCloud,
    ShapeTolerance,
    cloud_distance,
    self_symmetries,
    shape_classes,
)


@dataclass(frozen=True)
class GroundTruthConfig:
    """Tolerances of the geometric ground truth (fractions of a part's bbox diagonal).

    :param placement: a part is placed correctly when its mean surface distance to an
        equivalent target slot is below this fraction of its diagonal.
    :param cap: per-point distances are truncated at this fraction of the diagonal.
    :param shape: tolerances of shape equivalence and symmetry detection.
    """

    placement: float = 0.037
    cap: float = 0.25
    shape: ShapeTolerance = field(default_factory=ShapeTolerance)


@dataclass(frozen=True)
class PartVerdict:
    """Verdict on one attached part: correct or not, the slot it matched and its error."""

    part: int
    correct: bool
    slot: int
    error: float


class GroundTruth:
    """Geometric and label ground truth of one furniture (precomputes shapes once).

    :param furniture: the furniture.
    :param config: tolerances.
    """

    def __init__(self, furniture: Furniture, config: GroundTruthConfig | None = None) -> None:
        self.furniture = furniture
        self.config = config or GroundTruthConfig()
        tol = self.config.shape
        self.clouds = [PartCloud.of(p.mesh, tol, seed=i) for i, p in enumerate(furniture.parts)]
        self.classes = shape_classes(self.clouds, tol.equivalence)
        seed_cloud = self.clouds[furniture.seed]
        self.seed_symmetries = self_symmetries(seed_cloud, tol.symmetry * seed_cloud.diagonal)
        self._memo: dict[tuple, tuple[float, int]] = {}
        self._targets = furniture.target_poses()
        t_seed_inv = np.linalg.inv(self._targets[furniture.seed])
        # target poses of every part relative to the seed, one set per seed symmetry
        self._relative_targets = np.stack(
            [np.stack([g @ t_seed_inv @ t for t in self._targets]) for g in self.seed_symmetries]
        )

    def candidate_slots(self, part: int) -> list[int]:
        """Parts whose target slot ``part`` may fill (same shape, not the seed)."""
        seed = self.furniture.seed
        return [q for q, c in enumerate(self.classes) if c == self.classes[part] and q != seed]

    def placement_error(self, part: int, relative_pose: np.ndarray) -> tuple[float, int]:
        """Smallest surface distance of ``part`` at ``relative_pose`` (its pose relative to
        the seed) to any equivalent target slot under any seed symmetry, and that slot.
        Memoised on (part, pose rounded to 1e-6): exhaustive counting asks again and again."""
        key = (part, np.round(relative_pose, 6).tobytes())
        hit = self._memo.get(key)
        if hit is None:
            hit = self._memo[key] = self._placement_error(part, relative_pose)
        return hit

    def _placement_error(self, part: int, relative_pose: np.ndarray) -> tuple[float, int]:
        best, slot = np.inf, -1
        cloud = self.clouds[part]
        cap = self.config.cap * cloud.diagonal
        for q in self.candidate_slots(part):
            for rel_targets in self._relative_targets:
                err = cloud_distance(cloud, relative_pose, self.clouds[q], rel_targets[q], cap)
                if err < best:
                    best, slot = err, q
        return float(best), slot

    def tolerance(self, part: int) -> float:
        return self.config.placement * self.clouds[part].diagonal

    def judge_part(
        self, state: AssemblyState, part: int, earlier: list[int] | None = None
    ) -> PartVerdict:
        """Verdict on one attached part of ``state``: placed where an equivalent target part
        lies, and not on top of one of the ``earlier`` attached parts (two parts cannot
        fill one slot; e.g. a leg joined to an identical leg by the same site coincides
        with it)."""
        seed_pose = state.poses[state.seed]
        relative = np.linalg.solve(seed_pose, state.poses[part])
        err, slot = self.placement_error(part, relative)
        correct = err <= self.tolerance(part)
        for other in earlier or ():
            if correct and self.classes[other] == self.classes[part]:
                overlap = cloud_distance(
                    self.clouds[part],
                    state.poses[part],
                    self.clouds[other],
                    state.poses[other],
                    self.config.cap * self.clouds[part].diagonal,
                )
                correct = overlap > self.tolerance(part)
        return PartVerdict(part, bool(correct), slot, err)

    def judge(self, state: AssemblyState) -> list[PartVerdict]:
        """Verdicts on every attached part except the seed, in attachment order."""
        order = [c.free for c in state.connections]
        return [self.judge_part(state, p, order[:n]) for n, p in enumerate(order)]

    def last_step_correct(self, state: AssemblyState) -> bool:
        """Whether the part attached last is correct given the parts attached before it."""
        if not state.connections:
            return False
        order = [c.free for c in state.connections]
        return self.judge_part(state, order[-1], order[:-1]).correct

    def label_correct(self, connection: Connection) -> bool:
        parts = self.furniture.parts
        return (
            parts[connection.fixed]
            .sites[connection.site_fixed]
            .label_matches(parts[connection.free].sites[connection.site_free])
        )

    def evaluate(self, state: AssemblyState) -> Evaluation:
        """SR_con and SR_a of ``state`` by geometry, and the same by labels beside it."""
        verdicts = self.judge(state)
        n_needed = self.furniture.n_parts - 1
        n_geo = sum(v.correct for v in verdicts)
        n_label = sum(self.label_correct(c) for c in state.connections)
        return Evaluation(
            n_connections=n_needed,
            correct=n_geo,
            label_correct=n_label,
            verdicts=tuple(verdicts),
        )


@dataclass(frozen=True)
class Evaluation:
    """Success of one assembly. ``sr_con = correct / (N - 1)``, ``sr_a = sr_con == 1``."""

    n_connections: int
    correct: int
    label_correct: int
    verdicts: tuple[PartVerdict, ...] = ()

    @property
    def sr_con(self) -> float:
        return self.correct / self.n_connections

    @property
    def sr_a(self) -> bool:
        return self.correct == self.n_connections

    @property
    def label_sr_con(self) -> float:
        return self.label_correct / self.n_connections

    @property
    def label_sr_a(self) -> bool:
        return self.label_correct == self.n_connections
