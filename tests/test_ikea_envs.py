"""Every furniture of the original IKEA folder (``../shared/furniture/ikea``) runs as an
environment: users point the package at any folder of IKEA-format XMLs."""

from __future__ import annotations

import numpy as np
import pytest

from assemblerl.env.assembly_env import AssemblyEnv
from conftest import IKEA, needs_shared

NAMES = sorted(p.stem for p in IKEA.glob("*.xml")) if IKEA.is_dir() else []
SITES = 10  # more than any IKEA part has (Billy: 9), so one setting loads them all


@pytest.mark.slow
@needs_shared
@pytest.mark.parametrize("name", NAMES)
def test_ikea_furniture_runs_as_an_environment(name):
    env = AssemblyEnv(name, reward="assemblerl-plus", library=str(IKEA), sites_per_part=SITES)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    for _ in range(2):
        valid = np.flatnonzero(env.action_masks())
        assert len(valid) > 0  # the seed always has free sites to attach to
        obs, reward, terminated, truncated, info = env.step(int(rng.choice(valid)))
        assert env.observation_space.contains(obs)
        assert reward in (5.0, -5.0)  # plus judges every valid attaching step
        assert np.isfinite(info["incompleteness"]) and info["incorrectness"] >= 0
        assert info["correct"] in (True, False)
        if terminated or truncated:
            break
