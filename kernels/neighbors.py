"""Capped radius search and kNN over a :mod:`miretr_fast.kernels.cell_grid` grid: one thread per query.

Each query scans the cells around its own (the 3x3x3 stencil for radius search, whose cells are at least
``radius`` wide; growing Chebyshev rings for kNN) and keeps the closest ``limit`` candidates in a fixed-size
sorted local array by insertion, ordered by (squared distance, support index), so ties go to the smaller index
and the result does not depend on the scan order. kNN stops after ring R once it holds k candidates and the
k-th squared distance is below the squared distance from the query to any cell outside the rings seen (with a
small relative safety margin), or when the rings cover the whole grid.

The local arrays have a compile-time capacity, so :func:`select_kernels` builds one kernel per
(capacity, scalar type) in its own Warp module: a call compiles only the capacity it needs (the smallest power
of two >= the limit). Squared distances are ``dx*dx + dy*dy + dz*dz`` of coordinate differences in the points'
dtype with FMA contraction off, exactly the sequence the torch reference computes, so the two agree bit for bit.
"""
from typing import Any

import warp as wp

from .cell_grid import cell_coord, cell_run, flat_cell_run

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

CAPACITIES = (16, 32, 64, 128, 256, 512, 1024)
_OPTIONS = {"enable_backward": False, "fuse_fp": False}


@wp.func
def sq_dist(a: Any, b: Any):
    d = a - b
    return d[0] * d[0] + d[1] * d[1] + d[2] * d[2]


@wp.kernel
def radius_count(
    q_points: wp.array(dtype=Any),
    q_cloud: wp.array(dtype=wp.int32),
    sorted_points: wp.array(dtype=Any),
    origin: wp.array2d(dtype=wp.float64),
    cell: wp.array(dtype=wp.float64),
    dims: wp.array2d(dtype=wp.int64),
    base: wp.array(dtype=wp.int64),
    cell_keys: wp.array(dtype=wp.int64),
    cell_start: wp.array(dtype=wp.int32),
    num_cells: wp.array(dtype=wp.int32),
    r2: Any,
    counts: wp.array(dtype=wp.int64),
):
    """counts[t] = number of same-cloud supports with squared distance < r2 (no cap)."""
    t = wp.tid()
    q = q_points[t]
    c = q_cloud[t]
    ncell = num_cells[0]
    total = wp.int64(0)
    if dims[c, 0] > wp.int64(0):
        h = cell[c]
        cx = cell_coord(wp.float64(q[0]), origin[c, 0], h, dims[c, 0])
        cy = cell_coord(wp.float64(q[1]), origin[c, 1], h, dims[c, 1])
        cz = cell_coord(wp.float64(q[2]), origin[c, 2], h, dims[c, 2])
        x0 = wp.max(cx - 1, 0)
        x1 = wp.min(cx + 1, int(dims[c, 0]) - 1)
        for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(dims[c, 2]) - 1) + 1):
            for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(dims[c, 1]) - 1) + 1):
                run = cell_run(c, x0, x1, iy, iz, dims, base, cell_keys, cell_start, ncell)
                for j in range(run[0], run[1]):
                    if sq_dist(q, sorted_points[j]) < r2:
                        total += wp.int64(1)
    counts[t] = total


for _vec, _s in ((wp.vec3f, wp.float32), (wp.vec3d, wp.float64)):
    _pts = wp.array(dtype=_vec)
    wp.overload(radius_count, {"q_points": _pts, "sorted_points": _pts, "r2": _s})


