"""torch.nn modules of the MIRETR model built on :mod:`miretr_fast.ops` (so every backend swaps in)."""
from .blocks import (
    GroupNorm,
    NearestUpsampleBlock,
    ResnetBottleneckBlock,
    SimpleBlock,
    UnaryBlock,
    nearest_upsample,
)
from .geometric_embedding import GeodesicEmbedding, GeometricStructureEmbedding
from .kpconv import KPConv, kernel_disposition, kernel_points

__all__ = [
    "GeodesicEmbedding",
    "GeometricStructureEmbedding",
    "GroupNorm",
    "KPConv",
    "NearestUpsampleBlock",
    "ResnetBottleneckBlock",
    "SimpleBlock",
    "UnaryBlock",
    "kernel_disposition",
    "kernel_points",
    "nearest_upsample",
]
