"""Grid subsampling kernels: per-cloud bounds, sort keys, voxel runs, barycenters and their gradient.

Pipeline (launched by :mod:`miretr_fast.bindings.grid_subsample`):

1. ``batching.cloud_ids_and_bounds``: cloud ids and per-cloud bounds in one chunked pass. The host derives the
   grid origin and the voxel extent of every cloud: floor((p - origin) / v) is monotone in p, so the largest
   index is that of the max corner.
2. ``packed_keys``: one 64-bit key per point, ``base[cloud] + ix + nx * (iy + ny * iz)``, which orders by
   (cloud, z, y, x). When the batch's key space does not fit in 62 bits the binding falls back to
   ``voxel_index`` + stable radix passes per axis and then the cloud (``gather_component``).
3. a radix sort of (key, point index) pairs limited to the key space's bit length; ``batching.run_starts`` (or
   ``index_run_starts`` for the fallback) flags the first point of every voxel; an inclusive scan numbers
   the voxels; ``voxel_starts`` records where each voxel's run begins.
4. ``voxel_barycenters``: each voxel sums its run in float64 (no float atomics: deterministic) and, when a
   gradient is needed, records per input point its voxel; ``voxels_per_cloud`` gives the output lengths.
5. ``barycenter_grad``: d points[i] = d out[voxel(i)] / count(voxel(i)).

Voxel indices use the same float64 operation sequence as the torch reference, so both agree bit for bit.
"""
from typing import Any

import warp as wp

INDEX_LIMIT = 4.0e18  # the largest voxel index per axis; keeps every int64 conversion and product safe


@wp.func
def voxel_coord(x: wp.float64, origin: wp.float64, v: wp.float64):
    return wp.int64(wp.floor((x - origin) / v))


@wp.kernel
def packed_keys(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    voxel: wp.float64,
    dims: wp.array(dtype=wp.vec3l),
    base: wp.array(dtype=wp.int64),
    keys: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int32),
):
    """int64 keys, or int32 when the binding knows the key space is below 2^31 (half the sort traffic)."""
    i = wp.tid()
    c = cloud[i]
    p = points[i]
    o = origin[c]
    ix = voxel_coord(wp.float64(p[0]), o[0], voxel)
    iy = voxel_coord(wp.float64(p[1]), o[1], voxel)
    iz = voxel_coord(wp.float64(p[2]), o[2], voxel)
    dim = dims[c]
    keys[i] = type(keys[i])(base[c] + ix + dim[0] * (iy + dim[1] * iz))
    order[i] = i


@wp.kernel
def voxel_index(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3d),
    voxel: wp.float64,
    index: wp.array2d(dtype=wp.int64),
    order: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    c = cloud[i]
    p = points[i]
    o = origin[c]
    for d in range(3):
        index[i, d] = voxel_coord(wp.float64(p[d]), o[d], voxel)
    order[i] = i


@wp.kernel
def gather_component(
    index: wp.array2d(dtype=wp.int64),
    cloud: wp.array(dtype=wp.int32),
    component: int,
    order: wp.array(dtype=wp.int32),
    keys: wp.array(dtype=wp.int64),
):
    """keys[j] = the component of point order[j]; component 3 is the cloud id (multi-pass sorting)."""
    j = wp.tid()
    i = order[j]
    if component == 3:
        keys[j] = wp.int64(cloud[i])
    else:
        keys[j] = index[i, component]


@wp.kernel
def index_run_starts(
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
    if same and index[a, 2] == index[b, 2]:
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
    need_inverse: int,
    out: wp.array(dtype=Any),
    counts: wp.array(dtype=wp.int32),
    inverse: wp.array(dtype=wp.int32),
):
    v = wp.tid()
    begin = starts[v]
    end = starts[v + 1]
    s = wp.vec3d()
    for j in range(begin, end):
        p = points[j]  # points arrive gathered in sorted order: each voxel reads a contiguous run
        s += wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))
        if need_inverse != 0:
            inverse[order[j]] = v
    s = s / wp.float64(end - begin)
    q = out[v]
    for d in range(3):
        q[d] = type(q[0])(s[d])
    out[v] = q
    counts[v] = end - begin


@wp.kernel
def voxels_per_cloud(offsets: wp.array(dtype=wp.int64), voxel_id: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int64)):
    """Sorted positions [offsets[b], offsets[b+1]) hold cloud b, so its voxel count is a difference of the
    inclusive voxel numbering at the run's two ends (no atomics)."""
    b = wp.tid()
    first = offsets[b]
    last = offsets[b + 1]
    if last == first:
        out[b] = wp.int64(0)
        return
    before = int(0)
    if first > wp.int64(0):
        before = voxel_id[int(first) - 1]
    out[b] = wp.int64(voxel_id[int(last) - 1] - before)


@wp.kernel
def barycenter_grad(
    grad_out: wp.array(dtype=Any),
    inverse: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    grad_points: wp.array(dtype=Any),
):
    i = wp.tid()
    v = inverse[i]
    g = grad_out[v]
    grad_points[i] = g / type(g[0])(counts[v])


for _vec in (wp.vec3f, wp.vec3d):
    _pts = wp.array(dtype=_vec)
    for _key in (wp.int32, wp.int64):
        wp.overload(packed_keys, {"points": _pts, "keys": wp.array(dtype=_key)})
    wp.overload(voxel_index, {"points": _pts})
    wp.overload(voxel_barycenters, {"points": _pts, "out": _pts})
    wp.overload(barycenter_grad, {"grad_out": _pts, "grad_points": _pts})
