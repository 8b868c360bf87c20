"""assemblerl: learning to assemble furniture from their point clouds.

A reimplementation of *AssembleRL: Learning to Assemble Furniture from Their Point Clouds*
(Aslan et al., IROS 2022, https://arxiv.org/abs/2209.07468).
"""

from assemblerl import registration  # noqa: F401  (registers the gymnasium ids)
from assemblerl.errors import (
    AssemblerlError,
    FurnitureFormatError,
    InvalidActionError,
    UnknownFurnitureError,
)

__version__ = "0.1.0"

__all__ = [
    "AssemblerlError",
    "FurnitureFormatError",
    "InvalidActionError",
    "UnknownFurnitureError",
    "__version__",
]
