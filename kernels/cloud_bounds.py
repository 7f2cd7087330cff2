"""Cloud ids, approximate per-cloud bounding boxes and a non-finite count of a stacked batch, in one pass
with few, uncontended atomics.

Why not float atomics: ``batching.cloud_ids_and_bounds`` folds float64 min/max with atomics, which CUDA runs
as compare-and-swap loops; hundreds of threads on the same 6 addresses serialise (run 9 profile: ~0.1 ms at
100k points, as long as the whole radius query). Here every coordinate becomes an *ordered int32 key*
(:func:`ordered_key`: int comparison of keys = float comparison of the float32-rounded coordinates), a warp
reduces its 6 keys with one instruction each (:func:`warp_min_i32`, ``__reduce_min_sync``) and lane 0 folds
them with native int ``atomic_min`` into one of ``NUM_SLOTS`` slots (warp index mod NUM_SLOTS), so each
address sees at most N / (32 * per_lane * NUM_SLOTS) atomics. Maxima are stored as ``-key`` so one fill value
(INT32_MAX) and ``atomic_min`` serve both corners (finite keys are within +-0x7f800000: negation is exact).

The boxes are the float32-rounded bounds: exact for float32 points, within one float32 ulp for float64
ones. Grid layouts (:mod:`miretr_fast.kernels.cell_grid`) only need approximate bounds: points outside them
clamp into the edge cells, the same mapping for queries and supports, so no neighbour is lost.

Thread layout: thread ``t`` is lane ``t % 32`` of warp ``w = t // 32``, which covers points
``[w * 32 * per_lane, (w + 1) * 32 * per_lane)``; lane l takes every 32nd of them (coalesced loads). The
launch size must be a multiple of 32 so every warp is full at the warp reduction. Points of the chunk's first
cloud ``c0`` (warp-uniform) go through the reduction; the few points of later clouds in a chunk that crosses
a cloud boundary fold their own keys with per-point atomics. A non-finite point sets ``status[0]`` to 0
(an ``atomic_min`` only when one is met) and stays out of the boxes.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

NUM_SLOTS = 16
_KEY_MAX = 2147483647


@wp.func_native("""
union { float f; int i; } u;
u.f = x;
return u.i >= 0 ? u.i : (u.i ^ 0x7fffffff);
""")
def ordered_key(x: wp.float32) -> wp.int32: ...


@wp.func_native("""
union { float f; int i; } u;
u.i = k >= 0 ? k : (k ^ 0x7fffffff);
return u.f;
""")
def key_value(k: wp.int32) -> wp.float32: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
#if __CUDA_ARCH__ >= 800
return __reduce_min_sync(0xffffffffu, v);
#else
for (int o = 16; o > 0; o >>= 1) { int w = __shfl_xor_sync(0xffffffffu, v, o); v = w < v ? w : v; }
return v;
#endif
#else
return v;
#endif
""")
def warp_min_i32(v: wp.int32) -> wp.int32: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (threadIdx.x & 31) == 0;
#else
return true;
#endif
""")
def warp_leader() -> wp.bool: ...


@wp.func
def fold_keys(slots: wp.array(dtype=wp.int32), row: int, p: wp.vec3f):
    """Fold one point's keys into the 6 entries at ``row`` (min keys, then negated max keys)."""
    for d in range(3):
        key = ordered_key(p[d])
        wp.atomic_min(slots, row + d, key)
        wp.atomic_min(slots, row + 3 + d, -key)


@wp.func
def rounded(p: wp.vec3f):
    return p


@wp.func
def rounded(p: wp.vec3d):  # noqa: F811 (overload): clamped into float32 range first, so no key is +-inf
    big = wp.float64(3.4028234663852886e38)
    return wp.vec3f(wp.float32(wp.clamp(p[0], -big, big)), wp.float32(wp.clamp(p[1], -big, big)),
                    wp.float32(wp.clamp(p[2], -big, big)))


@wp.kernel
def cloud_ids_and_boxes(
    points: wp.array(dtype=Any),
    lengths: wp.array(dtype=wp.int64),
    per_lane: int,
    cloud: wp.array(dtype=wp.int32),
    slots: wp.array(dtype=wp.int32),
    status: wp.array(dtype=wp.int32),
):
    """cloud[i] = the cloud of point i (by ``lengths``, clamped to [0, B - 1] so bad lengths cannot index out
    of range); ``slots`` (NUM_SLOTS * B * 6, filled with INT32_MAX) get the ordered-key boxes (module
    docstring); status[0] = 0 (from INT32_MAX) if a point is not finite. Launch over a multiple of 32 threads."""
    t = wp.tid()
    n = points.shape[0]
    b = lengths.shape[0]
    lane = t % 32
    warp = t // 32
    begin = warp * 32 * per_lane
    c0 = int(0)
    end0 = lengths[0]
    while c0 < b - 1 and end0 <= wp.int64(begin):  # cloud of the chunk's first point (warp-uniform)
        c0 += 1
        end0 += lengths[c0]
    c = c0
    end = end0
    lo = wp.vec3i(_KEY_MAX, _KEY_MAX, _KEY_MAX)
    nhi = wp.vec3i(_KEY_MAX, _KEY_MAX, _KEY_MAX)
    slot = (warp % NUM_SLOTS) * b
    for j in range(per_lane):
        i = begin + lane + 32 * j
        if i < n:
            while c < b - 1 and wp.int64(i) >= end:
                c += 1
                end += lengths[c]
            cloud[i] = wp.int32(c)
            p = points[i]
            if wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2]):
                q = rounded(p)
                if c == c0:
                    for d in range(3):
                        key = ordered_key(q[d])
                        lo[d] = wp.min(lo[d], key)
                        nhi[d] = wp.min(nhi[d], -key)
                else:
                    fold_keys(slots, (slot + c) * 6, q)
            else:
                wp.atomic_min(status, 0, 0)  # flag: status[0] held INT32_MAX
    # every lane of the (full) warp reaches this point: reduce the chunk's first-cloud keys
    row = (slot + c0) * 6
    for d in range(3):
        m = warp_min_i32(lo[d])
        h = warp_min_i32(nhi[d])
        if warp_leader() and m != _KEY_MAX:
            wp.atomic_min(slots, row + d, m)
            wp.atomic_min(slots, row + 3 + d, h)


for _vec in (wp.vec3f, wp.vec3d):
    wp.overload(cloud_ids_and_boxes, {"points": wp.array(dtype=_vec)})


@wp.func
def slot_box(slots: wp.array(dtype=wp.int32), b: int, c: int):
    """Cloud c's box from the slots: (lo, hi) as float64 vectors, or (+inf, -inf) when it has no finite point.
    The slot loop has a constant trip count, so its loads are issued together."""
    lo = wp.vec3d(wp.float64(wp.inf), wp.float64(wp.inf), wp.float64(wp.inf))
    hi = wp.vec3d(-wp.float64(wp.inf), -wp.float64(wp.inf), -wp.float64(wp.inf))
    for d in range(3):
        m = int(_KEY_MAX)
        h = int(_KEY_MAX)
        for s in range(NUM_SLOTS):
            m = wp.min(m, int(slots[(s * b + c) * 6 + d]))
            h = wp.min(h, int(slots[(s * b + c) * 6 + 3 + d]))
        if m != _KEY_MAX:
            lo[d] = wp.float64(key_value(wp.int32(m)))
            hi[d] = wp.float64(key_value(wp.int32(-h)))
    return lo, hi
