"""A part encoder of one's own, named ``my_encoders:extents`` (with this folder on
``PYTHONPATH``)::

    PYTHONPATH=examples assemblerl train --encoder my_encoders:extents --masked
    env = AssemblyEnv("proc_table_s0", encoder="my_encoders:extents")

Importing the module adds the factory to ``ENCODERS``; the env calls it with no
arguments and asks the encoder for a (P, 256) feature matrix.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from assemblerl.features import ENCODERS


class ExtentsEncoder:
    """The sorted extents of a part's cloud along its principal axes, and the share of
    its points in each of ``bins`` shells around its centroid, zero-padded to 256."""

    name = "extents"
    feature_dim = 256

    def __init__(self, bins: int = 16) -> None:
        self.bins = bins

    def __repr__(self) -> str:  # names every setting: the env caches features by it
        return f"ExtentsEncoder(bins={self.bins})"

    def encode(self, points_list: Sequence[np.ndarray]) -> np.ndarray:
        out = np.zeros((len(points_list), self.feature_dim), dtype=np.float32)
        for row, points in zip(out, points_list, strict=True):
            centred = np.asarray(points, dtype=np.float64) - np.mean(points, axis=0)
            axes = np.linalg.svd(centred, full_matrices=False)[2]
            extents = np.sort(np.ptp(centred @ axes.T, axis=0))[::-1]
            radius = np.linalg.norm(centred, axis=1)
            shells = np.histogram(radius / max(radius.max(), 1e-12), self.bins, (0.0, 1.0))[0]
            row[:3] = extents
            row[3 : 3 + self.bins] = shells / len(points)
        return out


ENCODERS["extents"] = ExtentsEncoder
