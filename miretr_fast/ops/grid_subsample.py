"""Public ``grid_subsample``: validation and backend dispatch."""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch


def grid_subsample(
    points: torch.Tensor, lengths: torch.Tensor, voxel_size: float, *, backend: str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Voxel-grid subsampling of a stacked batch: the barycenter of each occupied voxel.

    Per cloud, the grid origin is ``floor(min_p / v) * v`` and a point's voxel is
    ``floor((p - origin) / v)`` (computed in float64). Within each cloud, output voxels are sorted by voxel
    key with x fastest, then y, then z, so the result is deterministic; clouds stay in input order.

    Args:
        points: (N, 3) float32/float64, finite. Differentiable: the gradient of a barycenter is spread evenly
            over the points of its voxel.
        lengths: (B,) integer, non-negative, summing to N (any device; a list of ints also works).
        voxel_size: finite float > 0 (a Python number or a 0-d tensor).
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        ``points_sub`` (M, 3) with the dtype of ``points`` and ``lengths_sub`` (B,) int64, both on the device
        of ``points``. Empty clouds give zero-length entries.
    """
    points, lengths = check.points_with_lengths(points, lengths)
    voxel_size = check.positive_float(voxel_size, "voxel_size")
    impl = dispatch(backend, points.device, "grid_subsample", "grid_subsample")
    return impl(points, lengths, voxel_size)
