"""Stacked-batch helpers for the bindings."""
from __future__ import annotations

import math

import torch
import warp as wp

from miretr_fast.kernels import batching as k
from . import runtime

_views: dict[tuple, wp.array] = {}
_SORT_DTYPES = {torch.int32: wp.int32, torch.int64: wp.int64, torch.float32: wp.float32, torch.float64: wp.float64}


def warp_view(t: torch.Tensor) -> wp.array:
    """A non-owning 1-D Warp array over contiguous ``t`` for Warp's utilities (sorts, scans), memoised by
    (address, size, dtype, device) like :func:`runtime.descriptor` (it keeps no reference to ``t``)."""
    dtype = _SORT_DTYPES[t.dtype]
    key = (t.data_ptr(), t.numel(), dtype, t.device)
    a = _views.get(key)
    if a is None:
        if len(_views) > 1024:
            _views.clear()
        a = wp.array(ptr=t.data_ptr(), dtype=dtype, shape=(t.numel(),), device=runtime.warp_device(t.device),
                     copy=False)
        _views[key] = a
    return a


def sort_pairs(keys: torch.Tensor, order: torch.Tensor, count: int, largest_key: int | None = None) -> None:
    """Stable radix sort of ``keys[:count]`` carrying ``order[:count]``, on torch's current stream. Both tensors
    are ``2 * count`` long (Warp's scratch space); ``largest_key`` limits the passes to the bits in use
    (None = all bits, e.g. for float keys)."""
    with runtime.torch_stream(keys.device):
        if largest_key is None:
            wp.utils.radix_sort_pairs(warp_view(keys), warp_view(order), count)
        else:
            wp.utils.radix_sort_pairs(warp_view(keys), warp_view(order), count, 0, max(1, largest_key.bit_length()))


def inclusive_scan(values: torch.Tensor, out: torch.Tensor) -> None:
    """``out`` = inclusive prefix sum of int32 ``values``, on torch's current stream."""
    with runtime.torch_stream(values.device):
        wp.utils.array_scan(warp_view(values), warp_view(out), inclusive=True)


def offsets(lengths: torch.Tensor) -> torch.Tensor:
    """(B + 1,) int64 exclusive prefix sum of ``lengths``."""
    out = torch.zeros(lengths.numel() + 1, dtype=torch.int64, device=lengths.device)
    torch.cumsum(lengths, 0, out=out[1:])
    return out


def cloud_ids_and_bounds(points: torch.Tensor, lengths: torch.Tensor, offs: torch.Tensor | None = None):
    """Cloud id of every point and each cloud's bounding box, in one chunked pass.

    Returns ``cloud`` (N,) int32 and ``lo``, ``hi`` (B, 3) float64 on the device (+inf / -inf for empty
    clouds).
    """
    device, n, b = points.device, points.shape[0], lengths.numel()
    cloud = torch.empty(n, dtype=torch.int32, device=device)
    lo = torch.full((b, 3), math.inf, dtype=torch.float64, device=device)
    hi = torch.full((b, 3), -math.inf, dtype=torch.float64, device=device)
    chunk = 4096 if device.type == "cpu" else 128  # CPU: few long loops; CUDA: enough threads, few atomics
    runtime.launch(
        k.cloud_ids_and_bounds, (n + chunk - 1) // chunk,
        [runtime.typed(points, runtime.vec3_dtype(points.dtype)), offsets(lengths) if offs is None else offs, b,
         chunk, cloud, lo, hi],
        device,
    )
    return cloud, lo, hi


def run_starts(keys: torch.Tensor, flags: torch.Tensor) -> None:
    """flags[j] = 1 (int32) where a run of equal keys starts in the sorted ``keys``, else 0."""
    runtime.launch(k.run_starts, keys.numel(), [keys, flags], keys.device)
