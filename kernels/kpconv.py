"""KPConv kernels: fused gather + influence + aggregation, and its transposed scatter for the backward.

Notation: M queries, S supports, H neighbour slots per query (padding index S), K kernel points, C input
channels. The influence of support s on kernel point k of query i is
``h = max(0, 1 - |s_s - q_i - k_k| / sigma)``; it is recomputed from coordinates wherever needed, so no
(M, H, K) or (M, H, C) tensor ever exists.

* ``neighbor_scale``: one thread per query, ``scale[i] = 1 / max(1, #valid neighbours with positive feature
  row sum)`` (the row-sum flags come from torch so both backends agree on them exactly).
* ``aggregate``: one thread per (query of a chunk ``[query_start, query_start + rows)``, kernel point,
  block of 4 channels) writes ``agg[i - query_start, k, c] = scale[i] * sum_j h(i, j, k) * f[idx[i, j], c]``.
  Channel blocks are the fastest launch dimension, so a warp reads contiguous feature rows and writes
  contiguous output. A block of 4 channels
  shares each influence, cutting the redundant distance computations by 4.
* ``transpose_entries``: one thread per slot ``(i, j)`` writes the sort keys (int32 support index, S for
  padding) and values (int32 query index) that the binding stably radix-sorts into the transposed neighbour
  list: per support, its referencing queries in increasing order (a query listed once per slot naming it).
* ``scatter_features_grad``: the adjoint, for one chunk of queries. One thread per (support, block of 4
  channels) binary-searches its segment of the transposed list for the chunk's first query, walks the
  entries of queries ``< query_end`` and ADDS ``sum h * scale[i] * grad_agg[i - query_start, k, c]`` over
  them and the kernel points to ``grad_features``. Within a launch each output element is owned by one
  thread, and chunks are launched in a fixed order on one stream: deterministic, no float atomics.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})  # gradients are the bindings' torch autograd Functions

CHANNEL_BLOCK = 4


@wp.kernel
def neighbor_scale(
    neighbor_idx: wp.array2d(dtype=wp.int64),
    positive: wp.array(dtype=wp.uint8),
    num_supports: int,
    scale: wp.array(dtype=Any),
):
    i = wp.tid()
    count = int(0)
    for j in range(neighbor_idx.shape[1]):
        s = int(neighbor_idx[i, j])
        if s < num_supports:
            if positive[s] != wp.uint8(0):
                count += 1
    scale[i] = type(scale[i])(1.0) / type(scale[i])(wp.max(count, 1))


@wp.kernel
def aggregate(
    q_points: wp.array(dtype=Any),
    s_points: wp.array(dtype=Any),
    neighbor_idx: wp.array2d(dtype=wp.int64),
    features: wp.array2d(dtype=Any),
    kernel_points: wp.array(dtype=Any),
    inv_sigma: Any,
    scale: wp.array(dtype=Any),
    query_start: int,
    agg: wp.array3d(dtype=Any),
):
    r, k, b = wp.tid()
    i = query_start + r
    num_supports = s_points.shape[0]
    channels = features.shape[1]
    c0 = b * 4
    q = q_points[i]
    kp = kernel_points[k]
    one = type(inv_sigma)(1.0)
    zero = type(inv_sigma)(0.0)
    a0 = zero
    a1 = zero
    a2 = zero
    a3 = zero
    for j in range(neighbor_idx.shape[1]):
        s = int(neighbor_idx[i, j])
        if s < num_supports:
            # (s - q) - k, never s - (q + k): s - q is exact for nearby points even far from the origin
            h = one - wp.length((s_points[s] - q) - kp) * inv_sigma
            if h > zero:
                a0 += h * features[s, c0]
                if c0 + 1 < channels:
                    a1 += h * features[s, c0 + 1]
                if c0 + 2 < channels:
                    a2 += h * features[s, c0 + 2]
                if c0 + 3 < channels:
                    a3 += h * features[s, c0 + 3]
    w = scale[i]
    agg[r, k, c0] = a0 * w
    if c0 + 1 < channels:
        agg[r, k, c0 + 1] = a1 * w
    if c0 + 2 < channels:
        agg[r, k, c0 + 2] = a2 * w
    if c0 + 3 < channels:
        agg[r, k, c0 + 3] = a3 * w


@wp.kernel
def transpose_entries(
    neighbor_idx: wp.array2d(dtype=wp.int64),
    keys: wp.array(dtype=wp.int32),
    queries: wp.array(dtype=wp.int32),
):
    i, j = wp.tid()
    e = i * neighbor_idx.shape[1] + j
    keys[e] = wp.int32(neighbor_idx[i, j])
    queries[e] = wp.int32(i)


@wp.kernel
def scatter_features_grad(
    q_points: wp.array(dtype=Any),
    s_points: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    queries: wp.array(dtype=wp.int32),
    query_start: int,
    query_end: int,
    kernel_points: wp.array(dtype=Any),
    inv_sigma: Any,
    scale: wp.array(dtype=Any),
    grad_agg: wp.array3d(dtype=Any),
    grad_features: wp.array2d(dtype=Any),
):
    s, b = wp.tid()
    lo = int(offsets[s])
    hi = int(offsets[s + 1])
    if lo == hi:
        return
    if int(queries[lo]) >= query_end or int(queries[hi - 1]) < query_start:
        return
    # first entry of the segment (queries ascending) whose query is >= query_start
    top = int(offsets[s + 1])
    while lo < top:
        mid = (lo + top) // 2
        if int(queries[mid]) < query_start:
            lo = mid + 1
        else:
            top = mid
    channels = grad_features.shape[1]
    c0 = b * 4
    p = s_points[s]
    one = type(inv_sigma)(1.0)
    zero = type(inv_sigma)(0.0)
    a0 = zero
    a1 = zero
    a2 = zero
    a3 = zero
    while lo < hi:
        i = int(queries[lo])
        if i >= query_end:
            break
        r = i - query_start
        rel = p - q_points[i]
        w = scale[i]
        for k in range(kernel_points.shape[0]):
            h = one - wp.length(rel - kernel_points[k]) * inv_sigma
            if h > zero:
                hw = h * w
                a0 += hw * grad_agg[r, k, c0]
                if c0 + 1 < channels:
                    a1 += hw * grad_agg[r, k, c0 + 1]
                if c0 + 2 < channels:
                    a2 += hw * grad_agg[r, k, c0 + 2]
                if c0 + 3 < channels:
                    a3 += hw * grad_agg[r, k, c0 + 3]
        lo += 1
    # read-modify-write, not ``+=`` (which Warp compiles to an atomic): one thread owns each element
    grad_features[s, c0] = grad_features[s, c0] + a0
    if c0 + 1 < channels:
        grad_features[s, c0 + 1] = grad_features[s, c0 + 1] + a1
    if c0 + 2 < channels:
        grad_features[s, c0 + 2] = grad_features[s, c0 + 2] + a2
    if c0 + 3 < channels:
        grad_features[s, c0 + 3] = grad_features[s, c0 + 3] + a3


for _scalar, _vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
    _pts = wp.array(dtype=_vec)
    _f2 = wp.array2d(dtype=_scalar)
    _f3 = wp.array3d(dtype=_scalar)
    _f1 = wp.array(dtype=_scalar)
    wp.overload(neighbor_scale, {"scale": _f1})
    wp.overload(
        aggregate,
        {"q_points": _pts, "s_points": _pts, "features": _f2, "kernel_points": _pts, "inv_sigma": _scalar,
         "scale": _f1, "agg": _f3},
    )
    wp.overload(
        scatter_features_grad,
        {"q_points": _pts, "s_points": _pts, "kernel_points": _pts, "inv_sigma": _scalar, "scale": _f1,
         "grad_agg": _f3, "grad_features": _f2},
    )
