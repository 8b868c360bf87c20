"""PointNet++ classifier of PyG's ``examples/pointnet2_classification.py``, CPU-only.

The network, its attribute names and its state-dict keys are those of the PyG example,
with the hand-written :func:`~assemblerl.features.ops.fps` / :func:`~.ops.radius` in place
of torch_cluster's. Two generations of that example exist and both are supported through
``PointNet2(layout=...)``; :func:`load_encoder_weights` detects the layout from the keys:

``layout="mlp"`` (the current example, default)
    ``SAModule(0.5, 0.2, MLP([3, 64, 64, 128]))``, ``SAModule(0.25, 0.4, MLP([131, 128,
    128, 256]))``, ``GlobalSAModule(MLP([259, 256, 512, 1024]))`` and the head
    ``mlp = MLP([1024, 512, 256, C], dropout=0.5, norm=None)``, all
    ``torch_geometric.nn.MLP`` (Linear -> BatchNorm -> ReLU per hidden layer, plain last
    Linear). Keys: ``sa1_module.conv.local_nn.lins.0.weight``,
    ``sa1_module.conv.local_nn.norms.0.module.running_mean``, ..., ``mlp.lins.2.bias``.
    Files from older PyG releases whose ``MLP`` held bare ``BatchNorm1d`` norms (keys
    ``...norms.0.weight``) are remapped on load.

``layout="legacy"`` (the example as it was in PyG 1.x / early 2.0)
    This is the version the official AssembleRL code copies in
    ``assembly_learning/utils/pointnet2.py``, so its ``pointnet2.pt`` has this layout.
    Local MLPs are ``Seq(Seq(Linear, ReLU, BatchNorm1d), ...)`` (BN after ReLU, on every
    layer including the last) and the head is ``lin1``/``lin2``/``lin3``. Keys:
    ``sa1_module.conv.local_nn.0.0.weight``, ``...0.2.running_mean``, ``lin1.weight``, ...

:meth:`PointNet2.embed` returns the 256-d layer: the output of the head's *second Linear*
(1024 -> 512 -> 256) **before** its ReLU, dropout being inactive in eval mode. This is
exactly the feature of AssembleRL's ``Pointnet2FE`` (``lin2(relu(lin1(x)))``);
``embed(..., relu=True)`` gives the post-ReLU activation instead (what ``MLP(...,
return_emb=True)`` would return in eval mode).

:meth:`PointNet2.forward` returns raw logits (the example returns ``log_softmax`` of them).

Sampling uses a deterministic FPS start (first point of each example); torch_cluster's
default, used by the example, is a random start, so features of the original were slightly
stochastic.
"""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MLP, PointNetConv, global_max_pool
from torch_geometric.utils import scatter

from assemblerl.errors import AssemblerlError
from assemblerl.features.ops import fps, radius
from assemblerl.files import atomic_path

__all__ = [
    "EncoderWeightsError",
    "GlobalSAModule",
    "PointNet2",
    "SAModule",
    "load_encoder_weights",
    "save_encoder_weights",
]

LAYOUTS = ("mlp", "legacy")


class EncoderWeightsError(AssemblerlError, ValueError):
    """A PointNet++ weights file is missing, unreadable or does not fit the network.

    :param path: the file at fault.
    :param message: what is wrong.
    """

    def __init__(self, path: object, message: str) -> None:
        self.path = str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")


# Edges per chunk of the eval-mode PointNetConv (see ``_pointnet_conv_chunked``).
_EDGE_CHUNK = 16384


