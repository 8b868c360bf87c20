"""Gymnasium registration, in one place.

* ``assemblerl/Assembly-v0``: any furniture, ``gymnasium.make("assemblerl/Assembly-v0",
  furniture="lack", reward="assemblerl", library=...)``.
* one short id per paper furniture, e.g. ``assemblerl/Lack-v0``, ``assemblerl/IvarChair-v0``:
  the furniture with its paper preset; the XML folder comes from ``library=`` or the
  ``ASSEMBLERL_LIBRARY`` environment variable.
* ``assemblerl/ProcTable-v0``: the embedded default (procedural, no files needed).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from assemblerl.env.assembly_env import LIBRARY_ENV, AssemblyEnv, ScatterConfig, scatter_poses
from assemblerl.presets import SHORT_NAMES

ENTRY_POINT = "assemblerl.env.assembly_env:AssemblyEnv"
GENERIC_ID = "assemblerl/Assembly-v0"


def _camel(short: str) -> str:
    return "".join(word.capitalize() for word in short.split("_"))


PAPER_IDS: dict[str, str] = {
    f"assemblerl/{_camel(short)}-v0": xml for short, xml in SHORT_NAMES.items()
}
"""Short id -> XML name of the paper's furniture."""


def register_envs() -> None:
    """Register every id (idempotent)."""
    if GENERIC_ID not in registry:
        register(id=GENERIC_ID, entry_point=ENTRY_POINT)
    if "assemblerl/ProcTable-v0" not in registry:
        register(
            id="assemblerl/ProcTable-v0",
            entry_point=ENTRY_POINT,
            kwargs={"furniture": "proc_table_s0"},
        )
    for env_id, xml in PAPER_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=ENTRY_POINT, kwargs={"furniture": xml})


register_envs()

__all__ = [
    "GENERIC_ID",
    "LIBRARY_ENV",
    "PAPER_IDS",
    "AssemblyEnv",
    "ScatterConfig",
    "register_envs",
    "scatter_poses",
]
