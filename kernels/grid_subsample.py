"""Grid subsampling kernels: per-cloud voxel indices, sort-based grouping, barycenters and their gradient.

Pipeline (launched by :mod:`miretr_fast.bindings.grid_subsample`):

1. ``cloud_min`` / ``cloud_extent``: per-cloud minimum corner and the largest voxel index per axis;
2. ``voxel_index`` + ``pack_keys``: a 64-bit key per point, ``base[cloud] + ix + nx * (iy + ny * iz)``, which
   orders by (cloud, z, y, x); when the key space of the batch does not fit in 63 bits the binding falls back
   to a stable multi-pass sort with ``gather_component`` (one pass per axis, then the cloud);
3. a radix sort of (key, point index) pairs, ``mark_voxel_starts`` + an inclusive scan give voxel ids;
4. ``voxel_barycenters``: each voxel sums its contiguous run of sorted points in float64 (deterministic: no
   float atomics) and records, per input point, its voxel (for the backward);
5. ``barycenter_grad``: d points[i] = d out[voxel(i)] / count(voxel(i)).

Voxel indices are computed in float64 exactly as the torch reference does, so both agree bit for bit.
"""
from typing import Any

import warp as wp

INDEX_LIMIT = 4.0e18  # largest voxel index per axis; keeps every int64 conversion and product safe


@wp.kernel
def cloud_min(points: wp.array(dtype=Any), cloud: wp.array(dtype=wp.int32), mins: wp.array2d(dtype=wp.float64)):
    i = wp.tid()
    p = points[i]
    c = cloud[i]
    for d in range(3):
        wp.atomic_min(mins, c, d, wp.float64(p[d]))


@wp.func
def voxel_coord(x: wp.float64, lo: wp.float64, v: wp.float64):
    # identical operation sequence to the torch reference: origin = floor(min / v) * v; floor((x - origin) / v)
    origin = wp.floor(lo / v) * v
    return wp.floor((x - origin) / v)


@wp.kernel
def cloud_extent(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    mins: wp.array2d(dtype=wp.float64),
    voxel: wp.float64,
    max_index: wp.array2d(dtype=wp.float64),
):
    i = wp.tid()
    p = points[i]
    c = cloud[i]
    for d in range(3):
        wp.atomic_max(max_index, c, d, voxel_coord(wp.float64(p[d]), mins[c, d], voxel))


@wp.kernel
def voxel_index(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    mins: wp.array2d(dtype=wp.float64),
    voxel: wp.float64,
    index: wp.array2d(dtype=wp.int64),
):
    i = wp.tid()
    p = points[i]
    c = cloud[i]
    for d in range(3):
        index[i, d] = wp.int64(voxel_coord(wp.float64(p[d]), mins[c, d], voxel))


@wp.kernel
def pack_keys(
    index: wp.array2d(dtype=wp.int64),
    cloud: wp.array(dtype=wp.int32),
    dims: wp.array2d(dtype=wp.int64),
    base: wp.array(dtype=wp.int64),
    keys: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    c = cloud[i]
    keys[i] = base[c] + index[i, 0] + dims[c, 0] * (index[i, 1] + dims[c, 1] * index[i, 2])
    order[i] = i


@wp.kernel
def gather_component(
    index: wp.array2d(dtype=wp.int64),
    cloud: wp.array(dtype=wp.int32),
    component: int,
    order: wp.array(dtype=wp.int32),
    keys: wp.array(dtype=wp.int64),
):
    """keys[j] = component of point order[j]; component 3 means the cloud id (for multi-pass sorting)."""
    j = wp.tid()
    i = order[j]
    if component == 3:
        keys[j] = wp.int64(cloud[i])
    else:
        keys[j] = index[i, component]


@wp.kernel
def iota(order: wp.array(dtype=wp.int32)):
    i = wp.tid()
    order[i] = i


@wp.kernel
def mark_voxel_starts(
    order: wp.array(dtype=wp.int32),
    index: wp.array2d(dtype=wp.int64),
    cloud: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.int32),
):
    j = wp.tid()
    if j == 0:
        flags[j] = 1
        return
    a = order[j]
    b = order[j - 1]
    same = cloud[a] == cloud[b] and index[a, 0] == index[b, 0] and index[a, 1] == index[b, 1]
    same = same and index[a, 2] == index[b, 2]
    if same:
        flags[j] = 0
    else:
        flags[j] = 1


@wp.kernel
def voxel_starts(flags: wp.array(dtype=wp.int32), voxel_id: wp.array(dtype=wp.int32), starts: wp.array(dtype=wp.int32)):
    j = wp.tid()
    if flags[j] == 1:
        starts[voxel_id[j] - 1] = j


@wp.kernel
def voxel_barycenters(
    points: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    cloud: wp.array(dtype=wp.int32),
    out: wp.array(dtype=Any),
    counts: wp.array(dtype=wp.int32),
    inverse: wp.array(dtype=wp.int64),
    out_lengths: wp.array(dtype=wp.int64),
):
    v = wp.tid()
    begin = starts[v]
    end = starts[v + 1]
    sx = wp.float64(0.0)
    sy = wp.float64(0.0)
    sz = wp.float64(0.0)
    for j in range(begin, end):
        i = order[j]
        p = points[i]
        sx += wp.float64(p[0])
        sy += wp.float64(p[1])
        sz += wp.float64(p[2])
        inverse[i] = wp.int64(v)
    n = wp.float64(end - begin)
    q = out[v]
    q[0] = type(q[0])(sx / n)
    q[1] = type(q[0])(sy / n)
    q[2] = type(q[0])(sz / n)
    out[v] = q
    counts[v] = end - begin
    wp.atomic_add(out_lengths, cloud[order[begin]], wp.int64(1))


@wp.kernel
def barycenter_grad(
    grad_out: wp.array(dtype=Any),
    inverse: wp.array(dtype=wp.int64),
    counts: wp.array(dtype=wp.int32),
    grad_points: wp.array(dtype=Any),
):
    i = wp.tid()
    v = inverse[i]
    g = grad_out[v]
    grad_points[i] = g / type(g[0])(counts[v])


for _vec in (wp.vec3f, wp.vec3d):
    _pts = wp.array(dtype=_vec)
    wp.overload(cloud_min, {"points": _pts})
    wp.overload(cloud_extent, {"points": _pts})
    wp.overload(voxel_index, {"points": _pts})
    wp.overload(voxel_barycenters, {"points": _pts, "out": _pts})
    wp.overload(barycenter_grad, {"grad_out": _pts, "grad_points": _pts})
