"""The "plain HashGrid-query kernel" peer of the radius-search benchmark.

Warp's own spatial hash (``wp.HashGrid``) with the textbook query loop: one thread per query point, visiting
the points of the neighbouring hash cells and keeping the first ``limit`` found within ``radius`` (no
distance ordering, so it does strictly less work than :func:`miretr_fast.ops.radius_search`, which returns
the *closest* ``limit`` sorted by distance). Queries run in the grid's cell order
(``wp.hash_grid_point_id``) for memory coherence, as Warp's examples do. One grid per cloud, built inside
the timed call (our op builds its grid inside the call too). Bench-only code: not part of the library.
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.bindings import runtime


@wp.kernel
def _first_in_radius(grid: wp.uint64, points: wp.array(dtype=wp.vec3), radius: float, limit: int,
                     offset: wp.int64, pad: wp.int64, out: wp.array2d(dtype=wp.int64)):
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    p = points[i]
    r2 = radius * radius
    n = int(0)
    j = int(0)
    query = wp.hash_grid_query(grid, p, radius)
    while wp.hash_grid_query_next(query, j):
        d = points[j] - p
        if wp.dot(d, d) < r2:
            out[i, n] = wp.int64(j) + offset
            n += 1
            if n == limit:
                break
    for k in range(n, limit):
        out[i, k] = pad


class HashGridRadius:
    """Self radius search (queries = supports) per cloud of a stacked float32 batch on CUDA."""

    def __init__(self, device: torch.device, dims: int = 128):
        runtime.ensure_init()
        self.device = runtime.warp_device(device)
        self.grids: list[wp.HashGrid] = []
        self.dims = dims

    def __call__(self, points: torch.Tensor, lengths: list[int], radius: float, limit: int) -> torch.Tensor:
        n = points.shape[0]
        out = torch.empty((n, limit), dtype=torch.int64, device=points.device)
        while len(self.grids) < len(lengths):
            self.grids.append(wp.HashGrid(self.dims, self.dims, self.dims, device=self.device))
        with runtime.torch_stream(points.device):
            start = 0
            for grid, m in zip(self.grids, lengths):
                pts = wp.from_torch(points[start:start + m].contiguous(), dtype=wp.vec3)
                grid.build(pts, radius)
                wp.launch(_first_in_radius, dim=m,
                          inputs=[grid.id, pts, radius, limit, wp.int64(start), wp.int64(n),
                                  wp.from_torch(out[start:start + m], dtype=wp.int64)],
                          device=self.device)
                start += m
        return out
