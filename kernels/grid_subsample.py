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

On the CPU the binding uses the serial ``cpu_*`` kernels instead (same arithmetic): per-cloud bounds, then
dense per-cell sums (``cpu_dense_*``) for a small key space or per-cloud keys, a sort and one sweep over the
sorted runs (``cpu_voxel_runs``).

Voxel indices use the same float64 operation sequence as the torch reference, so both agree bit for bit.
"""
from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})  # gradients are the bindings' torch autograd Functions

INDEX_LIMIT = 4.0e18  # the largest voxel index per axis; keeps every int64 conversion and product safe


@wp.func
def voxel_coord(x: wp.float64, origin: wp.float64, v: wp.float64):
    return wp.int64(wp.floor((x - origin) / v))


@wp.func
def widen(p: Any):
    """A float32 / float64 point as float64."""
    return wp.vec3d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]))


@wp.func
def packed_key(q: wp.vec3d, o: wp.vec3d, voxel: wp.float64, nx: wp.int64, ny: wp.int64, base: wp.int64):
    """base + ix + nx * (iy + ny * iz): orders by (cloud, z, y, x)."""
    ix = voxel_coord(q[0], o[0], voxel)
    iy = voxel_coord(q[1], o[1], voxel)
    iz = voxel_coord(q[2], o[2], voxel)
    return base + ix + nx * (iy + ny * iz)


@wp.func
def barycenter(s: wp.vec3d, count: int, like: Any):
    """The float64 sum ``s`` of ``count`` points divided by the count, in the point type of ``like``."""
    mean = s / wp.float64(count)
    q = like
    for d in range(3):
        q[d] = type(q[0])(mean[d])
    return q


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
    dim = dims[c]
    keys[i] = type(keys[i])(packed_key(widen(points[i]), origin[c], voxel, dim[0], dim[1], base[c]))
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
        s += widen(points[j])  # points arrive gathered in sorted order: each voxel reads a contiguous run
        if need_inverse != 0:
            inverse[order[j]] = v
    out[v] = barycenter(s, end - begin, out[v])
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


# ---- CPU path: Warp runs a CPU launch as one host thread looping over the thread indices, so on the CPU one
# serial loop per cloud (or over the whole sorted batch) does the work of the flag / scan / start passes above
# in a single sweep, without their per-thread dispatch and intermediate arrays.


@wp.kernel
def cpu_cloud_bounds(
    points: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    bounds: wp.array2d(dtype=wp.float64),
):
    """Thread c: bounds[c] = [min xyz, max xyz] of cloud c widened to float64 (+inf / -inf when empty)."""
    c = wp.tid()
    big = wp.float64(1.0e308) * wp.float64(10.0)  # +inf
    lo = wp.vec3d(big, big, big)
    hi = wp.vec3d(-big, -big, -big)
    for i in range(int(offsets[c]), int(offsets[c + 1])):
        q = widen(points[i])
        lo = wp.min(lo, q)
        hi = wp.max(hi, q)
    for d in range(3):
        bounds[c, d] = lo[d]
        bounds[c, 3 + d] = hi[d]


@wp.kernel
def cpu_cloud_keys(
    points: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    origin: wp.array(dtype=wp.vec3d),
    voxel: wp.float64,
    dims: wp.array(dtype=wp.vec3l),
    base: wp.array(dtype=wp.int64),
    keys: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int32),
):
    """Thread c: packed_keys for every point of cloud c."""
    c = wp.tid()
    o = origin[c]
    dim = dims[c]
    b = base[c]
    for i in range(int(offsets[c]), int(offsets[c + 1])):
        keys[i] = type(keys[i])(packed_key(widen(points[i]), o, voxel, dim[0], dim[1], b))
        order[i] = i


@wp.kernel
def cpu_voxel_runs(
    points: wp.array(dtype=Any),
    keys: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int64),
    num_clouds: int,
    need_inverse: int,
    out: wp.array(dtype=Any),
    counts: wp.array(dtype=wp.int32),
    inverse: wp.array(dtype=wp.int32),
    out_lengths: wp.array(dtype=wp.int64),
    num_voxels: wp.array(dtype=wp.int32),
):
    """One thread: walks the sorted keys once; every run of equal keys is a voxel whose float64 sum is taken in
    sorted order (the arithmetic of voxel_barycenters). Sorted positions [offsets[b], offsets[b+1]) hold cloud
    b, which gives the voxels per cloud; num_voxels[0] = m."""
    n = int(offsets[num_clouds])
    m = int(0)
    j = int(0)
    for c in range(num_clouds):
        first_voxel = m
        end_cloud = int(offsets[c + 1])
        while j < end_cloud:
            key = keys[j]
            s = wp.vec3d()
            run = int(0)
            while j < end_cloud and keys[j] == key:
                i = order[j]
                s += widen(points[i])
                if need_inverse != 0:
                    inverse[i] = m
                run += 1
                j += 1
            out[m] = barycenter(s, run, out[m])
            counts[m] = run
            m += 1
        out_lengths[c] = wp.int64(m - first_voxel)
    num_voxels[0] = m


# Dense variant for a key space of a few cells per point: no sort. Each point adds itself to its cell in input
# order, which is the order a stable sort leaves within a voxel, so the float64 sums are the same numbers.


@wp.kernel
def cpu_dense_accumulate(
    points: wp.array(dtype=Any),
    offsets: wp.array(dtype=wp.int64),
    origin: wp.array(dtype=wp.vec3d),
    voxel: wp.float64,
    dims: wp.array(dtype=wp.vec3l),
    base: wp.array(dtype=wp.int64),
    need_inverse: int,
    cell_sum: wp.array(dtype=wp.vec3d),
    cell_count: wp.array(dtype=wp.int32),
    keys: wp.array(dtype=wp.int32),
):
    """Thread c: every point of cloud c adds itself to its cell's sum and count (zero-filled arrays of the
    batch's key space); its cell key is kept when the inverse map is needed."""
    c = wp.tid()
    o = origin[c]
    dim = dims[c]
    b = base[c]
    for i in range(int(offsets[c]), int(offsets[c + 1])):
        q = widen(points[i])
        key = int(packed_key(q, o, voxel, dim[0], dim[1], b))
        cell_sum[key] = cell_sum[key] + q
        cell_count[key] = cell_count[key] + 1
        if need_inverse != 0:
            keys[i] = key


