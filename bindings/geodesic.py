"""``geodesic_distances`` on Warp: one thread per source point, O(N * k) scratch allocated by torch.

Inputs are validated by :func:`miretr_fast.ops.geodesic_distances`. Not differentiable (geodesic distances
feed a sinusoidal embedding as constants, as in the authors' code). No host synchronisation.
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import geodesic as kern
from . import runtime


def geodesic_distances(points, lengths, neighbor_idx, max_edge, max_steps):
    """Warp implementation of :func:`miretr_fast.ops.geodesic_distances` (validated inputs)."""
    points = points.detach().contiguous()
    neighbor_idx = neighbor_idx.contiguous()
    n, kk = neighbor_idx.shape
    device, dtype = points.device, points.dtype
    out = torch.empty((n, kk), dtype=dtype, device=device)
    if n == 0 or kk == 0:
        return out
    nodes = kk + 1
    words = (nodes + 63) // 64
    ids = torch.empty((n, nodes), dtype=torch.int64, device=device)
    order = torch.empty((n, nodes), dtype=torch.int32, device=device)
    adj = torch.empty((n, nodes, words), dtype=torch.int64, device=device)
    dist = torch.empty((n, 2, nodes), dtype=dtype, device=device)
    edge = wp.float64(max_edge) if dtype == torch.float64 else wp.float32(max_edge)
    runtime.launch(
        kern.local_geodesics, n,
        [runtime.typed(points, runtime.vec3_dtype(dtype)), neighbor_idx, edge,
         min(int(max_steps), kk), ids, order, adj,
         dist, out],
        device,
    )
    return out
