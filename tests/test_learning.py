"""Issue 4's goal as a regression test: MaskablePPO with ``assemblerl-plus`` solves Lack
with the settings of the README's "Lack within 60 s". It counts steps, not seconds
(timing goals live in ``benchmarks/``); the README's run of seed 0 solved it at step 768.
A change to the reward, the registration or the features that breaks this needs the
README's learning section measured again."""

from __future__ import annotations

import json

import pytest

from assemblerl.training import SUMMARY_FILE, TrainConfig, train
from conftest import PAPER, needs_shared

LACK_60S = dict(
    furniture="lack",
    reward="assemblerl-plus",
    steps=2048,
    seed=0,
    masked=True,
    stop_when_solved=True,
    n_points=3000,
    learning_rate=1e-3,
    n_steps=64,
    eval_every=64,
)


@pytest.mark.slow
@needs_shared
def test_lack_is_solved_with_the_readme_settings(tmp_path):
    run = train(TrainConfig(library=str(PAPER), **LACK_60S), out=tmp_path, progress_bar=False)
    summary = json.loads((run / SUMMARY_FILE).read_text())
    assert summary["first_solved_step"] is not None, summary["last_evaluation"]
    assert summary["first_solved_step"] <= LACK_60S["steps"]
    assert summary["last_evaluation"]["sr_a"] == 1.0
