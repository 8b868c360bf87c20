"""Gymnasium ids of assemblerl, registered in one place (light: no torch import).

``import assemblerl`` registers them, so ``gymnasium.make("assemblerl/Lack-v0", ...)``
and ``python -m rl_zoo3.train --gym-packages assemblerl`` work.

* ``assemblerl/Assembly-v0``: any furniture, ``gymnasium.make("assemblerl/Assembly-v0",
  furniture="lack", reward="assemblerl", library=...)``.
* one short id per paper furniture, e.g. ``assemblerl/Lack-v0``, ``assemblerl/IvarChair-v0``:
  the furniture with its paper preset; the XML folder comes from ``library=`` or the
  ``ASSEMBLERL_LIBRARY`` environment variable.
* ``assemblerl/ProcTable-v0``: the embedded default (procedural, no files needed).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from assemblerl.presets import SHORT_NAMES

ENTRY_POINT = "assemblerl.env.assembly_env:AssemblyEnv"
GENERIC_ID = "assemblerl/Assembly-v0"
DEFAULT_ID = "assemblerl/ProcTable-v0"


def _camel(short: str) -> str:
    return "".join(word.capitalize() for word in short.split("_"))


PAPER_IDS: dict[str, str] = {f"assemblerl/{_camel(s)}-v0": xml for s, xml in SHORT_NAMES.items()}
"""Short id -> XML name of the paper's furniture."""


def register_envs() -> None:
    """Register every id (idempotent)."""
    ids = {GENERIC_ID: {}, DEFAULT_ID: {"furniture": "proc_table_s0"}}
    ids.update({env_id: {"furniture": xml} for env_id, xml in PAPER_IDS.items()})
    for env_id, kwargs in ids.items():
        if env_id not in registry:
            register(id=env_id, entry_point=ENTRY_POINT, kwargs=kwargs)


register_envs()