def _pointnet_conv_chunked(
    conv: PointNetConv, x: Tensor | None, pos: tuple[Tensor, Tensor], edge_index: Tensor
) -> Tensor | None:
    """``conv((x, _), pos, edge_index)`` computed over chunks of destination nodes.

    Same operations as ``PointNetConv`` (message ``local_nn([x_j, pos_j - pos_i])``, max
    aggregation, no self loops, no global_nn), but a chunk's ~16k edge messages are built,
    passed through ``local_nn`` and max-reduced before the next chunk, instead of
    materialising all E x 128 messages: 2-3x faster on CPU (cache-sized intermediates)
    and far less memory. Only valid when ``local_nn`` is row-wise, i.e. BatchNorm in eval
    mode. Requires edges sorted by destination (as ``radius`` returns them); returns None
    otherwise so the caller falls back to ``conv``.
    """
    src, dst = edge_index
    n_dst = pos[1].size(0)
    if dst.numel() == 0 or bool((dst[1:] < dst[:-1]).any()):
        return None
    bounds = torch.searchsorted(dst, torch.arange(n_dst + 1, device=dst.device))
    cuts = torch.unique(torch.cat([dst[::_EDGE_CHUNK], dst.new_tensor([n_dst])])).tolist()
    if cuts[0] != 0:
        cuts.insert(0, 0)
    outs = []
    for a, c in itertools.pairwise(cuts):
        e0, e1 = int(bounds[a]), int(bounds[c])
        s, d = src[e0:e1], dst[e0:e1]
        msg = pos[0][s] - pos[1][d]
        if x is not None:
            msg = torch.cat([x[s], msg], dim=1)
        msg = conv.local_nn(msg)
        outs.append(scatter(msg, d - a, dim=0, dim_size=c - a, reduce="max"))
    return torch.cat(outs)


class SAModule(nn.Module):
    """Set abstraction: FPS centres, radius neighbourhoods, PointNetConv (max aggregation).

    In eval mode the convolution is evaluated in destination chunks
    (:func:`_pointnet_conv_chunked`, same result); in training mode ``self.conv`` runs on
    the whole batch, as BatchNorm needs the batch statistics.
    """

    def __init__(self, ratio: float, r: float, nn: nn.Module, max_num_neighbors: int = 64):
        super().__init__()
        self.ratio = ratio
        self.r = r
        self.max_num_neighbors = max_num_neighbors
        self.conv = PointNetConv(nn, add_self_loops=False)

    def forward(self, x: Tensor | None, pos: Tensor, batch: Tensor):
        idx = fps(pos, batch, ratio=self.ratio)
        row, col = radius(
            pos, pos[idx], self.r, batch, batch[idx], max_num_neighbors=self.max_num_neighbors
        )
        edge_index = torch.stack([col, row], dim=0)
        out = None
        if not self.training and self.conv.global_nn is None and not self.conv.add_self_loops:
            out = _pointnet_conv_chunked(self.conv, x, (pos, pos[idx]), edge_index)
        if out is None:
            x_dst = None if x is None else x[idx]
            out = self.conv((x, x_dst), (pos, pos[idx]), edge_index)
        return out, pos[idx], batch[idx]


class GlobalSAModule(nn.Module):
    """Global set abstraction: shared MLP on [x, pos], then max pool per example."""

    def __init__(self, nn: nn.Module):
        super().__init__()
        self.nn = nn

    def forward(self, x: Tensor, pos: Tensor, batch: Tensor):
        x = self.nn(torch.cat([x, pos], dim=1))
        x = global_max_pool(x, batch)
        pos = pos.new_zeros((x.size(0), 3))
        batch = torch.arange(x.size(0), device=batch.device)
        return x, pos, batch


def _mlp(channels: list[int], **kwargs: object) -> MLP:
    """``torch_geometric.nn.MLP`` as in the example; in-place ReLU (~7% faster, same result
    and same parameters)."""
    return MLP(channels, act_kwargs={"inplace": True}, **kwargs)


def _legacy_mlp(channels: list[int]) -> nn.Sequential:
    """The pre-2.0.3 example's local ``MLP``: ``Seq(Seq(Linear, ReLU, BatchNorm1d), ...)``."""
    return nn.Sequential(
        *[
            nn.Sequential(
                nn.Linear(channels[i - 1], channels[i]),
                nn.ReLU(inplace=True),
                nn.BatchNorm1d(channels[i]),
            )
            for i in range(1, len(channels))
        ]
    )


