"""Torch twin of :mod:`miretr_fast.bindings.pyramid`: the pyramid as a composition of the reference ops."""
from __future__ import annotations

from .grid_subsample import grid_subsample
from .neighbors import pyramid_neighbors


def pyramid(points, lengths, num_stages: int, voxel_size: float, radii: list, limits: list):
    """Stage points and lengths, then conv / pooling / upsampling neighbours (validated inputs)."""
    pts, lens = [points], [lengths]
    for s in range(num_stages - 1):
        p, n = grid_subsample(pts[-1], lens[-1], 2.0 * voxel_size * 2**s)
        pts.append(p)
        lens.append(n)
    conv, pool, up = pyramid_neighbors(pts, lens, radii, limits)
    return pts, lens, conv, pool, up
