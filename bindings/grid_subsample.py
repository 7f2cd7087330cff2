"""``grid_subsample`` on Warp: a sort-based voxel grouping with a torch autograd backward.

Inputs are already validated by :func:`miretr_fast.ops.grid_subsample`. All buffers are torch tensors viewed
by Warp without copies; everything runs on torch's current stream. Two small device-to-host reads happen per
call: the per-cloud bounds (B x 6 floats, to choose the key packing) and the number of occupied voxels (to
size the output). On the CPU, where Warp runs a launch as one host loop, serial per-cloud kernels replace the
GPU's flag / scan / gather passes (:func:`_cpu_forward`).
"""
from __future__ import annotations

import math

import torch
from torch.autograd.function import once_differentiable
import warp as wp

from miretr_fast.kernels import grid_subsample as k
from . import runtime
from .batching import cloud_ids_and_bounds, inclusive_scan, offsets, run_starts, sort_pairs

_KEY_SPACE_LIMIT = 1 << 62
# CPU: a key space of at most this many cells per point (and at most _DENSE_MAX_CELLS) is accumulated densely
# (28 bytes a cell) instead of sorted
_DENSE_CELLS_PER_POINT = 8
_DENSE_MAX_CELLS = 1 << 24


def _grid_geometry(lo: list, hi: list, lengths: list[int], voxel_size: float):
    """Per-cloud origin (B, 3) float64 and voxel counts per axis from the host bounds (lists of Python
    floats), exactly as the reference computes them: origin = floor(min / v) * v, dims = floor((max -
    origin) / v) + 1."""
    origin, dims = [], []
    for b, n in enumerate(lengths):
        if n == 0:
            origin.append([0.0, 0.0, 0.0])
            dims.append([0, 0, 0])
            continue
        o = [math.floor(lo[b][d] / voxel_size) * voxel_size for d in range(3)]
        top = [math.floor((hi[b][d] - o[d]) / voxel_size) for d in range(3)]
        if max(top) > k.INDEX_LIMIT:
            raise ValueError(
                f"voxel_size={voxel_size} is too small for the extent of the clouds (more than 4e18 voxels per axis)"
            )
        origin.append(o)
        dims.append([int(t) + 1 for t in top])
    return origin, dims


def _key_layout(dims: list) -> tuple[int, list[int]]:
    """The batch's key space (Python ints: exact, no overflow) and each cloud's first key."""
    sizes = [dx * dy * dz for dx, dy, dz in dims]
    base = [0]
    for size in sizes[:-1]:
        base.append(base[-1] + size)
    return sum(sizes), base


