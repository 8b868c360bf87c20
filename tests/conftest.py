"""Shared fixtures: the furniture folders in ../shared (tests that need them skip cleanly
on a machine without them, never silently pass)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "furniture"
PAPER = SHARED / "assemblerl"
IKEA = SHARED / "ikea"
PAPER_NAMES = [
    "chair_agne_0007",
    "chair_bernhard_0146",
    "chair_bertil_0148",
    "chair_ivar_0668",
    "desk_mikael_1064",
    "shelf_ivar_0678",
    "shelf_liden_0922",
    "swivel_chair_0700",
    "table_klubbo_0743",
    "table_lack_0825",
    "tvunit_0406",
]

needs_shared = pytest.mark.skipif(not PAPER.is_dir(), reason="../shared/furniture not present")


@pytest.fixture(scope="session", autouse=True)
def _sb3_logs_in_tmp(tmp_path_factory):
    """Stable-baselines3 models learning without a configured logger make a folder
    ``SB3-<date>`` under the system's temporary directory and leave it there; with
    ``SB3_LOGDIR`` set they use that folder instead, here one that pytest cleans up."""
    previous = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))
    yield
    if previous is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = previous


@pytest.fixture(scope="session")
def lack():
    from assemblerl.furniture.mjcf import load_mjcf

    if not PAPER.is_dir():
        pytest.skip("../shared/furniture not present")
    return load_mjcf(PAPER / "table_lack_0825.xml")


def _sigint_as(handler):
    original = signal.signal(signal.SIGINT, handler)
    yield
    signal.signal(signal.SIGINT, original)


@pytest.fixture
def python_sigint():
    """Ctrl-C handled as Python's own (KeyboardInterrupt) during the test, whatever the
    suite started with: pytest run in the background of a script starts with Ctrl-C
    ignored, and Python then installs no handler. Put back after."""
    yield from _sigint_as(signal.default_int_handler)


@pytest.fixture
def ignored_sigint():
    """Ctrl-C ignored during the test, as in a process started with ``nohup CMD &``."""
    yield from _sigint_as(signal.SIG_IGN)


@pytest.fixture
def importable(monkeypatch):
    """``importable(folder, ..., modules=(name, ...))`` makes the folders importable here
    and in child processes (sys.path and PYTHONPATH, for a grid's spawned workers).
    Afterwards the reward and encoder registries are as they were, and the named modules
    are unloaded (importing a plugin registers its rewards; other modules stay loaded)."""
    import sys

    from assemblerl.features.encoders import ENCODERS
    from assemblerl.reward import REWARDS

    registered, encoders, loaded = dict(REWARDS), dict(ENCODERS), []

    def add(*folders: Path, modules: tuple[str, ...] = ()) -> None:
        path = [*map(str, folders), *os.environ.get("PYTHONPATH", "").split(os.pathsep)]
        monkeypatch.setenv("PYTHONPATH", os.pathsep.join(path).rstrip(os.pathsep))
        for folder in reversed(folders):
            monkeypatch.syspath_prepend(str(folder))
        loaded.extend(modules)

    yield add
    REWARDS.clear()
    REWARDS.update(registered)
    ENCODERS.clear()
    ENCODERS.update(encoders)
    for name in loaded:
        sys.modules.pop(name, None)
