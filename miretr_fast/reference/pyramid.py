"""Torch twin of :mod:`miretr_fast.bindings.pyramid`: the pyramid as a composition of the reference ops.

:func:`stage_points` and :func:`compose` take the subsampling / neighbour functions as arguments, so the Warp
binding's composed (fallback) path and :func:`miretr_fast.ops.calibrate_neighbor_limits` build their stages
with this same code.
"""
from __future__ import annotations

from .grid_subsample import grid_subsample
from .neighbors import pyramid_neighbors


def stage_points(subsample, points, lengths, num_stages: int, voxel_size: float):
    """Stage 0 = ``points``; stage l+1 = ``subsample(stage l, lengths l, 2 * voxel_size * 2**l)``."""
    pts, lens = [points], [lengths]
    for s in range(num_stages - 1):
        p, n = subsample(pts[-1], lens[-1], 2.0 * voxel_size * 2**s)
        pts.append(p)
        lens.append(n)
    return pts, lens


def compose(subsample, neighbors, points, lengths, num_stages: int, voxel_size: float, radii: list, limits: list):
    """Stage points and lengths, then ``neighbors(pts, lens, radii, limits)`` -> conv / pooling / upsampling."""
    pts, lens = stage_points(subsample, points, lengths, num_stages, voxel_size)
    conv, pool, up = neighbors(pts, lens, radii, limits)
    return pts, lens, conv, pool, up


def pyramid(points, lengths, num_stages: int, voxel_size: float, radii: list, limits: list):
    """Stage points and lengths, then conv / pooling / upsampling neighbours (validated inputs)."""
    return compose(grid_subsample, pyramid_neighbors, points, lengths, num_stages, voxel_size, radii, limits)
