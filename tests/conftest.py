"""Shared fixtures: the furniture folders in ../shared (tests that need them skip cleanly
on a machine without them, never silently pass)."""

from __future__ import annotations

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


@pytest.fixture(scope="session")
def lack():
    from assemblerl.furniture.mjcf import load_mjcf

    if not PAPER.is_dir():
        pytest.skip("../shared/furniture not present")
    return load_mjcf(PAPER / "table_lack_0825.xml")
