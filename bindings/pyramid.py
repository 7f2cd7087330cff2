"""``precompute_pyramid`` on Warp in few launches and host reads (the twin of :mod:`miretr_fast.reference.pyramid`).

The composed path (``grid_subsample`` per stage, then :func:`miretr_fast.bindings.neighbors.pyramid_neighbors`)
computes every stage's cloud ids and bounds twice (once for the subsampling, once for the stage's radius grid),
reads each to the host, and launches every small step separately. Here, with the same arithmetic and
bit-identical results:

* stage l's cloud ids and bounds are computed once, by the kernel that produces stage l (``stage_bounds`` for
  the input, ``stage_barycenters`` for the coarser stages, which also writes the output cloud ids), into one
  float64 stats block per stage that also holds the stage's cloud sizes and point count: one host read per
  stage, the only sync besides the input validation. The subsampled points are written into a buffer sized
  for the previous stage (an upper bound) and sliced once the count is read with the next stage's bounds.
* a subsampling step is keys -> radix sort -> run starts -> scan -> ``stage_finish`` (voxel starts, the
  sorted gather, voxels per cloud) -> ``stage_barycenters``.
* all stages' radius grids are one grid whose clouds are (stage, cloud) pairs, built once after the last
  stage (keys -> sort -> run starts -> scan -> ``scatter_gather_cells``); neighbour indices do not depend on
  a grid's cell size or origin as long as its cells are at least the radius wide (every in-radius support is
  a candidate, and candidates are ranked by (distance, index)), so the results equal the per-stage grids'.
* all conv, pooling and upsampling queries (3 S - 2 sets) run in one launch of ``multi_radius_select``; the
  grid gets the dense cell table when its key range is small (``neighbors.dense_table``), and the conv sets
  (self searches) run in the grid's cell order.
* each stage's host layout goes to the device in one int64 upload (floats as their bit patterns, read through
  a float64 view), right after the stage's read, when the queue is empty.

Unusual inputs (no points, points needing a gradient, limits above the largest compiled capacity, a voxel key
space above 2^62) take the composed path.
"""
from __future__ import annotations

import math
import struct

import torch
import warp as wp

from miretr_fast.kernels import batching as kb
from miretr_fast.kernels import cell_grid as kc
from miretr_fast.kernels import grid_subsample as kg
from miretr_fast.kernels import neighbors as kn
from . import grid_subsample as gs
from . import neighbors as nb
from miretr_fast.reference.pyramid import compose

from . import runtime
from .batching import inclusive_scan, sort_pairs

def _upload(floats: list, ints: list, device: torch.device):
    """One int64 device tensor [bits of floats | ints] and its float64 view (one host-to-device copy)."""
    bits = list(struct.unpack(f"<{len(floats)}q", struct.pack(f"<{len(floats)}d", *floats))) if floats else []
    lay = torch.tensor(bits + ints, dtype=torch.int64, device=device)
    return lay, lay.view(torch.float64)


class _Fallback(Exception):
    pass


def _composed(points, lengths, num_stages, voxel_size, radii, limits):
    """The composition of the standalone Warp ops: grid_subsample per stage, then pyramid_neighbors."""
    return compose(gs.grid_subsample, nb.pyramid_neighbors, points, lengths, num_stages, voxel_size, radii, limits)


def pyramid(points: torch.Tensor, lengths: torch.Tensor, num_stages: int, voxel_size: float, radii: list,
            limits: list):
    """Stage points, lengths and conv / pooling / upsampling neighbours (validated inputs); see
    :func:`miretr_fast.ops.precompute_pyramid`."""
    if points.shape[0] == 0 or points.requires_grad or max(limits) > kn.CAPACITIES[-1]:
        return _composed(points, lengths, num_stages, voxel_size, radii, limits)
    try:
        return _fused(points.contiguous(), lengths, num_stages, voxel_size, radii, limits)
    except _Fallback:
        return _composed(points, lengths, num_stages, voxel_size, radii, limits)


