"""Complete protocol: 4-16 copies of one part under random, non-intersecting poses (no background)."""
from __future__ import annotations

import numpy as np

from .config import DataConfig
from .geometry import make_pose, random_rotation, transform, voxel_downsample
from .parts import random_part
from .sampling import dense_count, sample_cloud, scene_rng
from .parts import sample_surface
from .scene import Scene


def _place_centers(k: int, radius: float, gap: float, rng: np.random.Generator) -> np.ndarray:
    """k centres at least 2 * radius + gap apart (bounding spheres disjoint, so copies never intersect)."""
    min_d = 2 * radius + gap
    side = min_d * max(1.0, np.ceil(k ** (1 / 3))) * 1.6
    while True:
        centers = []
        for _ in range(200 * k):
            c = rng.uniform(-side / 2, side / 2, size=3)
            if all(np.linalg.norm(c - o) >= min_d for o in centers):
                centers.append(c)
                if len(centers) == k:
                    return np.stack(centers)
        side *= 1.15


def make_complete_scene(split: str, seed: int, config: DataConfig = DataConfig(),
                        num_instances: int | None = None, family: str | None = None) -> Scene:
    """Generate one complete-protocol scene, deterministic in (split, seed, config).

    Each copy is sampled independently on the part surface (spacing voxel/3), posed, optionally jittered by
    ``config.complete_noise`` and voxelized per instance. ``num_instances`` / ``family`` override the random
    draws (tests use them to keep scenes small).
    """
    rng = scene_rng("complete", split, seed)
    if family is None:
        part = random_part(split, rng, config.diameter_range)
    else:
        from .parts import make_part  # noqa: PLC0415

        part = make_part(family, rng, config.diameter_range)
    lo, hi = config.complete_instances
    k = int(num_instances) if num_instances is not None else int(rng.integers(lo, hi + 1))
    if k < 1:
        raise ValueError(f"num_instances must be >= 1, got {k}")
    model = sample_cloud(part, config, rng)
    radius = float(np.linalg.norm(part.vertices, axis=1).max())
    centers = _place_centers(k, radius, config.complete_gap, rng)
    poses = np.stack([make_pose(random_rotation(rng), c) for c in centers])
    spacing = config.voxel_size * config.sample_spacing_factor
    pts, labs = [], []
    for i in range(k):
        dense = transform(poses[i], sample_surface(part.vertices, part.faces, dense_count(part, spacing), rng))
        if config.complete_noise > 0:
            dense = dense + rng.normal(0.0, config.complete_noise, size=dense.shape)
        pts.append(dense)
        labs.append(np.full(len(dense), i, dtype=np.int64))
    points, labels = voxel_downsample(np.concatenate(pts), config.voxel_size, np.concatenate(labs))
    return Scene(points=points.astype(np.float32), labels=labels, model_points=model.astype(np.float32),
                 poses=poses, visibility=np.ones(k, dtype=np.float32), symmetric=part.symmetric,
                 diameter=part.diameter, family=part.family, protocol="complete", split=split, seed=int(seed),
                 mesh_vertices=part.vertices, mesh_faces=part.faces)
