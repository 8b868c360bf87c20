"""Assembly mechanics: the state of a partial assembly and the effect of an action.

An assembly starts from the seed part. A valid action joins a part outside the assembly to
a part inside it through two free sites; the free part is moved so that the two site frames
coincide (as the official AssembleRL code does), the assembly that holds the seed stays put::

    T_free <- T_fixed @ S_fixed @ inv(S_free)

Invalid actions change nothing and are classified by :class:`Outcome`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from assemblerl.assembly.actions import Action
from assemblerl.furniture.model import Furniture
from assemblerl.geometry.transforms import invert_pose


class Outcome(enum.Enum):
    """What an action did."""

    ATTACHED = "attached"
    BOTH_ASSEMBLED = "both_assembled"  # both parts already in the assembly
    NEITHER_ASSEMBLED = "neither_assembled"  # neither part is in the assembly
    SITE_TAKEN = "site_taken"  # one of the two sites is already used

    @property
    def valid(self) -> bool:
        return self is Outcome.ATTACHED


@dataclass(frozen=True)
class Connection:
    """A made connection: site ``site_fixed`` of ``fixed`` (in the assembly) holds
    site ``site_free`` of ``free`` (the part that was moved)."""

    fixed: int
    site_fixed: int
    free: int
    site_free: int

    def key(self) -> tuple[int, int, int, int]:
        """Order-independent key: the lower part index first."""
        a, b = (self.fixed, self.site_fixed), (self.free, self.site_free)
        return (*a, *b) if a < b else (*b, *a)


@dataclass(frozen=True, eq=False)
class AssemblyState:
    """Immutable state of an assembly.

    :param poses: (N, 4, 4) current poses of all parts.
    :param in_assembly: (N,) bool, parts in the seed's component.
    :param site_used: (N, S) bool, sites already holding a connection.
    :param connections: connections in the order they were made.
    :param seed: index of the seed part.
    """

    poses: np.ndarray
    in_assembly: np.ndarray
    site_used: np.ndarray
    connections: tuple[Connection, ...]
    seed: int

    def __post_init__(self) -> None:
        for name in ("poses", "in_assembly", "site_used"):
            arr = np.array(getattr(self, name), copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def initial(cls, furniture: Furniture, poses: np.ndarray | None = None) -> AssemblyState:
        """The start of an assembly: only the seed is assembled; parts at ``poses``
        (default: their target poses, which is where ground truth is easiest to read)."""
        n, s = furniture.n_parts, furniture.sites_per_part
        poses = furniture.target_poses() if poses is None else np.asarray(poses, dtype=float)
        if poses.shape != (n, 4, 4):
            raise ValueError(f"poses must have shape ({n}, 4, 4), got {poses.shape}")
        in_assembly = np.zeros(n, dtype=bool)
        in_assembly[furniture.seed] = True
        return cls(poses, in_assembly, np.zeros((n, s), dtype=bool), (), furniture.seed)

    @property
    def n_assembled(self) -> int:
        return int(self.in_assembly.sum())

    @property
    def complete(self) -> bool:
        return bool(self.in_assembly.all())

    @property
    def assembled_parts(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(self.in_assembly)]

    def relative_poses(self, furniture: Furniture) -> np.ndarray:
        """(N, 4, 4) poses in the seed's frame of the assembled parts (identity for the
        others), recomposed from the connections' site frames alone: bit-for-bit the
        same for the same set of connections, whatever the world poses or the order the
        connections were made in (each part hangs from the one it was joined to)."""
        rel = np.tile(np.eye(4), (len(self.poses), 1, 1))
        for c in self.connections:
            site_fixed = furniture.parts[c.fixed].sites[c.site_fixed].pose
            site_free = furniture.parts[c.free].sites[c.site_free].pose
            rel[c.free] = rel[c.fixed] @ site_fixed @ invert_pose(site_free)
        return rel

    def connection_key(self) -> frozenset[tuple[int, int, int, int]]:
        """Canonical key of the set of connections (order of making them ignored)."""
        return frozenset(c.key() for c in self.connections)

    def classify(self, action: Action) -> Outcome:
        """The outcome ``action`` would have, without applying it."""
        a, b = bool(self.in_assembly[action.i]), bool(self.in_assembly[action.j])
        if a and b:
            return Outcome.BOTH_ASSEMBLED
        if not a and not b:
            return Outcome.NEITHER_ASSEMBLED
        if self.site_used[action.i, action.k] or self.site_used[action.j, action.l]:
            return Outcome.SITE_TAKEN
        return Outcome.ATTACHED

    def apply(self, furniture: Furniture, action: Action) -> tuple[AssemblyState, Outcome]:
        """Apply ``action``; an invalid one returns this same state and its outcome."""
        outcome = self.classify(action)
        if not outcome.valid:
            return self, outcome
        if self.in_assembly[action.i]:
            fixed, s_fixed, free, s_free = action.i, action.k, action.j, action.l
        else:
            fixed, s_fixed, free, s_free = action.j, action.l, action.i, action.k
        site_fixed = furniture.parts[fixed].sites[s_fixed].pose
        site_free = furniture.parts[free].sites[s_free].pose
        poses = self.poses.copy()
        poses[free] = poses[fixed] @ site_fixed @ invert_pose(site_free)
        in_assembly = self.in_assembly.copy()
        in_assembly[free] = True
        used = self.site_used.copy()
        used[fixed, s_fixed] = used[free, s_free] = True
        conn = Connection(fixed, s_fixed, free, s_free)
        return AssemblyState(
            poses, in_assembly, used, (*self.connections, conn), self.seed
        ), outcome

    def valid_mask(self, n_parts: int, sites_per_part: int) -> np.ndarray:
        """(N (N - 1) / 2 * S^2,) bool mask of the valid (attaching) actions, in flat order."""
        s = sites_per_part
        rows = []
        for i in range(n_parts):
            for j in range(i + 1, n_parts):
                if self.in_assembly[i] == self.in_assembly[j]:
                    rows.append(np.zeros((s, s), dtype=bool))
                else:
                    rows.append(~self.site_used[i][:, None] & ~self.site_used[j][None, :])
        return np.stack(rows).reshape(-1)