@wp.kernel
def cpu_dense_compact(
    cell_sum: wp.array(dtype=wp.vec3d),
    cell_count: wp.array(dtype=wp.int32),
    base: wp.array(dtype=wp.int64),
    num_clouds: int,
    total: int,
    out: wp.array(dtype=Any),
    counts: wp.array(dtype=wp.int32),
    out_lengths: wp.array(dtype=wp.int64),
    num_voxels: wp.array(dtype=wp.int32),
):
    """One thread: the occupied cells in key order become the voxels; an occupied cell's count is replaced by
    its voxel index (for ``cpu_dense_inverse``). Cloud c owns keys [base[c], base[c + 1])."""
    m = int(0)
    for c in range(num_clouds):
        first_voxel = m
        end = total
        if c + 1 < num_clouds:
            end = int(base[c + 1])
        for key in range(int(base[c]), end):
            run = cell_count[key]
            if run > 0:
                out[m] = barycenter(cell_sum[key], run, out[m])
                counts[m] = run
                cell_count[key] = m
                m += 1
        out_lengths[c] = wp.int64(m - first_voxel)
    num_voxels[0] = m


@wp.kernel
def cpu_dense_inverse(keys: wp.array(dtype=wp.int32), cell_voxel: wp.array(dtype=wp.int32), n: int,
                      inverse: wp.array(dtype=wp.int32)):
    for i in range(n):
        inverse[i] = cell_voxel[keys[i]]


for _vec in (wp.vec3f, wp.vec3d):
    _pts = wp.array(dtype=_vec)
    for _key in (wp.int32, wp.int64):
        wp.overload(packed_keys, {"points": _pts, "keys": wp.array(dtype=_key)})
    wp.overload(voxel_index, {"points": _pts})
    wp.overload(voxel_barycenters, {"points": _pts, "out": _pts})
    wp.overload(cpu_cloud_bounds, {"points": _pts})
    wp.overload(cpu_dense_accumulate, {"points": _pts})
    wp.overload(cpu_dense_compact, {"out": _pts})
    for _key in (wp.int32, wp.int64):
        wp.overload(cpu_cloud_keys, {"points": _pts, "keys": wp.array(dtype=_key)})
        wp.overload(cpu_voxel_runs, {"points": _pts, "keys": wp.array(dtype=_key), "out": _pts})
    wp.overload(barycenter_grad, {"grad_out": _pts, "grad_points": _pts})


# ---- fused pyramid stage (bindings/pyramid.py): same arithmetic as packed_keys / voxel_starts /
# voxels_per_cloud / voxel_barycenters, fewer launches, host layout in one flat upload ``lay`` (int64, with
# its float64 view ``lay_f``): lay_f[3c + d] = origin of cloud c, lay[3B + 3c + d] = dims, lay[6B + c] = base.