def _make_radius(cap: int, scalar):
    vec3 = wp.types.vector(3, scalar)
    dvec = wp.types.vector(length=cap, dtype=scalar)
    ivec = wp.types.vector(length=cap, dtype=wp.int32)

    @wp.kernel(module="unique", module_options=_OPTIONS)
    def radius_select(
        q_points: wp.array(dtype=vec3),
        q_cloud: wp.array(dtype=wp.int32),
        sorted_points: wp.array(dtype=vec3),
        sorted_index: wp.array(dtype=wp.int32),
        origin: wp.array2d(dtype=wp.float64),
        cell: wp.array(dtype=wp.float64),
        dims: wp.array2d(dtype=wp.int64),
        base: wp.array(dtype=wp.int64),
        cell_keys: wp.array(dtype=wp.int64),
        cell_start: wp.array(dtype=wp.int32),
        num_cells: wp.array(dtype=wp.int32),
        r2: scalar,
        limit: int,
        pad: wp.int64,
        out: wp.array2d(dtype=wp.int64),
    ):
        t = wp.tid()
        q = q_points[t]
        c = q_cloud[t]
        ncell = num_cells[0]
        dd = dvec()
        ii = ivec()
        cnt = int(0)
        if dims[c, 0] > wp.int64(0):
            h = cell[c]
            cx = cell_coord(wp.float64(q[0]), origin[c, 0], h, dims[c, 0])
            cy = cell_coord(wp.float64(q[1]), origin[c, 1], h, dims[c, 1])
            cz = cell_coord(wp.float64(q[2]), origin[c, 2], h, dims[c, 2])
            x0 = wp.max(cx - 1, 0)
            x1 = wp.min(cx + 1, int(dims[c, 0]) - 1)
            for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(dims[c, 2]) - 1) + 1):
                for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(dims[c, 1]) - 1) + 1):
                    run = cell_run(c, x0, x1, iy, iz, dims, base, cell_keys, cell_start, ncell)
                    for j in range(run[0], run[1]):
                        d2 = sq_dist(q, sorted_points[j])
                        if d2 < r2:
                            idx = sorted_index[j]
                            last = wp.max(cnt - 1, 0)
                            better = d2 < dd[last] or (d2 == dd[last] and idx < ii[last])
                            if cnt < limit or better:
                                p = wp.min(cnt, limit - 1)
                                while p > 0:
                                    pd = dd[p - 1]
                                    pi = ii[p - 1]
                                    if pd > d2 or (pd == d2 and pi > idx):
                                        dd[p] = pd
                                        ii[p] = pi
                                        p -= 1
                                    else:
                                        break
                                dd[p] = d2
                                ii[p] = idx
                                cnt = wp.min(cnt + 1, limit)
        for p in range(limit):
            if p < cnt:
                out[t, p] = wp.int64(ii[p])
            else:
                out[t, p] = pad

    return radius_select


