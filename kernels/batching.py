"""Stacked-batch helpers shared by the kernels: which cloud each point belongs to, per-cloud bounds, and the
first element of every run of equal keys in a sorted array."""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})  # gradients are the bindings' torch autograd Functions


@wp.kernel
def cloud_ids_and_bounds(
    points: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    num_clouds: int,
    chunk: int,
    cloud: wp.array(dtype=wp.int32),
    lo: wp.array2d(dtype=wp.float64),
    hi: wp.array2d(dtype=wp.float64),
):
    """Each thread scans ``chunk`` consecutive points: writes their cloud ids and folds the chunk's per-cloud
    min/max corner into ``lo``/``hi`` (B, 3) with one atomic per chunk and cloud instead of one per point
    (per-point atomics on B addresses serialise on a GPU). min/max are exact: deterministic. Clouds without
    points keep whatever ``lo``/``hi`` held (the caller fills them with +inf / -inf)."""
    t = wp.tid()
    n = wp.int64(points.shape[0])
    begin = wp.int64(t) * wp.int64(chunk)
    end = wp.min(begin + wp.int64(chunk), n)
    a = int(0)
    b = num_clouds - 1
    while a < b:  # cloud of the chunk's first point
        mid = (a + b + 1) // 2
        if offsets[mid] <= begin:
            a = mid
        else:
            b = mid - 1
    c = a
    next_start = offsets[c + 1]
    big = wp.float64(1.0e308)
    mn = wp.vec3d(big, big, big)
    mx = wp.vec3d(-big, -big, -big)
    seen = int(0)
    i = begin
    while i < end:
        while i >= next_start:  # crossing into the next cloud: flush what this chunk saw of the current one
            if seen > 0:
                for d in range(3):
                    wp.atomic_min(lo, c, d, mn[d])
                    wp.atomic_max(hi, c, d, mx[d])
            mn = wp.vec3d(big, big, big)
            mx = wp.vec3d(-big, -big, -big)
            seen = 0
            c += 1
            next_start = offsets[c + 1]
        p = points[int(i)]
        q = wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
        mn = wp.min(mn, q)
        mx = wp.max(mx, q)
        seen += 1
        cloud[int(i)] = c
        i += wp.int64(1)
    if seen > 0:
        for d in range(3):
            wp.atomic_min(lo, c, d, mn[d])
            wp.atomic_max(hi, c, d, mx[d])


@wp.kernel
def run_starts(keys: wp.array(dtype=Any), flags: wp.array(dtype=wp.int32)):
    """flags[j] = 1 where a run of equal keys begins in the sorted ``keys``, else 0."""
    j = wp.tid()
    if j == 0 or keys[j] != keys[j - 1]:
        flags[j] = 1
    else:
        flags[j] = 0


for _vec in (wp.vec3f, wp.vec3d):
    wp.overload(cloud_ids_and_bounds, {"points": wp.array(dtype=_vec)})
for _key in (wp.int32, wp.int64):
    wp.overload(run_starts, {"keys": wp.array(dtype=_key)})


@wp.kernel
def stage_bounds(
    points: wp.array(dtype=Any),
    lengths: wp.array(dtype=wp.int64),
    num_clouds: int,
    chunk: int,
    cloud: wp.array(dtype=wp.int32),
    stats: wp.array(dtype=wp.float64),
    soff: int,
):
    """:func:`cloud_ids_and_bounds` for the fused pyramid: offsets come from ``lengths`` on the fly and the
    results land in one flat float64 stats block ``stats[soff:soff + 7B + 1]`` = [lo (B, 3) | -hi (B, 3) |
    size (B) | total], so the host reads a whole stage with one copy. ``lo`` and ``-hi`` must hold +inf
    beforehand (storing -hi lets one fill value and atomic_min serve both corners; negation is exact)."""
    t = wp.tid()
    n = wp.int64(points.shape[0])
    if t == 0:
        for b in range(num_clouds):
            stats[soff + 6 * num_clouds + b] = wp.float64(lengths[b])
        stats[soff + 7 * num_clouds] = wp.float64(n)
    begin = wp.int64(t) * wp.int64(chunk)
    end = wp.min(begin + wp.int64(chunk), n)
    c = int(0)
    next_start = lengths[0]
    while c < num_clouds - 1 and next_start <= begin:  # cloud of the chunk's first point
        c += 1
        next_start += lengths[c]
    big = wp.float64(1.0e308)
    mn = wp.vec3d(big, big, big)
    mx = wp.vec3d(-big, -big, -big)
    seen = int(0)
    i = begin
    while i < end:
        while i >= next_start:  # crossing into the next cloud: flush what this chunk saw of the current one
            if seen > 0:
                for d in range(3):
                    wp.atomic_min(stats, soff + 3 * c + d, mn[d])
                    wp.atomic_min(stats, soff + 3 * num_clouds + 3 * c + d, -mx[d])
            mn = wp.vec3d(big, big, big)
            mx = wp.vec3d(-big, -big, -big)
            seen = 0
            c += 1
            next_start += lengths[c]
        p = points[int(i)]
        q = wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
        mn = wp.min(mn, q)
        mx = wp.max(mx, q)
        seen += 1
        cloud[int(i)] = c
        i += wp.int64(1)
    if seen > 0:
        for d in range(3):
            wp.atomic_min(stats, soff + 3 * c + d, mn[d])
            wp.atomic_min(stats, soff + 3 * num_clouds + 3 * c + d, -mx[d])


for _vec in (wp.vec3f, wp.vec3d):
    wp.overload(stage_bounds, {"points": wp.array(dtype=_vec)})
