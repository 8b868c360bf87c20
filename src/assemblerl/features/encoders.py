"""Pluggable part encoders: point cloud of each part -> 256-d node feature.

Input clouds are part clouds in the part's own frame, one (n_i, 3) array per part, any
units. :class:`PointNet2Encoder` normalises each cloud the way PyG's ModelNet training
data are normalised before it reaches the network (see ``normalize``), so the features
do not depend on the absolute size or position of a part; :class:`DescriptorEncoder`
works on the raw cloud (its histograms are scale-free, a few scalars carry the size).

``make_encoder("pointnet2", weights=...)`` / ``make_encoder("descriptor")`` build them by
name; ``weights="default"`` is the PointNet++ pretrained by this package
(:func:`default_weights_path`).
"""

from __future__ import annotations

import hashlib
import importlib.resources
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from assemblerl.features.descriptors import DESCRIPTOR_DIM, as_point_cloud, part_descriptor
from assemblerl.features.pointnet2 import PointNet2, load_encoder_weights
from assemblerl.plugins import lookup_spec

__all__ = [
    "DEFAULT_WEIGHTS",
    "ENCODERS",
    "NORMALIZATIONS",
    "DescriptorEncoder",
    "PartEncoder",
    "PointNet2Encoder",
    "check_normalization",
    "default_weights_path",
    "encoder_factory",
    "make_encoder",
    "normalize_cloud",
]

FEATURE_DIM = 256
NORMALIZATIONS = ("cube", "sphere", "none")
DEFAULT_WEIGHTS = "default"
"""``PointNet2Encoder(weights=DEFAULT_WEIGHTS)`` loads :func:`default_weights_path`."""


def default_weights_path() -> Path:
    """The PointNet++ weights shipped in the package, ``assemblerl/data/pointnet2_assemblerl.pt``.

    Pretrained on generated shapes by :func:`assemblerl.features.pretrain.pretrain`; the
    JSON file next to it records the command, the settings and the accuracies.
    """
    return Path(str(importlib.resources.files("assemblerl") / "data" / "pointnet2_assemblerl.pt"))


@runtime_checkable
class PartEncoder(Protocol):
    """Maps a list of part point clouds to a (P, feature_dim) float32 feature matrix."""

    name: str
    feature_dim: int = FEATURE_DIM

    def encode(self, points_list: Sequence[np.ndarray]) -> np.ndarray:
        """(P, feature_dim) float32, row i the feature of ``points_list[i]`` ((n_i, 3))."""
        ...


def check_normalization(mode: str) -> None:
    """ValueError naming ``mode`` unless it is one of :data:`NORMALIZATIONS`."""
    if mode not in NORMALIZATIONS:
        raise ValueError(f"unknown normalization {mode!r}; valid: {', '.join(NORMALIZATIONS)}")


def normalize_cloud(points: np.ndarray, mode: str = "cube") -> np.ndarray:
    """Centre a cloud on its centroid and rescale it.

    * ``"cube"``: divide by the largest absolute coordinate (times 0.999999), i.e. PyG's
      ``T.NormalizeScale`` used by the ModelNet training of the pointnet2 example; the
      cloud then fits in [-1, 1]^3.
    * ``"sphere"``: divide by the largest distance to the centroid (unit ball).
    * ``"none"``: return the cloud unchanged.

    A cloud of coincident points is only centred. NormalizeScale centres on the mean of
    the mesh *vertices*; only points are available here, so the mean of the points (an
    area-weighted centroid for surface samples) is used.
    """
    check_normalization(mode)
    if mode == "none":
        return points
    q = points - points.mean(axis=0)
    scale = float(np.abs(q).max()) if mode == "cube" else float(np.linalg.norm(q, axis=1).max())
    if scale <= 1e-12:
        return q
    return q * ((1.0 / scale) * (0.999999 if mode == "cube" else 1.0))