@wp.kernel
def stage_keys(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    lay: wp.array(dtype=wp.int64),
    lay_f: wp.array(dtype=wp.float64),
    num_clouds: int,
    voxel: wp.float64,
    keys: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    c = int(cloud[i])
    o = wp.vec3d(lay_f[3 * c], lay_f[3 * c + 1], lay_f[3 * c + 2])
    key = packed_key(widen(points[i]), o, voxel, lay[3 * num_clouds + 3 * c], lay[3 * num_clouds + 3 * c + 1],
                     lay[6 * num_clouds + c])
    keys[i] = type(keys[i])(key)
    order[i] = i


@wp.kernel
def stage_finish(
    flags: wp.array(dtype=wp.int32),
    voxel_id: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int32),
    points: wp.array(dtype=Any),
    lengths: wp.array(dtype=wp.int64),
    num_clouds: int,
    n: int,
    starts: wp.array(dtype=wp.int32),
    gathered: wp.array(dtype=Any),
    out_lengths: wp.array(dtype=wp.int64),
    stats: wp.array(dtype=wp.float64),
    soff: int,
):
    """voxel_starts + the sentinel starts[m] = n + the sorted gather of the points + voxels_per_cloud, and the
    next stage's sizes into its stats block (``stats[soff + 6B:]``: per-cloud sizes, then the total m)."""
    j = wp.tid()
    if j < n:
        if flags[j] == 1:
            starts[voxel_id[j] - 1] = j
        gathered[j] = points[order[j]]
        if j == n - 1:
            starts[voxel_id[j]] = n
            stats[soff + 7 * num_clouds] = wp.float64(voxel_id[j])
    if j < num_clouds:
        first = wp.int64(0)
        for b in range(j):
            first += lengths[b]
        last = first + lengths[j]
        count = wp.int64(0)
        if last > first:
            before = int(0)
            if first > wp.int64(0):
                before = voxel_id[int(first) - 1]
            count = wp.int64(voxel_id[int(last) - 1] - before)
        out_lengths[j] = count
        stats[soff + 6 * num_clouds + j] = wp.float64(count)


@wp.kernel
def stage_barycenters(
    gathered: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int32),
    starts: wp.array(dtype=wp.int32),
    voxel_id: wp.array(dtype=wp.int32),
    n: int,
    cloud: wp.array(dtype=wp.int32),
    num_clouds: int,
    chunk: int,
    out: wp.array(dtype=Any),
    out_cloud: wp.array(dtype=wp.int32),
    stats: wp.array(dtype=wp.float64),
    soff: int,
):
    """voxel_barycenters over ``chunk`` consecutive voxels per thread (launched for an upper bound of voxels:
    the count m = voxel_id[n - 1] is read on the device), plus the cloud id of every output point and the
    next stage's bounds (lo and -hi, atomic_min into +inf-filled ``stats[soff:]``, one atomic per chunk
    and cloud as in ``batching.stage_bounds``)."""
    t = wp.tid()
    m = voxel_id[n - 1]
    begin = t * chunk
    end = wp.min(begin + chunk, m)
    big = wp.float64(1.0e308)
    mn = wp.vec3d(big, big, big)
    mx = wp.vec3d(-big, -big, -big)
    seen = int(0)
    c = int(-1)
    for v in range(begin, end):
        first = starts[v]
        last = starts[v + 1]
        s = wp.vec3d()
        for j in range(first, last):
            s += widen(gathered[j])
        q = barycenter(s, last - first, out[v])
        out[v] = q
        cv = int(cloud[order[first]])
        out_cloud[v] = cv
        if cv != c:
            if seen > 0:
                for d in range(3):
                    wp.atomic_min(stats, soff + 3 * c + d, mn[d])
                    wp.atomic_min(stats, soff + 3 * num_clouds + 3 * c + d, -mx[d])
            mn = wp.vec3d(big, big, big)
            mx = wp.vec3d(-big, -big, -big)
            seen = 0
            c = cv
        qd = widen(q)
        mn = wp.min(mn, qd)
        mx = wp.max(mx, qd)
        seen += 1
    if seen > 0:
        for d in range(3):
            wp.atomic_min(stats, soff + 3 * c + d, mn[d])
            wp.atomic_min(stats, soff + 3 * num_clouds + 3 * c + d, -mx[d])


for _vec in (wp.vec3f, wp.vec3d):
    _pts = wp.array(dtype=_vec)
    for _key in (wp.int32, wp.int64):
        wp.overload(stage_keys, {"points": _pts, "keys": wp.array(dtype=_key)})
    wp.overload(stage_finish, {"points": _pts, "gathered": _pts})
    wp.overload(stage_barycenters, {"gathered": _pts, "out": _pts})
