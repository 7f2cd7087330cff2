"""Seeding and the model cloud, shared by both protocols."""
from __future__ import annotations

import numpy as np

from .config import DataConfig
from .geometry import voxel_downsample
from .parts import Part, sample_surface

_PROTOCOL_ID = {"complete": 1, "bin": 2}
_SPLIT_ID = {"train": 1, "val": 2, "test": 3}


def scene_rng(protocol: str, split: str, seed: int) -> np.random.Generator:
    """The generator of one scene: distinct streams per (protocol, split, seed)."""
    if protocol not in _PROTOCOL_ID:
        raise ValueError(f"protocol must be 'complete' or 'bin', got {protocol!r}")
    if split not in _SPLIT_ID:
        raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return np.random.default_rng([int(seed), _PROTOCOL_ID[protocol], _SPLIT_ID[split]])


def dense_count(part: Part, spacing: float, cap: int = 400_000) -> int:
    return int(min(cap, max(500, np.ceil(part.area / spacing**2))))


def sample_cloud(part: Part, config: DataConfig, rng: np.random.Generator) -> np.ndarray:
    """A voxelized surface cloud of the part in its own frame: dense uniform samples, voxel barycenters."""
    spacing = config.voxel_size * config.sample_spacing_factor
    dense = sample_surface(part.vertices, part.faces, dense_count(part, spacing), rng)
    return voxel_downsample(dense, config.voxel_size)[0]
