"""rl-zoo3 trains our env with the shipped hyperparameter file (tiny budget)."""

from __future__ import annotations

import subprocess
import sys
from importlib import resources

import gymnasium as gym
import pytest
import yaml

import assemblerl  # noqa: F401  (registers the ids, as --gym-packages does)


def test_shipped_hyperparameters_name_registered_ids():
    conf = yaml.safe_load(
        resources.files("assemblerl").joinpath("data/rl_zoo3_ppo.yml").read_text()
    )
    assert conf and all(env_id in gym.registry for env_id in conf)
    kwargs = eval(conf["assemblerl/ProcTable-v0"]["policy_kwargs"])  # as rl-zoo3 does
    assert kwargs["features_extractor_class"].__name__ == "AssemblyGCNExtractor"


@pytest.mark.slow
def test_rl_zoo3_trains_on_a_tiny_budget(tmp_path):
    conf = tmp_path / "ppo.yml"
    conf.write_text(
        """assemblerl/ProcTable-v0:
  n_timesteps: 64
  policy: "MultiInputPolicy"
  n_steps: 32
  batch_size: 32
  n_epochs: 1
  env_kwargs: {furniture: "proc_stool_s1", encoder: "descriptor", n_points: 2000}
  policy_kwargs: "__import__('assemblerl.policy', fromlist=['x']).policy_kwargs(hidden=32)"
"""
    )
    cmd = [
        sys.executable,
        "-m",
        "rl_zoo3.train",
        "--algo",
        "ppo",
        "--env",
        "assemblerl/ProcTable-v0",
        "--gym-packages",
        "assemblerl",
        "-conf",
        str(conf),
        "-f",
        str(tmp_path / "logs"),
        "--eval-freq",
        "-1",
        "-n",
        "64",
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=900)
    saved = list((tmp_path / "logs" / "ppo").glob("*/assemblerl-ProcTable-v0.zip"))
    assert len(saved) == 1 and saved[0].stat().st_size > 0
