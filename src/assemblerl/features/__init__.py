"""Part features: PointNet++ (PyG example network, CPU-only ops) and a cheap descriptor."""

from assemblerl.features.descriptors import DESCRIPTOR_DIM, as_point_cloud, part_descriptor
from assemblerl.features.encoders import (
    DEFAULT_WEIGHTS,
    ENCODERS,
    NORMALIZATIONS,
    DescriptorEncoder,
    PartEncoder,
    PointNet2Encoder,
    default_weights_path,
    make_encoder,
    normalize_cloud,
)
from assemblerl.features.ops import fps, radius
from assemblerl.features.pointnet2 import (
    EncoderWeightsError,
    GlobalSAModule,
    PointNet2,
    SAModule,
    load_encoder_weights,
    save_encoder_weights,
)

__all__ = [
    "DEFAULT_WEIGHTS",
    "DESCRIPTOR_DIM",
    "ENCODERS",
    "NORMALIZATIONS",
    "DescriptorEncoder",
    "EncoderWeightsError",
    "GlobalSAModule",
    "PartEncoder",
    "PointNet2",
    "PointNet2Encoder",
    "SAModule",
    "as_point_cloud",
    "default_weights_path",
    "fps",
    "load_encoder_weights",
    "make_encoder",
    "normalize_cloud",
    "part_descriptor",
    "radius",
    "save_encoder_weights",
]