def _group_voxels(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
    """Sort points by (cloud, voxel); returns (order, starts, cloud, number of voxels)."""
    device, n, b = points.device, points.shape[0], lengths.numel()
    vec = runtime.vec3_dtype(points.dtype)
    pts = runtime.typed(points, vec)
    wp_offsets = offsets(lengths)
    cloud, lo, hi = cloud_ids_and_bounds(points, lengths, wp_offsets)
    bounds = torch.cat([lo, hi, lengths.to(torch.float64)[:, None]], 1).tolist()  # one device read
    origin, dims = _grid_geometry([r[0:3] for r in bounds], [r[3:6] for r in bounds], [int(r[6]) for r in bounds],
                                  voxel_size)
    total, base = _key_layout(dims)

    origin_t = torch.tensor(origin, dtype=torch.float64).to(device)
    wcloud = cloud
    v = wp.float64(voxel_size)
    small_keys = total < (1 << 31)
    keys = torch.empty(2 * n, dtype=torch.int32 if small_keys else torch.int64, device=device)
    order = torch.empty(2 * n, dtype=torch.int32, device=device)
    flags = torch.empty(n, dtype=torch.int32, device=device)
    wflags = flags
    with runtime.torch_stream(device):
        if total < _KEY_SPACE_LIMIT:
            ints = torch.tensor([x for d in dims for x in d] + base, dtype=torch.int64).to(device)  # one copy
            dims_t, base_t = ints[:3 * b].view(b, 3), ints[3 * b:]
            runtime.launch(
                k.packed_keys, n,
                [pts, wcloud, runtime.typed(origin_t, wp.vec3d), v, runtime.typed(dims_t, wp.vec3l),
                 base_t, keys, order],
                device,
            )
            sort_pairs(keys, order, n, total - 1)
            run_starts(keys[:n], wflags)
        else:
            # Key space too large for one 64-bit key: stable LSD passes over x, y, z, then the cloud.
            index = torch.empty((n, 3), dtype=torch.int64, device=device)
            windex = index
            runtime.launch(
                k.voxel_index, n,
                [pts, wcloud, runtime.typed(origin_t, wp.vec3d), v, windex, order], device,
            )
            for component in range(4):
                top = b - 1 if component == 3 else max(d[component] for d in dims) - 1
                runtime.launch(
                    k.gather_component, n,
                    [windex, wcloud, component, order[:n], keys], device,
                )
                sort_pairs(keys, order, n, top)
            runtime.launch(k.index_run_starts, n, [order[:n], windex, wcloud, wflags], device)
        order = order[:n]
        voxel_id = torch.empty(n, dtype=torch.int32, device=device)
        inclusive_scan(flags, voxel_id)
    m = int(voxel_id[-1])
    starts = torch.empty(m + 1, dtype=torch.int32, device=device)
    starts[m] = n
    runtime.launch(k.voxel_starts, n, [wflags, voxel_id, starts], device)
    out_lengths = torch.empty(b, dtype=torch.int64, device=device)
    runtime.launch(
        k.voxels_per_cloud, b, [wp_offsets, voxel_id, out_lengths], device
    )
    return order, starts, out_lengths, m


def _cpu_forward(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float, need_inverse: bool):
    """The CPU path (kernels ``cpu_*``): per-cloud serial bounds; then, for a key space of at most
    ``_DENSE_CELLS_PER_POINT`` cells per point, dense per-cell sums in input order and one sweep over the
    cells, otherwise per-cloud keys, one sort and one sweep over the sorted runs. Same arithmetic and output
    as the generic path. Returns None when the batch's key space needs the multi-pass fallback."""
    device, n, b = points.device, points.shape[0], lengths.numel()
    vec = runtime.vec3_dtype(points.dtype)
    pts = runtime.typed(points, vec)
    offs = offsets(lengths)
    bounds = torch.empty((b, 6), dtype=torch.float64)
    runtime.launch(k.cpu_cloud_bounds, b, [pts, offs, bounds], device)
    rows = bounds.tolist()
    origin, dims = _grid_geometry([r[0:3] for r in rows], [r[3:6] for r in rows], lengths.tolist(), voxel_size)
    total, base = _key_layout(dims)
    if total >= _KEY_SPACE_LIMIT:
        return None
    origin_t = runtime.typed(torch.tensor(origin, dtype=torch.float64), wp.vec3d)
    dims_t = runtime.typed(torch.tensor(dims, dtype=torch.int64), wp.vec3l)
    base_t = torch.tensor(base, dtype=torch.int64)
    out = torch.empty((n, 3), dtype=points.dtype)  # m <= n voxels; trimmed below
    counts = torch.empty(n, dtype=torch.int32)
    inverse = torch.empty(n if need_inverse else 0, dtype=torch.int32)
    out_lengths = torch.empty(b, dtype=torch.int64)
    num_voxels = torch.empty(1, dtype=torch.int32)
    if total <= min(_DENSE_CELLS_PER_POINT * n, _DENSE_MAX_CELLS):
        cell_sum = torch.zeros((total, 3), dtype=torch.float64)
        cell_count = torch.zeros(total, dtype=torch.int32)
        keys = torch.empty(n if need_inverse else 0, dtype=torch.int32)
        runtime.launch(
            k.cpu_dense_accumulate, b,
            [pts, offs, origin_t, wp.float64(voxel_size), dims_t, base_t, int(need_inverse),
             runtime.typed(cell_sum, wp.vec3d), cell_count, keys],
            device,
        )
        runtime.launch(
            k.cpu_dense_compact, 1,
            [runtime.typed(cell_sum, wp.vec3d), cell_count, base_t, b, total, runtime.typed(out, vec), counts,
             out_lengths, num_voxels],
            device,
        )
        if need_inverse:
            runtime.launch(k.cpu_dense_inverse, 1, [keys, cell_count, n, inverse], device)
        m = int(num_voxels[0])
        return out[:m], out_lengths, inverse, counts[:m]
    keys = torch.empty(2 * n, dtype=torch.int32 if total < (1 << 31) else torch.int64)
    order = torch.empty(2 * n, dtype=torch.int32)
    runtime.launch(
        k.cpu_cloud_keys, b,
        [pts, offs, origin_t, wp.float64(voxel_size), dims_t, base_t, keys, order],
        device,
    )
    sort_pairs(keys, order, n, total - 1)
    runtime.launch(
        k.cpu_voxel_runs, 1,
        [pts, keys, order, offs, b, int(need_inverse), runtime.typed(out, vec), counts, inverse, out_lengths,
         num_voxels],
        device,
    )
    m = int(num_voxels[0])
    return out[:m], out_lengths, inverse, counts[:m]


def _forward(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float, need_inverse: bool):
    device, n, b = points.device, points.shape[0], lengths.numel()
    if n == 0:
        return (points.new_zeros((0, 3)), torch.zeros(b, dtype=torch.int64, device=device),
                torch.zeros(0, dtype=torch.int32, device=device), torch.zeros(0, dtype=torch.int32, device=device))
    if device.type == "cpu":
        result = _cpu_forward(points, lengths, voxel_size, need_inverse)
        if result is not None:
            return result
    order, starts, out_lengths, m = _group_voxels(points, lengths, voxel_size)
    vec = runtime.vec3_dtype(points.dtype)
    out = torch.empty((m, 3), dtype=points.dtype, device=device)
    counts = torch.empty(m, dtype=torch.int32, device=device)
    inverse = torch.empty(n if need_inverse else 0, dtype=torch.int32, device=device)
    runtime.launch(
        k.voxel_barycenters, m,
        [runtime.typed(points.index_select(0, order), vec), order, starts, int(need_inverse),
         runtime.typed(out, vec), counts, inverse],
        device,
    )
    return out, out_lengths, inverse, counts


class GridSubsampleFunction(torch.autograd.Function):
    """Autograd wrapper: forward on Warp; backward spreads each barycenter's gradient evenly over its voxel."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
        out, out_lengths, inverse, counts = _forward(points, lengths, voxel_size, ctx.needs_input_grad[0])
        ctx.save_for_backward(inverse, counts)
        ctx.mark_non_differentiable(out_lengths)
        return out, out_lengths

    @staticmethod
    @once_differentiable  # the backward launches Warp kernels: no graph for a second derivative
    def backward(ctx, grad_out: torch.Tensor, _grad_lengths):
        inverse, counts = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_points = torch.empty((inverse.numel(), 3), dtype=grad_out.dtype, device=grad_out.device)
        vec = runtime.vec3_dtype(grad_out.dtype)
        runtime.launch(
            k.barycenter_grad, inverse.numel(),
            [runtime.typed(grad_out, vec), inverse, counts,
             runtime.typed(grad_points, vec)],
            grad_out.device,
        )
        return grad_points, None, None


def grid_subsample(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
    """Warp implementation of :func:`miretr_fast.ops.grid_subsample` (validated inputs)."""
    return GridSubsampleFunction.apply(points.contiguous(), lengths, voxel_size)