class PointNet2(nn.Module):
    """PointNet++ (SSG) classifier; ``embed`` gives the 256-d part feature.

    :param num_classes: classifier outputs (10 for ModelNet10, as in the example).
    :param layout: ``"mlp"`` (current PyG example) or ``"legacy"`` (AssembleRL's copy).
    """

    def __init__(self, num_classes: int = 10, layout: str = "mlp"):
        super().__init__()
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; valid: {', '.join(LAYOUTS)}")
        self.layout = layout
        self.num_classes = num_classes
        make = _mlp if layout == "mlp" else _legacy_mlp
        self.sa1_module = SAModule(0.5, 0.2, make([3, 64, 64, 128]))
        self.sa2_module = SAModule(0.25, 0.4, make([128 + 3, 128, 128, 256]))
        self.sa3_module = GlobalSAModule(make([256 + 3, 256, 512, 1024]))
        if layout == "mlp":
            self.mlp = _mlp([1024, 512, 256, num_classes], dropout=0.5, norm=None)
        else:
            self.lin1 = nn.Linear(1024, 512)
            self.lin2 = nn.Linear(512, 256)
            self.lin3 = nn.Linear(256, num_classes)

    def global_feature(self, pos: Tensor, batch: Tensor | None = None) -> Tensor:
        """The (B, 1024) max-pooled output of ``sa3_module``."""
        if batch is None:
            batch = torch.zeros(pos.size(0), dtype=torch.long, device=pos.device)
        out = self.sa1_module(None, pos, batch)
        out = self.sa2_module(*out)
        x, _, _ = self.sa3_module(*out)
        return x

    def _head_256(self, g: Tensor) -> Tensor:
        """Pre-activation of the head's second Linear (B, 256)."""
        if self.layout == "legacy":
            h = F.relu(self.lin1(g))
            h = F.dropout(h, p=0.5, training=self.training)
            return self.lin2(h)
        mlp = self.mlp
        h = mlp.norms[0](mlp.lins[0](g))  # norms are Identity (norm=None), kept for clarity
        h = mlp.act(h)
        h = F.dropout(h, p=mlp.dropout[0], training=self.training)
        return mlp.lins[1](h)

    def embed(self, pos: Tensor, batch: Tensor | None = None, relu: bool = False) -> Tensor:
        """(B, 256) feature: the head's second Linear output, before (default) or after ReLU."""
        h = self._head_256(self.global_feature(pos, batch))
        if not relu:
            return h
        if self.layout == "legacy":
            return F.relu(h)
        return self.mlp.act(self.mlp.norms[1](h))

    def forward(self, pos: Tensor, batch: Tensor | None = None) -> Tensor:
        """(B, num_classes) raw logits (apply ``log_softmax`` for the example's output)."""
        g = self.global_feature(pos, batch)
        if self.layout == "mlp":
            return self.mlp(g)
        h = F.dropout(F.relu(self.lin1(g)), p=0.5, training=self.training)
        h = F.dropout(F.relu(self.lin2(h)), p=0.5, training=self.training)
        return self.lin3(h)


# ----------------------------------------------------------------------------- weights I/O


def _first_sentence(text: str, limit: int = 120) -> str:
    """The first sentence of the first non-blank line of ``text``, at most ``limit`` chars."""
    lines = [" ".join(line.split()) for line in re.sub(r"\x1b\[[0-9;]*m", "", text).splitlines()]
    text = next((line for line in lines if line), "")  # (no ANSI codes, one line)
    head = re.split(r"(?<=[^.])\. ", text, maxsplit=1)[0].rstrip(".")
    return head if len(head) <= limit else head[: limit - 3].rstrip() + "..."


def _load_failure(path: Path, exc: Exception) -> str:
    """One line saying why ``torch.load`` refused ``path``.

    torch's own messages run to a dozen lines (the ``weights_only`` note); the full
    exception stays chained (``from exc``) for debugging.
    """
    if isinstance(exc, OSError) and exc.strerror:
        return f"weights file cannot be read ({exc.strerror})"
    try:
        with path.open("rb") as fh:
            head = fh.read(256)
    except OSError:
        head = None
    text = str(exc)
    detail = text.split("WeightsUnpickler error:", 1)[-1] if "WeightsUnpickler" in text else text
    detail = _first_sentence(detail)
    reason = type(exc).__name__ + (f": {detail}" if detail else "")
    if head is None:
        return f"cannot be read as a torch state dict ({reason})"
    if not head:
        return "weights file is empty (0 bytes)"
    found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if found:
        return (
            f"holds a pickled {found.group(1)}, not a plain state dict of tensors "
            "(weights are loaded with weights_only=True; save model.state_dict() instead)"
        )
    if head.startswith(b"PK\x03\x04"):
        return f"corrupt or truncated torch weights archive ({reason})"
    try:
        sample = head.decode("utf-8")
    except UnicodeDecodeError:  # may cut a character at the end: retry without it
        try:
            sample = head[:-3].decode("utf-8")
        except UnicodeDecodeError:
            sample = None
    if sample is not None and all(c.isprintable() or c in "\t\r\n" for c in sample):
        kind = "JSON" if sample.lstrip()[:1] in ("{", "[") else "text"
        return f"is a {kind} file, not a torch weights file (.pt)"
    if head[:1] == b"\x80":  # a pickle protocol marker: torch's legacy (non-zip) format
        return f"corrupt or truncated torch weights file ({reason})"
    return f"not a torch weights file ({reason})"


