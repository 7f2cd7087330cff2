"""Reference grid subsampling: voxel keys in float64, ``torch.unique``, ``index_add``."""
from __future__ import annotations

import torch

from .batching import cloud_ids

INDEX_LIMIT = 4.0e18
_KEY_SPACE_LIMIT = 1 << 62


def voxel_indices(points: torch.Tensor, cloud: torch.Tensor, num_clouds: int, voxel_size: float) -> torch.Tensor:
    """(N, 3) int64 voxel index per point, per cloud: floor((p - floor(min_p / v) * v) / v), in float64."""
    p = points.detach().to(torch.float64)
    mins = torch.full((num_clouds, 3), float("inf"), dtype=torch.float64, device=p.device)
    mins = mins.scatter_reduce(0, cloud[:, None].expand(-1, 3), p, reduce="amin")
    origin = torch.floor(mins / voxel_size) * voxel_size
    index = torch.floor((p - origin[cloud]) / voxel_size)
    if bool((index > INDEX_LIMIT).any()):
        raise ValueError(
            f"voxel_size={voxel_size} is too small for the extent of the clouds (more than 4e18 voxels per axis)"
        )
    return index.to(torch.int64)


def grid_subsample(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
    """See :func:`miretr_fast.ops.grid_subsample`."""
    b = lengths.numel()
    if points.shape[0] == 0:
        return points.new_zeros((0, 3)), torch.zeros(b, dtype=torch.int64, device=points.device)
    cloud = cloud_ids(lengths)
    index = voxel_indices(points, cloud, b, voxel_size)
    dims = index.max(0).values + 1
    nx, ny, nz = (int(d) for d in dims)
    if b * nx * ny * nz < _KEY_SPACE_LIMIT:
        # One int64 key per point orders by (cloud, z, y, x).
        key = index[:, 0] + nx * (index[:, 1] + ny * (index[:, 2] + nz * cloud))
        uniq, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
        voxel_cloud = torch.div(uniq, nx * ny * nz, rounding_mode="floor")
    else:
        rows = torch.stack([cloud, index[:, 2], index[:, 1], index[:, 0]], dim=1)
        uniq, inverse, counts = torch.unique(rows, dim=0, return_inverse=True, return_counts=True)
        voxel_cloud = uniq[:, 0]
    sums = torch.zeros((uniq.shape[0], 3), dtype=torch.float64, device=points.device)
    sums = sums.index_add(0, inverse, points.to(torch.float64))
    out = (sums / counts[:, None].to(torch.float64)).to(points.dtype)
    return out, torch.bincount(voxel_cloud, minlength=b)
