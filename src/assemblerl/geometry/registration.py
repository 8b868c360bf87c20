"""Rigid registration: the public names of the registration modules, in one place.

* :mod:`assemblerl.geometry.icp`: closed-form rigid fit and point-to-point ICP with
  Open3D's semantics (:func:`icp`, :class:`ICPConfig`, :class:`ICPResult`);
* :mod:`assemblerl.geometry.nearest`: exact nearest neighbours of moving points with
  few tree searches (used inside the ICP loop);
* :mod:`assemblerl.geometry.multistart`: the pose-independent search of candidate
  poses (:func:`multi_start`, :class:`TargetIndex`, :func:`candidate_rotations`);
* :mod:`assemblerl.geometry.refine`: coarse-to-fine ICP (:func:`fast_icp`), refinement
  of candidate poses (:func:`refine_starts`) and the whole multi-start registration
  (:func:`robust_register`).
"""

from __future__ import annotations

from assemblerl.geometry.icp import ICPConfig, ICPResult, icp, rigid_fit
from assemblerl.geometry.multistart import (
    MultiStartConfig,
    TargetIndex,
    candidate_rotations,
    multi_start,
)
from assemblerl.geometry.refine import (
    FastICPConfig,
    fast_icp,
    refine_starts,
    robust_register,
    voxel_icp,
)

__all__ = [
    "FastICPConfig",
    "ICPConfig",
    "ICPResult",
    "MultiStartConfig",
    "TargetIndex",
    "candidate_rotations",
    "fast_icp",
    "icp",
    "multi_start",
    "refine_starts",
    "rigid_fit",
    "robust_register",
    "voxel_icp",
]