class PointNet2Encoder:
    """PointNet++ (PyG example) features: the 256-d layer of :meth:`PointNet2.embed`.

    :param weights: a state-dict file (see :func:`load_encoder_weights`), ``"default"``
        for the weights shipped with the package (:func:`default_weights_path`), or None
        for a fixed random initialisation drawn under ``torch.manual_seed(seed)`` (the
        global torch RNG is left untouched). ``pretrained`` tells which.
    :param n_points: points per part fed to the network. Clouds with more points are
        subsampled without replacement, clouds with fewer are padded by repeating
        randomly chosen points (duplicates do not change FPS centres or max pooling
        much); both use ``numpy.random.default_rng(seed)`` afresh for each cloud, so a
        part's cloud does not depend on the other parts. None: use clouds as given.
    :param seed: seed of the random init and of the resampling.
    :param normalize: ``"cube"`` (default, PyG NormalizeScale as in ModelNet training),
        ``"sphere"`` or ``"none"``; see :func:`normalize_cloud`. ``"none"`` with
        world-frame clouds reproduces the official AssembleRL feature pipeline.
    :param relu: take the 256-d layer after its ReLU instead of before.
    :param batch_size: parts per forward pass. A pass of one part alone (``batch_size=1``,
        or a last chunk of one) gives the head's linear layers one row, for which BLAS
        takes another path: its feature can differ from the same part's in a larger pass
        in the last bits, so the repr (the feature cache's key) names ``batch_size``.
    :param num_threads: torch intra-op threads while encoding (restored afterwards), or
        None to keep the process setting. Default 1: on a 2-core machine whose cores are
        busy with other work (RL rollout workers, tests), 2 threads measured 3-4x *slower*
        than 1 (0.75 s vs 2.6-3.2 s for 11 parts x 1024 points).

    The model runs in eval mode under ``torch.no_grad`` (BatchNorm uses running stats,
    dropout is off), so encoding is deterministic.
    """

    name = "pointnet2"
    feature_dim = FEATURE_DIM

    def __init__(
        self,
        weights: str | os.PathLike[str] | None = None,
        n_points: int | None = 1024,
        seed: int = 0,
        normalize: str = "cube",
        relu: bool = False,
        batch_size: int = 64,
        num_threads: int | None = 1,
    ) -> None:
        if n_points is not None and n_points < 1:
            raise ValueError(f"n_points must be >= 1 or None, got {n_points}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        check_normalization(normalize)
        self.n_points = n_points
        self.seed = seed
        self.normalize = normalize
        self.relu = relu
        self.batch_size = batch_size
        if num_threads is not None and num_threads < 1:
            raise ValueError(f"num_threads must be >= 1 or None, got {num_threads}")
        self.num_threads = num_threads
        if isinstance(weights, str) and weights == DEFAULT_WEIGHTS:
            weights = default_weights_path()
        self.weights: Path | None = None if weights is None else Path(weights)
        if self.weights is not None:
            model = load_encoder_weights(self.weights)
            self.pretrained = True
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                model = PointNet2()
            self.pretrained = False
        model.eval()
        for p in model.parameters():
            p.requires_grad_(False)
        self.model = model
        self.digest = _model_digest(model)
        """blake2b of the model's parameters and buffers: its weights, whatever their file
        holds now (part_features caches by the repr, which carries it)."""

    def __repr__(self) -> str:
        # every setting that changes a feature: part_features caches by this repr
        src = str(self.weights) if self.pretrained else "random init"
        return (
            f"PointNet2Encoder({src}, digest={self.digest}, n_points={self.n_points}, "
            f"seed={self.seed}, normalize={self.normalize!r}, relu={self.relu}, "
            f"batch_size={self.batch_size})"
        )

    def prepare(self, points: np.ndarray, index: int | None = None) -> np.ndarray:
        """The (n_points, 3) float32 cloud actually fed to the network."""
        p = normalize_cloud(as_point_cloud(points, index), self.normalize)
        n, m = p.shape[0], self.n_points
        if m is not None and n != m:
            rng = np.random.default_rng(self.seed)
            if n > m:
                p = p[np.sort(rng.choice(n, size=m, replace=False))]
            else:
                p = np.concatenate([p, p[rng.choice(n, size=m - n, replace=True)]])
        return np.ascontiguousarray(p, dtype=np.float32)

    def encode(self, points_list: Sequence[np.ndarray]) -> np.ndarray:
        clouds = [self.prepare(p, i) for i, p in enumerate(points_list)]
        if not clouds:
            return np.zeros((0, self.feature_dim), dtype=np.float32)
        out = []
        threads = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            with torch.no_grad():
                for start in range(0, len(clouds), self.batch_size):
                    chunk = clouds[start : start + self.batch_size]
                    sizes = torch.tensor([c.shape[0] for c in chunk])
                    pos = torch.from_numpy(np.concatenate(chunk))
                    batch = torch.repeat_interleave(torch.arange(len(chunk)), sizes)
                    out.append(self.model.embed(pos, batch, relu=self.relu))
        finally:
            if self.num_threads is not None:
                torch.set_num_threads(threads)
        return torch.cat(out).numpy().astype(np.float32, copy=False)


def _model_digest(model: torch.nn.Module) -> str:
    h = hashlib.blake2b(digest_size=8)
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class DescriptorEncoder:
    """Hand-crafted 256-d shape descriptor (:func:`part_descriptor`), for ablations."""

    name = "descriptor"
    feature_dim = DESCRIPTOR_DIM

    def __init__(self, n_pairs: int = 16384, seed: int = 0) -> None:
        self.n_pairs = n_pairs
        self.seed = seed

    def __repr__(self) -> str:
        return f"DescriptorEncoder(n_pairs={self.n_pairs}, seed={self.seed})"

    def encode(self, points_list: Sequence[np.ndarray]) -> np.ndarray:
        rows = [
            part_descriptor(as_point_cloud(p, i), n_pairs=self.n_pairs, seed=self.seed)
            for i, p in enumerate(points_list)
        ]
        if not rows:
            return np.zeros((0, self.feature_dim), dtype=np.float32)
        return np.stack(rows).astype(np.float32, copy=False)


ENCODERS: dict[str, Callable[..., PartEncoder]] = {
    "pointnet2": PointNet2Encoder,
    "descriptor": DescriptorEncoder,
}


def encoder_factory(spec: str) -> Callable[..., PartEncoder]:
    """The registered encoder ``spec`` names; :class:`ArgumentError` lists the valid names.

    ``spec`` is a key of :data:`ENCODERS`, or ``MODULE:NAME``: ``MODULE`` is imported
    first and adds ``NAME`` to :data:`ENCODERS` (a factory of :class:`PartEncoder`
    taking no arguments; see :mod:`assemblerl.plugins`)."""
    return lookup_spec(spec, "part encoder", ENCODERS)


def make_encoder(name: str, **kwargs: object) -> PartEncoder:
    """Build a registered encoder by name (or ``MODULE:NAME``, see :func:`encoder_factory`),
    passing ``kwargs`` to its constructor."""
    return encoder_factory(name)(**kwargs)
