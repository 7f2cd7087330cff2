"""``grid_subsample`` on Warp: a sort-based voxel grouping with a torch autograd backward.

Inputs are already validated by :func:`miretr_fast.ops.grid_subsample`. All buffers are torch tensors viewed
by Warp without copies; everything runs on torch's current stream. Two small device-to-host reads happen per
call: the per-cloud voxel extents (to choose the key packing) and the number of occupied voxels (to size the
output).
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import grid_subsample as k
from . import runtime
from .batching import cloud_ids

_KEY_SPACE_LIMIT = 1 << 62


def _sort_pairs(keys: torch.Tensor, order: torch.Tensor, count: int, bits: int) -> None:
    """Stable radix sort of keys[:count] with order[:count] (both allocated 2 * count long)."""
    wp.utils.radix_sort_pairs(runtime.wp_array(keys), runtime.wp_array(order), count, 0, max(1, bits))


def _group_voxels(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
    """Sort points by (cloud, voxel) and return (order, starts, cloud, voxel count)."""
    device, n, b = points.device, points.shape[0], lengths.numel()
    vec = runtime.vec3_dtype(points.dtype)
    pts = runtime.wp_array(points, vec)
    cloud = cloud_ids(lengths, n)
    wcloud = runtime.wp_array(cloud)
    mins = torch.full((b, 3), float("inf"), dtype=torch.float64, device=device)
    runtime.launch(k.cloud_min, n, [pts, wcloud, runtime.wp_array(mins)], device)
    extent = torch.zeros((b, 3), dtype=torch.float64, device=device)
    v = wp.float64(voxel_size)
    runtime.launch(k.cloud_extent, n, [pts, wcloud, runtime.wp_array(mins), v, runtime.wp_array(extent)], device)
    ext = extent.cpu()
    if bool((ext > k.INDEX_LIMIT).any()):
        raise ValueError(
            f"voxel_size={voxel_size} is too small for the extent of the clouds (more than 4e18 voxels per axis)"
        )
    index = torch.empty((n, 3), dtype=torch.int64, device=device)
    runtime.launch(k.voxel_index, n, [pts, wcloud, runtime.wp_array(mins), v, runtime.wp_array(index)], device)

    dims = (ext.to(torch.int64) + 1).tolist()
    sizes = [dx * dy * dz for dx, dy, dz in dims]  # Python ints: exact, no overflow
    total = sum(sizes)
    keys = torch.empty(2 * n, dtype=torch.int64, device=device)
    order = torch.empty(2 * n, dtype=torch.int32, device=device)
    windex = runtime.wp_array(index)
    with runtime.torch_stream(device):
        if total < _KEY_SPACE_LIMIT:
            base = [0]
            for s in sizes[:-1]:
                base.append(base[-1] + s)
            dims_t = torch.tensor(dims, dtype=torch.int64).to(device)
            base_t = torch.tensor(base, dtype=torch.int64).to(device)
            runtime.launch(
                k.pack_keys,
                n,
                [windex, wcloud, runtime.wp_array(dims_t), runtime.wp_array(base_t), runtime.wp_array(keys),
                 runtime.wp_array(order)],
                device,
            )
            _sort_pairs(keys, order, n, max(total - 1, 1).bit_length())
        else:
            # Key space too large for one 64-bit key: stable LSD passes over x, y, z, then the cloud.
            runtime.launch(k.iota, n, [runtime.wp_array(order)], device)
            for component in range(4):
                top = b - 1 if component == 3 else max(d[component] for d in dims) - 1
                runtime.launch(
                    k.gather_component, n,
                    [windex, wcloud, component, runtime.wp_array(order[:n]), runtime.wp_array(keys)], device,
                )
                _sort_pairs(keys, order, n, max(top, 1).bit_length())
        order = order[:n]
        flags = torch.empty(n, dtype=torch.int32, device=device)
        wflags = runtime.wp_array(flags)
        runtime.launch(k.mark_voxel_starts, n, [runtime.wp_array(order), windex, wcloud, wflags], device)
        voxel_id = torch.empty(n, dtype=torch.int32, device=device)
        wp.utils.array_scan(wflags, runtime.wp_array(voxel_id), inclusive=True)
    m = int(voxel_id[-1])
    starts = torch.empty(m + 1, dtype=torch.int32, device=device)
    starts[m] = n
    runtime.launch(k.voxel_starts, n, [wflags, runtime.wp_array(voxel_id), runtime.wp_array(starts)], device)
    return order, starts, cloud, m


def _forward(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
    device, n, b = points.device, points.shape[0], lengths.numel()
    out_lengths = torch.zeros(b, dtype=torch.int64, device=device)
    if n == 0:
        empty = points.new_zeros((0, 3))
        return empty, out_lengths, torch.zeros(0, dtype=torch.int64, device=device), torch.zeros(0, dtype=torch.int32, device=device)
    order, starts, cloud, m = _group_voxels(points, lengths, voxel_size)
    vec = runtime.vec3_dtype(points.dtype)
    out = torch.empty((m, 3), dtype=points.dtype, device=device)
    counts = torch.empty(m, dtype=torch.int32, device=device)
    inverse = torch.empty(n, dtype=torch.int64, device=device)
    runtime.launch(
        k.voxel_barycenters,
        m,
        [runtime.wp_array(points, vec), runtime.wp_array(order), runtime.wp_array(starts), runtime.wp_array(cloud),
         runtime.wp_array(out, vec), runtime.wp_array(counts), runtime.wp_array(inverse), runtime.wp_array(out_lengths)],
        device,
    )
    return out, out_lengths, inverse, counts


class GridSubsampleFunction(torch.autograd.Function):
    """Autograd wrapper: forward on Warp, backward = gradient of the voxel mean (a Warp kernel)."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
        out, out_lengths, inverse, counts = _forward(points, lengths, voxel_size)
        ctx.save_for_backward(inverse, counts)
        ctx.mark_non_differentiable(out_lengths)
        return out, out_lengths

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor, _grad_lengths):
        inverse, counts = ctx.saved_tensors
        n = inverse.numel()
        grad_out = grad_out.contiguous()
        grad_points = torch.empty((n, 3), dtype=grad_out.dtype, device=grad_out.device)
        vec = runtime.vec3_dtype(grad_out.dtype)
        runtime.launch(
            k.barycenter_grad,
            n,
            [runtime.wp_array(grad_out, vec), runtime.wp_array(inverse), runtime.wp_array(counts),
             runtime.wp_array(grad_points, vec)],
            grad_out.device,
        )
        return grad_points, None, None


def grid_subsample(points: torch.Tensor, lengths: torch.Tensor, voxel_size: float):
    """Warp implementation of :func:`miretr_fast.ops.grid_subsample` (validated inputs)."""
    return GridSubsampleFunction.apply(points.contiguous(), lengths, voxel_size)