def _fused(points, lengths, num_stages, voxel_size, radii, limits):
    device, b, stages = points.device, lengths.numel(), num_stages
    dtype = points.dtype
    vec = runtime.vec3_dtype(dtype)
    cpu = device.type == "cpu"
    width = 7 * b + 1  # stats block per stage: lo (B, 3) | -hi (B, 3) | sizes (B) | total
    stats = torch.full((stages * width,), math.inf, dtype=torch.float64, device=device)
    n = points.shape[0]
    cloud = torch.empty(n, dtype=torch.int32, device=device)
    chunk = 4096 if cpu else 128
    runtime.launch(kb.stage_bounds, (n + chunk - 1) // chunk,
                   [runtime.typed(points, vec), lengths, b, chunk, cloud, stats, 0], device)
    vchunk = 4096 if cpu else 32  # voxels per barycenter thread (about 4 points each)
    pts, lens, clouds, sizes, bounds = [points], [lengths], [cloud], [], []
    for s in range(stages):
        row = stats[s * width:(s + 1) * width].tolist()  # the stage's only device-to-host read
        lo = [row[3 * c:3 * c + 3] for c in range(b)]
        hi = [[-x for x in row[3 * (b + c):3 * (b + c) + 3]] for c in range(b)]
        counts = [int(x) for x in row[6 * b:7 * b]]
        n = int(row[7 * b])
        bounds.append((lo, hi, counts))
        sizes.append(n)
        if s > 0:
            pts[s] = pts[s][:n]
            clouds[s] = clouds[s][:n]
        if s == stages - 1:
            break
        v = 2.0 * voxel_size * 2**s
        origin, dims = gs._grid_geometry(lo, hi, counts, v)
        total, base = gs._key_layout(dims)
        if total >= gs._KEY_SPACE_LIMIT:
            raise _Fallback
        lay, lay_f = _upload([x for o in origin for x in o], [x for d in dims for x in d] + base, device)
        p = runtime.typed(pts[s], vec)
        keys = torch.empty(2 * n, dtype=torch.int32 if total < (1 << 31) else torch.int64, device=device)
        # int32 work buffers in one allocation (order first: the sort's buffer stays at the block's start)
        order, flags, ids, starts, out_cloud = torch.empty(6 * n + 1, dtype=torch.int32, device=device).split(
            (2 * n, n, n, n + 1, n))
        runtime.launch(kg.stage_keys, n, [p, clouds[s], lay, lay_f, b, wp.float64(v), keys, order], device)
        sort_pairs(keys, order, n, total - 1)
        runtime.launch(kb.run_starts, n, [keys, flags], device)
        inclusive_scan(flags, ids)
        gathered, out = torch.empty((2 * n, 3), dtype=dtype, device=device).split(n)  # out: upper bound
        out_lengths = torch.empty(b, dtype=torch.int64, device=device)
        runtime.launch(kg.stage_finish, max(n, b),
                       [flags, ids, order, p, lens[s], b, n, starts, runtime.typed(gathered, vec), out_lengths,
                        stats, (s + 1) * width], device)
        runtime.launch(kg.stage_barycenters, (n + vchunk - 1) // vchunk,
                       [runtime.typed(gathered, vec), order, starts, ids, n, clouds[s], b, vchunk,
                        runtime.typed(out, vec), out_cloud, stats, (s + 1) * width], device)
        pts.append(out)
        lens.append(out_lengths)
        clouds.append(out_cloud)
    conv, pool, up = _neighbors(pts, clouds, sizes, bounds, b, radii, limits)
    return pts, lens, conv, pool, up


def _neighbors(pts, clouds, sizes, bounds, b, radii, limits):
    device, dtype = pts[0].device, pts[0].dtype
    vec = runtime.vec3_dtype(dtype)
    stages = len(pts)
    start = [0]
    for n in sizes:
        start.append(start[-1] + n)
    total_n = start[-1]
    mins = [m for lo, _, _ in bounds for m in lo]
    maxs = [m for _, hi, _ in bounds for m in hi]
    counts = [c for _, _, cs in bounds for c in cs]
    cells = [radii[s] * (1.0 + 1e-4) for s in range(stages) for _ in range(b)]
    origin, cell, dims, base, total = nb._layout_lists(mins, maxs, counts, cells, nb.axis_cap(stages * b))
    # query sets: (query stage, grid stage, radius, limit); output lists conv, pool, up
    sets = [(s, s, radii[s], limits[s]) for s in range(stages)]
    sets += [(s + 1, s, radii[s], limits[s]) for s in range(stages - 1)]
    sets += [(s, s + 1, 2 * radii[s], limits[s]) for s in range(stages - 1)]
    g = stages * b
    o_cell, o_r2 = 3 * g, 4 * g
    o_dims = 4 * g + len(sets)
    o_base = o_dims + 3 * g
    o_stage = o_base + g
    o_sets = o_stage + stages + 1
    table, r2, shapes = [], [], []
    out_off = thread = 0
    for qs, gs_, r, lim in sets:
        nq = sizes[qs]
        table += [start[qs], nq, gs_, lim, sizes[gs_], out_off, thread, int(qs == gs_)]
        r2.append(r * r)
        shapes.append((out_off, nq, lim))
        out_off += nq * lim
        thread += nq
    lay, lay_f = _upload([x for o in origin for x in o] + cell + r2,
                         [x for d in dims for x in d] + base + start + table, device)
    spts = torch.cat(pts) if stages > 1 else pts[0]
    scloud = torch.cat(clouds) if stages > 1 else clouds[0]
    p = runtime.typed(spts, vec)
    keys = torch.empty(2 * total_n, dtype=torch.int64, device=device)
    order, flags, ids, cell_start = torch.empty(5 * total_n + 1, dtype=torch.int32, device=device).split(
        (2 * total_n, total_n, total_n, total_n + 1))
    runtime.launch(kc.multi_cell_keys, total_n,
                   [p, scloud, lay, lay_f, stages, b, o_cell, o_dims, o_base, o_stage, keys, order], device)
    sort_pairs(keys, order, total_n, max(total, 2) - 1)
    runtime.launch(kb.run_starts, total_n, [keys, flags], device)
    inclusive_scan(flags, ids)
    cell_keys = torch.empty(total_n, dtype=torch.int64, device=device)
    sorted_points = torch.empty((total_n, 3), dtype=dtype, device=device)
    cell_lb = nb.dense_table(total, total_n, device)
    runtime.launch(kc.scatter_gather_cells, max(total_n, cell_lb.numel()),
                   [keys, flags, ids, order, p, total_n, cell_keys, cell_start, runtime.typed(sorted_points, vec),
                    cell_lb], device)
    out = torch.empty(out_off, dtype=torch.int64, device=device)
    kernel = kn.multi_radius_select_kernel(max(limits), wp.float64 if dtype == torch.float64 else wp.float32,
                                           device.type == "cuda")
    runtime.launch(kernel, thread,
                   [p, scloud, runtime.typed(sorted_points, vec), order, lay, lay_f, b, o_cell, o_r2, o_dims, o_base,
                    o_stage, o_sets, len(sets), ids, total_n, cell_lb, cell_keys, cell_start, out], device)
    views = [v.view(nq, lim) for v, (_, nq, lim) in zip(out.split([nq * lim for _, nq, lim in shapes]), shapes)]
    return views[:stages], views[stages:2 * stages - 1], views[2 * stages - 1:]