def _make_knn(cap: int, scalar):
    vec3 = wp.types.vector(3, scalar)
    dvec = wp.types.vector(length=cap, dtype=scalar)
    ivec = wp.types.vector(length=cap, dtype=wp.int32)

    @wp.kernel(module="unique", module_options=_OPTIONS)
    def knn_select(
        q_points: wp.array(dtype=vec3),
        q_cloud: wp.array(dtype=wp.int32),
        sorted_points: wp.array(dtype=vec3),
        sorted_index: wp.array(dtype=wp.int32),
        origin: wp.array2d(dtype=wp.float64),
        cell: wp.array(dtype=wp.float64),
        dims: wp.array2d(dtype=wp.int64),
        base: wp.array(dtype=wp.int64),
        cell_keys: wp.array(dtype=wp.int64),
        cell_start: wp.array(dtype=wp.int32),
        num_cells: wp.array(dtype=wp.int32),
        k: int,
        pad: wp.int64,
        out_dist: wp.array2d(dtype=scalar),
        out_index: wp.array2d(dtype=wp.int64),
    ):
        t = wp.tid()
        q = q_points[t]
        c = q_cloud[t]
        ncell = num_cells[0]
        dd = dvec()
        ii = ivec()
        cnt = int(0)
        if dims[c, 0] > wp.int64(0):
            h = cell[c]
            nx = int(dims[c, 0])
            ny = int(dims[c, 1])
            nz = int(dims[c, 2])
            qx = wp.float64(q[0])
            qy = wp.float64(q[1])
            qz = wp.float64(q[2])
            ox = origin[c, 0]
            oy = origin[c, 1]
            oz = origin[c, 2]
            cx = cell_coord(qx, ox, h, dims[c, 0])
            cy = cell_coord(qy, oy, h, dims[c, 1])
            cz = cell_coord(qz, oz, h, dims[c, 2])
            ring = int(0)
            done = bool(False)
            while not done:
                for iz in range(wp.max(cz - ring, 0), wp.min(cz + ring, nz - 1) + 1):
                    for iy in range(wp.max(cy - ring, 0), wp.min(cy + ring, ny - 1) + 1):
                        # shell cells of this ring: a whole x-run on the ring's faces, else its two x ends
                        face = wp.abs(iz - cz) == ring or wp.abs(iy - cy) == ring
                        for part in range(2):
                            xa = cx - ring
                            xb = cx - ring
                            if face:
                                xa = wp.max(cx - ring, 0)
                                xb = wp.min(cx + ring, nx - 1)
                            elif part == 1:
                                xa = cx + ring
                                xb = cx + ring
                            ok = xa >= 0 and xb <= nx - 1 and xa <= xb
                            if face and part == 1:
                                ok = False
                            if ok:
                                run = cell_run(c, xa, xb, iy, iz, dims, base, cell_keys, cell_start, ncell)
                                for j in range(run[0], run[1]):
                                    d2 = sq_dist(q, sorted_points[j])
                                    idx = sorted_index[j]
                                    last = wp.max(cnt - 1, 0)
                                    better = d2 < dd[last] or (d2 == dd[last] and idx < ii[last])
                                    if cnt < k or better:
                                        p = wp.min(cnt, k - 1)
                                        while p > 0:
                                            pd = dd[p - 1]
                                            pi = ii[p - 1]
                                            if pd > d2 or (pd == d2 and pi > idx):
                                                dd[p] = pd
                                                ii[p] = pi
                                                p -= 1
                                            else:
                                                break
                                        dd[p] = d2
                                        ii[p] = idx
                                        cnt = wp.min(cnt + 1, k)
                # distance from q to the nearest cell outside the rings seen (inf: the rings cover the grid)
                bound = wp.float64(wp.inf)
                if cx - ring > 0:
                    bound = wp.min(bound, qx - (ox + wp.float64(cx - ring) * h))
                if cx + ring < nx - 1:
                    bound = wp.min(bound, ox + wp.float64(cx + ring + 1) * h - qx)
                if cy - ring > 0:
                    bound = wp.min(bound, qy - (oy + wp.float64(cy - ring) * h))
                if cy + ring < ny - 1:
                    bound = wp.min(bound, oy + wp.float64(cy + ring + 1) * h - qy)
                if cz - ring > 0:
                    bound = wp.min(bound, qz - (oz + wp.float64(cz - ring) * h))
                if cz + ring < nz - 1:
                    bound = wp.min(bound, oz + wp.float64(cz + ring + 1) * h - qz)
                if bound == wp.float64(wp.inf):
                    done = True
                elif cnt == k:
                    b = wp.max(bound, wp.float64(0.0))
                    if wp.float64(dd[k - 1]) < b * b * wp.float64(0.99999):
                        done = True
                ring += 1
        for p in range(k):
            if p < cnt:
                out_index[t, p] = wp.int64(ii[p])
                out_dist[t, p] = dd[p]
            else:
                out_index[t, p] = pad
                out_dist[t, p] = scalar(wp.inf)

    return knn_select


