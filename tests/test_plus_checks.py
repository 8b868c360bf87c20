"""The candidate-measure analysis of ``benchmarks/plus_checks.py --features`` on
constructed clouds: numbers it must give, so its verdicts on the audit can be trusted."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from assemblerl.audit import AuditStep
from assemblerl.geometry.measures import Measures
from assemblerl.reward.plus import PlusConfig
from assemblerl.reward.scoring import Score

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "plus_checks.py"


@pytest.fixture(scope="module")
def plus_checks():
    spec = importlib.util.spec_from_file_location("plus_checks", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _board(x0: float, n: int = 400) -> np.ndarray:
    """n points on a 0.2 m x 0.2 m square at height 0, starting at x = x0."""
    u, v = np.meshgrid(np.linspace(0, 0.2, 20), np.linspace(0, 0.2, n // 20))
    return np.column_stack([x0 + u.ravel(), v.ravel(), np.zeros(u.size)])


def _step(
    first: np.ndarray,
    second: np.ndarray,
    target: np.ndarray,
    correct: bool,
    area_share: float | None = None,
) -> AuditStep:
    points = np.vstack([first, second]).astype(np.float32)
    labels = np.repeat([0, 1], [len(first), len(second)]).astype(np.int16)
    dist = np.zeros(len(points), dtype=np.float32)
    measures = Measures(0.0, 0, 0.0, 0.0, len(points), len(target))
    score = Score(measures, np.eye(4), dist, labels, 0, points=points, target=target)
    return AuditStep("assemblerl-plus", 0, 1, correct, 5.0, 0.0, 0, score, None, 1, 1.0, area_share)


def test_features_of_a_new_board_and_of_a_duplicate(plus_checks):
    left, right = _board(0.0), _board(1.0)
    target = np.vstack([left, right])
    config = PlusConfig()
    new = plus_checks.features(_step(left, right, target, True), config)
    # the second board explains the right half of the target alone, exactly
    assert all(new[f"gain@{c}"] == 1.0 for c in plus_checks.GAIN_COVERS)
    assert new["nearest"] == 1.0 and new["dratio"] < 1e-4  # float32 points
    assert new["mratio"] == 0.0  # the score's distances are all 0
    dup = plus_checks.features(_step(left, left.copy(), target, False), config)
    # a board on top of the first explains nothing new and brings no target point closer
    assert all(dup[f"gain@{c}"] == 0.0 for c in plus_checks.GAIN_COVERS)
    assert dup["dratio"] == pytest.approx(1.0)


def test_count_is_a_share_of_the_parts_own_size(plus_checks):
    left, right = _board(0.0), _board(1.0)
    target = np.vstack([left, right])
    config = PlusConfig()
    # the second board is half the furniture's surface: P^T has 400 points on it, and
    # it alone explains all 400
    new = plus_checks.features(_step(left, right, target, True, area_share=0.5), config)
    assert new["count"] == 1.0
    # the same board judged as if it were a fifth of the surface explains 2.5 times the
    # points such a part would have
    small = plus_checks.features(_step(left, right, target, True, area_share=0.2), config)
    assert small["count"] == pytest.approx(2.5)
    dup = plus_checks.features(_step(left, left.copy(), target, False, area_share=0.5), config)
    assert dup["count"] == 0.0
    # audits saved without areas skip the measure
    assert "count" not in plus_checks.features(_step(left, right, target, True), config)


def test_refined_median_undoes_a_small_offset_only(plus_checks):
    left, right = _board(0.0), _board(1.0)
    target = np.vstack([left, right])
    config = PlusConfig()  # D = 1 m here: pairs within 3 cm take part in the refinement
    lifted = right + np.array([0.004, 0.003, 0.005])  # a correct part the site frames left 7 mm off
    near = plus_checks.features(_step(left, lifted, target, True), config)
    assert near["refined"] < 1e-4  # back on its target (float32 points)
    # a board 25 cm away on the far side of the gap: no target point within the far
    # distance of most of it, so the refinement cannot bring it onto the target
    moved = right - np.array([0.25, 0.0, 0.0])
    away = plus_checks.features(_step(left, moved, target, False), config)
    assert away["refined"] > 0.1


def test_best_threshold(plus_checks):
    assert plus_checks.best_threshold([0.9, 0.8], [0.1, 0.2]) == (0, "correct >=")
    assert plus_checks.best_threshold([0.1, 0.2], [0.9, 0.8]) == (0, "correct <=")
    assert plus_checks.best_threshold([0.9, 0.5], [0.1, 0.6]) == (1, "correct >=")


def test_meets_counts_steps_rejected_by_checks_1_and_2(plus_checks):
    # 20 correct steps all passing checks 1-2; 20 wrong, 18 of them rejected by checks 1-2
    f = plus_checks._Furniture(
        correct=[{"m": 1.0}] * 19 + [{"m": 0.0}],
        wrong=[{"m": 1.0}, {"m": 0.0}],
        n_correct=20,
        n_wrong=20,
    )
    assert plus_checks._meets(f, "m", 0.5, 1)  # 19/20 accepted, 19/20 rejected
    assert not plus_checks._meets(f, "m", 0.0, 1)  # 20/20 accepted, 18/20 rejected
