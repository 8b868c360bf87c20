"""Which site pairs a counting rule allows, before any geometry."""

from __future__ import annotations

import numpy as np

from assemblerl.furniture.model import Furniture

RULES = ("geometric", "label", "geometric+label", "real-sites")


def site_allowed(furniture: Furniture, rule: str) -> np.ndarray:
    """(N, S, N, S) bool: may site k of part i be joined to site l of part j under ``rule``
    (before any geometry)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    n, s = furniture.n_parts, furniture.sites_per_part
    allowed = np.ones((n, s, n, s), dtype=bool)
    parts = furniture.parts
    for i in range(n):
        for k, a in enumerate(parts[i].sites):
            for j in range(n):
                for m, b in enumerate(parts[j].sites):
                    if rule in ("label", "geometric+label"):
                        allowed[i, k, j, m] = a.label_matches(b)
                    elif rule == "real-sites":
                        allowed[i, k, j, m] = not (a.is_fake or b.is_fake)
    return allowed