def _make_multi(cap: int, scalar):
    """Capped radius search of several query sets against one multi-stage grid (see
    :mod:`miretr_fast.kernels.cell_grid`, flat layout) in one launch: the pyramid's conv, pooling and
    upsampling queries of every stage. Set ``s`` is row ``lay[o_sets + 8 s:]`` = (first stacked query point,
    query count, grid stage, limit, pad value, flat output offset, first thread, unused) and radius^2
    ``lay_f[o_r2 + s]``. The selection per query is that of ``radius_select``; indices are stage-local."""
    vec3 = wp.types.vector(3, scalar)
    dvec = wp.types.vector(length=cap, dtype=scalar)
    ivec = wp.types.vector(length=cap, dtype=wp.int32)

    @wp.kernel(module="unique", module_options=_OPTIONS)
    def multi_radius_select(
        q_points: wp.array(dtype=vec3),
        q_cloud: wp.array(dtype=wp.int32),
        sorted_points: wp.array(dtype=vec3),
        sorted_index: wp.array(dtype=wp.int32),
        lay: wp.array(dtype=wp.int64),
        lay_f: wp.array(dtype=wp.float64),
        num_clouds: int,
        o_cell: int,
        o_r2: int,
        o_dims: int,
        o_base: int,
        o_stage: int,
        o_sets: int,
        num_sets: int,
        cell_id: wp.array(dtype=wp.int32),
        n_sorted: int,
        cell_keys: wp.array(dtype=wp.int64),
        cell_start: wp.array(dtype=wp.int32),
        out: wp.array(dtype=wp.int64),
    ):
        t = wp.tid()
        s = int(0)
        while s < num_sets - 1 and lay[o_sets + 8 * (s + 1) + 6] <= wp.int64(t):
            s += 1
        row = o_sets + 8 * s
        local = wp.int64(t) - lay[row + 6]
        qi = int(lay[row] + local)
        gs = int(lay[row + 2])
        limit = int(lay[row + 3])
        pad = lay[row + 4]
        dst = lay[row + 5] + local * wp.int64(limit)
        r2 = scalar(lay_f[o_r2 + s])
        shift = int(lay[o_stage + gs])
        q = q_points[qi]
        c = gs * num_clouds + int(q_cloud[qi])
        ncell = cell_id[n_sorted - 1]
        dd = dvec()
        ii = ivec()
        cnt = int(0)
        nx = lay[o_dims + 3 * c]
        if nx > wp.int64(0):
            ny = lay[o_dims + 3 * c + 1]
            nz = lay[o_dims + 3 * c + 2]
            h = lay_f[o_cell + c]
            cx = cell_coord(wp.float64(q[0]), lay_f[3 * c], h, nx)
            cy = cell_coord(wp.float64(q[1]), lay_f[3 * c + 1], h, ny)
            cz = cell_coord(wp.float64(q[2]), lay_f[3 * c + 2], h, nz)
            x0 = wp.max(cx - 1, 0)
            x1 = wp.min(cx + 1, int(nx) - 1)
            for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(nz) - 1) + 1):
                for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(ny) - 1) + 1):
                    run = flat_cell_run(c, x0, x1, iy, iz, lay, o_dims, o_base, cell_keys, cell_start, ncell)
                    for j in range(run[0], run[1]):
                        d2 = sq_dist(q, sorted_points[j])
                        if d2 < r2:
                            idx = sorted_index[j] - shift
                            last = wp.max(cnt - 1, 0)
                            better = d2 < dd[last] or (d2 == dd[last] and idx < ii[last])
                            if cnt < limit or better:
                                p = wp.min(cnt, limit - 1)
                                while p > 0:
                                    pd = dd[p - 1]
                                    pi = ii[p - 1]
                                    if pd > d2 or (pd == d2 and pi > idx):
                                        dd[p] = pd
                                        ii[p] = pi
                                        p -= 1
                                    else:
                                        break
                                dd[p] = d2
                                ii[p] = idx
                                cnt = wp.min(cnt + 1, limit)
        for p in range(limit):
            if p < cnt:
                out[int(dst + wp.int64(p))] = wp.int64(ii[p])
            else:
                out[int(dst + wp.int64(p))] = pad

    return multi_radius_select


_RADIUS: dict = {}
_KNN: dict = {}
_MULTI: dict = {}
for _cap in CAPACITIES:
    for _s in (wp.float32, wp.float64):
        _RADIUS[(_cap, _s)] = _make_radius(_cap, _s)
        _KNN[(_cap, _s)] = _make_knn(_cap, _s)
        _MULTI[(_cap, _s)] = _make_multi(_cap, _s)


def capacity(limit: int) -> int:
    """The smallest compiled capacity >= limit (ValueError above the largest)."""
    for cap in CAPACITIES:
        if limit <= cap:
            return cap
    raise ValueError(f"neighbour limit {limit} exceeds the largest supported capacity {CAPACITIES[-1]}")


def radius_select_kernel(limit: int, scalar):
    return _RADIUS[(capacity(limit), scalar)]


def knn_select_kernel(k: int, scalar):
    return _KNN[(capacity(k), scalar)]


def multi_radius_select_kernel(limit: int, scalar):
    return _MULTI[(capacity(limit), scalar)]