def _read_state_dict(path: Path) -> dict[str, Tensor]:
    if not path.exists():
        raise EncoderWeightsError(path, "weights file does not exist")
    if not path.is_file():
        raise EncoderWeightsError(path, "weights path is not a regular file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types (UnpicklingError, RuntimeError, EOF...)
        raise EncoderWeightsError(path, _load_failure(path, exc)) from exc
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not obj:
        kind = type(obj).__name__
        raise EncoderWeightsError(path, f"expected a non-empty state dict, got {kind}")
    state: dict[str, Tensor] = {}
    for k, v in obj.items():
        if not isinstance(k, str) or not isinstance(v, Tensor):
            raise EncoderWeightsError(path, f"entry {k!r} is not a named tensor")
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise EncoderWeightsError(path, f"entry {k!r} holds NaN or inf (a diverged training?)")
        state[k.removeprefix("module.")] = v  # nn.DataParallel prefix
    return state


def _detect_layout(path: Path, state: Mapping[str, Tensor]) -> str:
    if "lin3.weight" in state or "sa1_module.conv.local_nn.0.0.weight" in state:
        return "legacy"
    if "mlp.lins.2.weight" in state or "sa1_module.conv.local_nn.lins.0.weight" in state:
        return "mlp"
    shown = ", ".join(sorted(state)[:6])
    raise EncoderWeightsError(
        path, f"not a PyG pointnet2_classification state dict (keys: {shown}, ...)"
    )


def _remap_old_norms(state: dict[str, Tensor], expected: set[str]) -> dict[str, Tensor]:
    """Old PyG MLP stored bare BatchNorm1d: ``norms.0.weight`` -> ``norms.0.module.weight``."""
    out = {}
    for k, v in state.items():
        if k not in expected and ".norms." in k:
            head, _, tail = k.rpartition(".")
            alt = f"{head}.module.{tail}"
            if alt in expected:
                k = alt
        out[k] = v
    return out


def load_encoder_weights(path: str | os.PathLike[str], num_classes: int | None = None) -> PointNet2:
    """Build a :class:`PointNet2` from a saved state dict, in eval mode.

    Accepts a bare state dict or a dict holding it under ``'state_dict'`` or ``'model'``
    (``torch.load(weights_only=True)``: pickled modules are refused). The layout
    (``"mlp"``/``"legacy"``) and ``num_classes`` are inferred from the keys and the last
    layer's shape; loading is ``strict``.

    :raises EncoderWeightsError: missing/corrupt file, foreign keys, shape mismatch, or a
        ``num_classes`` that disagrees with the file.
    """
    path = Path(path)
    state = _read_state_dict(path)
    layout = _detect_layout(path, state)
    last = "lin3.weight" if layout == "legacy" else "mlp.lins.2.weight"
    if last not in state or state[last].dim() != 2:
        raise EncoderWeightsError(path, f"missing or malformed classifier weight {last!r}")
    inferred = int(state[last].shape[0])
    if num_classes is not None and num_classes != inferred:
        raise EncoderWeightsError(
            path, f"file has {inferred} classes but num_classes={num_classes} was asked for"
        )
    model = PointNet2(num_classes=inferred, layout=layout)
    expected = set(model.state_dict())
    state = _remap_old_norms(state, expected)
    missing = sorted(expected - set(state))
    unexpected = sorted(set(state) - expected)
    if missing or unexpected:
        raise EncoderWeightsError(
            path,
            f"keys do not match the {layout!r} PointNet2 layout; "
            f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}",
        )
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:  # size mismatches
        raise EncoderWeightsError(path, f"incompatible weights: {exc}") from exc
    return model.eval()


def save_encoder_weights(model: nn.Module, path: str | os.PathLike[str]) -> Path:
    """Write ``model.state_dict()`` to ``path`` atomically
    (:func:`~assemblerl.files.atomic_path`)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(model.state_dict(), tmp)
    return path
