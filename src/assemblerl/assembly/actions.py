"""The paper's action space and its flat encoding.

An action joins site ``k`` of part ``i`` to site ``l`` of part ``j`` with ``i < j`` in part
order. The official AssembleRL code enumerates pairs ``(i, j)`` row by row, then ``k``, then
``l``, giving ``Discrete(N (N - 1) / 2 * S^2)`` for ``S`` sites per part (``S = 6``: 36 site
pairs per part pair)::

    index = pair_index(i, j) * S * S + k * S + l
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from assemblerl.errors import InvalidActionError


@dataclass(frozen=True, order=True)
class Action:
    """Join site ``k`` of part ``i`` to site ``l`` of part ``j`` (``i < j``)."""

    i: int
    j: int
    k: int
    l: int  # noqa: E741 - the paper's name

    def __str__(self) -> str:
        return f"(part {self.i} site {self.k}) <-> (part {self.j} site {self.l})"


def n_actions(n_parts: int, sites_per_part: int = 6) -> int:
    """Size of the flat action space: ``N (N - 1) / 2 * S^2``."""
    return n_parts * (n_parts - 1) // 2 * sites_per_part * sites_per_part


@lru_cache(maxsize=64)
def _pair_table(n_parts: int) -> np.ndarray:
    """(N (N - 1) / 2, 2) int array of the pairs ``i < j`` in row-major order."""
    return np.array([(i, j) for i in range(n_parts) for j in range(i + 1, n_parts)], dtype=np.int64)


def pair_index(i: int, j: int, n_parts: int) -> int:
    """Row-major index of the pair ``i < j`` among all pairs of ``n_parts`` parts."""
    return i * n_parts - i * (i + 1) // 2 + (j - i - 1)


def encode(action: Action, n_parts: int, sites_per_part: int = 6) -> int:
    """Flat index of ``action``; raises :class:`InvalidActionError` outside the space."""
    i, j, k, l = action.i, action.j, action.k, action.l  # noqa: E741
    if not (0 <= i < j < n_parts):
        raise InvalidActionError(f"parts ({i}, {j}) need 0 <= i < j < {n_parts}")
    if not (0 <= k < sites_per_part and 0 <= l < sites_per_part):
        raise InvalidActionError(f"sites ({k}, {l}) need to lie in [0, {sites_per_part})")
    s2 = sites_per_part * sites_per_part
    return pair_index(i, j, n_parts) * s2 + k * sites_per_part + l


def decode(index: int | np.integer, n_parts: int, sites_per_part: int = 6) -> Action:
    """The action of a flat index; raises :class:`InvalidActionError` when out of range."""
    size = n_actions(n_parts, sites_per_part)
    if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
        arr = np.asarray(index)
        if arr.shape == () and np.issubdtype(arr.dtype, np.integer):
            index = int(arr)
        elif arr.shape == (1,) and np.issubdtype(arr.dtype, np.integer):
            index = int(arr[0])
        else:
            raise InvalidActionError(f"action index must be an integer, got {index!r}")
    index = int(index)
    if not 0 <= index < size:
        raise InvalidActionError(
            f"action index {index} out of range [0, {size}) for {n_parts} parts"
        )
    s2 = sites_per_part * sites_per_part
    pair, rest = divmod(index, s2)
    k, l = divmod(rest, sites_per_part)  # noqa: E741
    i, j = _pair_table(n_parts)[pair]
    return Action(int(i), int(j), int(k), int(l))


def make_action(a: int, site_a: int, b: int, site_b: int) -> Action:
    """Action joining ``site_a`` of part ``a`` to ``site_b`` of part ``b`` in either order."""
    return Action(a, b, site_a, site_b) if a < b else Action(b, a, site_b, site_a)
