"""Farthest point sampling and radius search for PointNet++, in plain torch.

Why hand-written: ``torch_geometric.nn.fps`` / ``radius`` dispatch to the compiled
extensions ``pyg-lib`` or ``torch-cluster``. Neither publishes wheels on PyPI (they come
from a separate wheel index, per torch/CUDA version) and building them from source is
slow and fragile, so on this project's CPU-only, offline setup they are not available.
These two functions reproduce the torch_cluster semantics closely enough that a
PointNet++ trained with torch_cluster gives the same outputs here (see each docstring for
the one place where the result can legitimately differ: neighbour selection above the
cap on the CPU kernel).

Both functions accept an arbitrary (not necessarily sorted) ``batch`` vector; torch_cluster
requires it sorted, and for sorted input the results coincide.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor

__all__ = ["fps", "radius"]

# Elements of the (examples x y-points x x-points) distance block evaluated at once by
# ``radius``; 2**22 float32 distances plus their masks/cumsum stay well under 100 MB.
_RADIUS_CHUNK_ELEMENTS = 1 << 22


@contextmanager
def _single_thread() -> Iterator[None]:
    """Run a loop of many tiny tensor ops on one intra-op thread.

    FPS performs ~8 small kernels per sample; with 2+ intra-op threads each kernel pays a
    fork/join, and on a machine whose cores are busy (RL workers) a join can wait for a
    descheduled thread, making FPS 10-50x slower. The setting is process-wide, so it is
    restored on exit.
    """
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _check_points(name: str, pos: Tensor) -> None:
    if not isinstance(pos, Tensor) or pos.dim() != 2:
        raise ValueError(f"{name} must be a 2-D tensor (N, D), got {getattr(pos, 'shape', pos)}")
    if not pos.is_floating_point():
        raise ValueError(f"{name} must be a floating point tensor, got {pos.dtype}")
    if not bool(torch.isfinite(pos).all()):
        # a NaN makes the pre-filter's bound NaN: radius() would drop every pair of every
        # example, fps() pick the NaN point again and again
        raise ValueError(f"{name} has non-finite coordinates")


def _check_batch(name: str, batch: Tensor | None, n: int, device: torch.device) -> Tensor:
    if batch is None:
        return torch.zeros(n, dtype=torch.long, device=device)
    if not isinstance(batch, Tensor) or batch.dim() != 1 or batch.numel() != n:
        raise ValueError(f"{name} must be a 1-D tensor of length {n}")
    if batch.dtype in (torch.bool,) or batch.is_floating_point():
        raise ValueError(f"{name} must be an integer tensor, got {batch.dtype}")
    batch = batch.long()
    if n and int(batch.min()) < 0:
        raise ValueError(f"{name} must be non-negative")
    return batch


def _group(batch: Tensor) -> tuple[Tensor | None, Tensor]:
    """Stable sort permutation (None if already sorted) and the sorted batch vector."""
    if batch.numel() < 2 or bool((batch[1:] >= batch[:-1]).all()):
        return None, batch
    order = torch.argsort(batch, stable=True)
    return order, batch[order]


def _pad(pos: Tensor, batch: Tensor, num_examples: int) -> tuple[Tensor, Tensor, Tensor]:
    """Scatter a batch-sorted point set into a (B, n_max, D) tensor.

    Returns (padded, valid mask (B, n_max), ptr (B + 1,) start offsets)."""
    counts = torch.bincount(batch, minlength=num_examples)
    ptr = torch.zeros(num_examples + 1, dtype=torch.long, device=pos.device)
    ptr[1:] = torch.cumsum(counts, 0)
    n_max = int(counts.max()) if counts.numel() else 0
    local = torch.arange(pos.size(0), device=pos.device) - ptr[batch]
    padded = pos.new_zeros((num_examples, n_max, pos.size(1)))
    padded[batch, local] = pos
    valid = torch.zeros((num_examples, n_max), dtype=torch.bool, device=pos.device)
    valid[batch, local] = True
    return padded, valid, ptr


def fps(
    pos: Tensor, batch: Tensor | None = None, ratio: float = 0.5, random_start: bool = False
) -> Tensor:
    """Farthest point sampling, per example of the batch (as ``torch_cluster.fps``).

    :param pos: (N, D) float positions.
    :param batch: (N,) example index of each point, or None for a single example.
    :param ratio: fraction in (0, 1]; example ``i`` with ``n_i`` points yields
        ``ceil(ratio * n_i)`` samples, the product taken in float32 as torch_cluster does.
    :param random_start: start each example at a uniformly random point (torch global
        RNG); otherwise at its first point (lowest index), which makes the result
        deterministic. Note torch_cluster's own default is ``True``.
    :return: (M,) long indices into ``pos``, grouped by example in increasing example
        order, each group in selection order (first = start point).

    Each step picks the point maximising the squared distance to the already selected set
    (ties -> lowest index, like ``argmax``), exactly the torch_cluster CPU kernel. The loop
    runs over the number of samples; all examples advance together on a padded tensor.
    """
    _check_points("pos", pos)
    if not 0.0 < float(ratio) <= 1.0:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    n = pos.size(0)
    batch = _check_batch("batch", batch, n, pos.device)
    if n == 0:
        return torch.empty(0, dtype=torch.long, device=pos.device)
    order, sbatch = _group(batch)
    spos = pos if order is None else pos[order]
    num_examples = int(sbatch[-1]) + 1

    padded, valid, ptr = _pad(spos, sbatch, num_examples)
    counts = ptr[1:] - ptr[:-1]
    k = torch.ceil(counts.to(torch.float32) * float(ratio)).long()
    k_max = int(k.max())
    n_max = padded.size(1)
    # Coordinate-major layout (D, B, n_max): the per-step distance update then works on
    # contiguous rows, several times faster on CPU than broadcasting over a last dim of 3.
    coords = padded.permute(2, 0, 1).contiguous()
    flat = coords.view(coords.size(0), -1)
    row_start = torch.arange(num_examples, device=pos.device) * n_max

    if random_start:
        cur = (torch.rand(num_examples, device=pos.device) * counts).long()
        cur = torch.minimum(cur, (counts - 1).clamp(min=0))
    else:
        cur = torch.zeros(num_examples, dtype=torch.long, device=pos.device)
    out = torch.empty((num_examples, k_max), dtype=torch.long, device=pos.device)
    # Padding slots start (and stay) at -inf so they are never the argmax.
    inf = torch.tensor(math.inf, dtype=pos.dtype, device=pos.device)
    dist = torch.where(valid, inf, -inf)
    with _single_thread():
        for i in range(k_max):
            out[:, i] = cur
            if i == k_max - 1:
                break
            diff = (coords - flat.index_select(1, row_start + cur).unsqueeze(2)).square_()
            d = diff[0]
            for j in range(1, diff.size(0)):  # ((dx^2 + dy^2) + dz^2), fixed order
                d = d + diff[j]
            dist = torch.minimum(dist, d)
            cur = dist.argmax(dim=1)

    keep = torch.arange(k_max, device=pos.device).unsqueeze(0) < k.unsqueeze(1)
    idx = (out + ptr[:-1].unsqueeze(1))[keep]
    return idx if order is None else order[idx]


def radius(
    x: Tensor,
    y: Tensor,
    r: float,
    batch_x: Tensor | None = None,
    batch_y: Tensor | None = None,
    max_num_neighbors: int = 32,
) -> Tensor:
    """For each point of ``y``, the points of ``x`` of the same example within distance ``r``.

    Same output layout as ``torch_cluster.radius``: a (2, E) long tensor whose row 0 indexes
    ``y`` and row 1 indexes ``x`` (PyG's SAModule turns it into ``edge_index = [col, row]``).

    Semantics, chosen to match torch_cluster:

    * a pair is included when its squared distance, summed as ``(dx^2 + dy^2) + dz^2``, is
      strictly less than ``r * r`` -- the exact test of the torch_cluster kernels (so a
      point at distance exactly ``r`` is *not* a neighbour), evaluated in the points'
      dtype, ``r * r`` included: with float32 points a pair within about one float32
      rounding (1e-7 relative) of ``r`` may fall on the other side than in exact
      arithmetic. Kept so: the shipped encoder weights were trained with this kernel, and
      a change would move the part features of every furniture;
    * at most ``max_num_neighbors`` neighbours per ``y`` point: the ones with the lowest
      ``x`` indices, as the torch_cluster CUDA kernel does (its CPU kernel keeps the first
      ones in KD-tree traversal order, which is not index order; on randomly ordered
      sampled point clouds both are an arbitrary spatially uniform subset);
    * pairs are sorted by ``y`` index, then ``x`` index.

    Implementation: points are scattered into per-example padded blocks and
    ``torch.cdist`` (fast matmul mode) is evaluated on chunks of at most ~4M same-example
    pairs, so memory stays bounded. Because the matmul form has rounding error, it is only
    a pre-filter with a generous tolerance; every candidate pair is then re-tested with the
    exact squared distance above, so the result does not depend on cdist's rounding.
    """
    _check_points("x", x)
    _check_points("y", y)
    if x.size(1) != y.size(1):
        raise ValueError(f"x and y must have the same dimension, got {x.size(1)} and {y.size(1)}")
    if x.dtype != y.dtype:
        raise ValueError(f"x and y must have the same dtype, got {x.dtype} and {y.dtype}")
    if not (math.isfinite(r) and r >= 0.0):
        raise ValueError(f"r must be a finite distance >= 0, got {r}")
    if max_num_neighbors < 1:
        raise ValueError(f"max_num_neighbors must be >= 1, got {max_num_neighbors}")
    device = x.device
    batch_x = _check_batch("batch_x", batch_x, x.size(0), device)
    batch_y = _check_batch("batch_y", batch_y, y.size(0), device)
    empty = torch.empty((2, 0), dtype=torch.long, device=device)
    if x.size(0) == 0 or y.size(0) == 0:
        return empty

    order_x, sbx = _group(batch_x)
    order_y, sby = _group(batch_y)
    sx = x if order_x is None else x[order_x]
    sy = y if order_y is None else y[order_y]
    num_examples = max(int(sbx[-1]), int(sby[-1])) + 1
    px, valid_x, ptr_x = _pad(sx, sbx, num_examples)
    py, valid_y, ptr_y = _pad(sy, sby, num_examples)

    # Pre-filter frame: each example centred on its x centroid (better conditioning for the
    # matmul form); padding slots parked far away (x and y on opposite sides) so that they
    # never become candidates.
    cnt = valid_x.sum(1, keepdim=True).clamp(min=1).unsqueeze(2).to(x.dtype)
    centre = (px * valid_x.unsqueeze(2)).sum(1, keepdim=True) / cnt
    qx = px - centre
    qy = py - centre
    extent = float(torch.cat([qx[valid_x].abs().flatten(), qy[valid_y].abs().flatten()]).max())
    far = 2.0 * extent + 4.0 * float(r) + 1.0
    qx = torch.where(valid_x.unsqueeze(2), qx, qx.new_tensor(far))
    qy = torch.where(valid_y.unsqueeze(2), qy, qy.new_tensor(-far))
    r2 = float(r) * float(r)
    scale = r2 + x.size(1) * extent * extent
    loose = math.sqrt(r2 + 1e-4 * scale + 1e-12)  # >> float32 matmul error, << typical r

    nx_max, ny_max = qx.size(1), qy.size(1)
    b_step = max(1, _RADIUS_CHUNK_ELEMENTS // max(1, ny_max * nx_max))
    y_step = max(1, min(ny_max, _RADIUS_CHUNK_ELEMENTS // max(1, nx_max)))
    parts_b: list[Tensor] = []
    parts_y: list[Tensor] = []
    parts_x: list[Tensor] = []
    for b0 in range(0, num_examples, b_step):
        b1 = min(num_examples, b0 + b_step)
        for y0 in range(0, ny_max, y_step):
            y1 = min(ny_max, y0 + y_step)
            d = torch.cdist(qy[b0:b1, y0:y1], qx[b0:b1], compute_mode="use_mm_for_euclid_dist")
            b, iy, ix = (d < loose).nonzero(as_tuple=True)  # row-major: sorted by (b, y, x)
            parts_b.append(b + b0)
            parts_y.append(iy + y0)
            parts_x.append(ix)
    b = torch.cat(parts_b)
    iy = torch.cat(parts_y)
    ix = torch.cat(parts_x)

    # Exact test on the candidates, in the original coordinates.
    diff = (py[b, iy] - px[b, ix]).square_()
    d2 = diff[:, 0]
    for j in range(1, diff.size(1)):
        d2 = d2 + diff[:, j]
    keep = (d2 < r2) & valid_x[b, ix] & valid_y[b, iy]
    b, iy, ix = b[keep], iy[keep], ix[keep]
    row = ptr_y[b] + iy
    col = ptr_x[b] + ix

    # Neighbour cap: rank of each pair within its (sorted) y group.
    if row.numel():
        _, counts = torch.unique_consecutive(row, return_counts=True)
        starts = torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
        rank = torch.arange(row.numel(), device=device) - starts
        capped = rank < max_num_neighbors
        row, col = row[capped], col[capped]

    if order_y is not None or order_x is not None:
        if order_y is not None:
            row = order_y[row]
        if order_x is not None:
            col = order_x[col]
        perm = torch.argsort(row * x.size(0) + col)
        row, col = row[perm], col[perm]
    return torch.stack([row, col], dim=0)
