"""The Gymnasium environment; its ids are registered by :mod:`assemblerl.registration`."""

from assemblerl.env.assembly_env import LIBRARY_ENV, AssemblyEnv, ScatterConfig, scatter_poses
from assemblerl.registration import DEFAULT_ID, GENERIC_ID, PAPER_IDS, register_envs

__all__ = [
    "DEFAULT_ID",
    "GENERIC_ID",
    "LIBRARY_ENV",
    "PAPER_IDS",
    "AssemblyEnv",
    "ScatterConfig",
    "register_envs",
    "scatter_poses",
]
