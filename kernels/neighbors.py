"""Capped radius search and kNN over a :mod:`miretr_fast.kernels.cell_grid` grid: one thread per query.

Each query scans the cells around its own (the 3x3x3 stencil for radius search, whose cells are at least
``radius`` wide; growing Chebyshev rings for kNN), one x-run of cells per (iy, iz) row (:func:`cell_run`: two
loads from the grid's dense cell table, or two binary searches without one), and keeps the closest ``limit``
candidates in a fixed-size sorted local array by insertion, ordered by (squared distance, support index), so
ties go to the smaller index and the result does not depend on the scan order. kNN stops after ring R once it
holds k candidates and the k-th squared distance is below the squared distance from the query to any cell
outside the rings seen (with a small relative safety margin), or when the rings cover the whole grid.

Top-k layout. The local arrays ``dd`` / ``ii`` have a compile-time capacity ``cap`` (the smallest compiled
power of two >= limit); the first ``cap - limit`` entries hold a sentinel (-inf, -1) that no candidate beats,
the other ``limit`` the best candidates so far in ascending order, empty ones (inf, INT32_MAX) that every
candidate beats. So the current ``limit``-th best is always entry ``cap - 1`` (a constant index): a candidate
is inserted iff it beats that entry, and the result row is entries ``cap - limit ..`` (index INT32_MAX =
padding). Up to a cut-off capacity (``UNROLL_MAX_CAP`` for radius search, ``KNN_UNROLL_MAX_CAP`` for kNN) the
insertion is unrolled at compile time: from p = cap - 1 down to 1, entry p becomes entry p - 1 if the
candidate beats that, else the candidate if it beats entry p, else stays; then entry 0. Every index is then a
constant and every step two selects, so on CUDA ``dd`` / ``ii`` live in registers instead of local memory
(it is written inline in each kernel: a Warp function would take and return the arrays by value). Larger
capacities (only for large limits), and every capacity on CPU, use a shifting loop with runtime indices,
which stops at the insertion point (on CUDA, large arrays would spill anyway). Both variants give the same
result; each (capacity, scalar, variant) is its own kernel.

Query order. ``q_order`` (int32, empty = identity) maps thread t to the query it processes: for a self search
(queries are the supports) the bindings pass the grid's ``sorted_index``, so neighbouring threads take
neighbouring points in cell order and scan the same cells (coherent loads, similar loop lengths on CUDA); each
query still reads its own point and cloud and writes its own output row.

The kernels are built on first use, per (capacity, scalar type), each in its own Warp module
(``radius_select_kernel``, ``knn_select_kernel``, ``multi_radius_select_kernel`` pick one): a call compiles only
the capacity it needs. Squared distances are ``dx*dx + dy*dy + dz*dz`` of coordinate differences in the points' dtype with FMA contraction off, exactly the sequence the torch reference
computes, so the two agree bit for bit.
"""
import functools
import os
from typing import Any

import warp as wp

from .cell_grid import (GRID_UNUSABLE, cell_and_gaps, cell_coord, cell_run, face_gap, flat_cell_run,
                        trim_reach2, trimmed_x_run)

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

CAPACITIES = (16, 32, 64, 128, 256, 512, 1024)
# Largest capacity with the compile-time-unrolled (register) top-k insertion, for the radius kernels
# (radius_select, multi_radius_select) and for kNN. ptxas for sm_90 (tools/check_cuda_compile-style AOT
# build): radius cap 64 fits in 252 registers without spills (float32), while the kNN kernel, with its ring
# bookkeeping, spills over 1 KB per thread at cap 64 but not at 32 (float32; float64 spills 96 bytes). The
# environment variables let a GPU run A/B the cut-off without editing code (read once, at import).
UNROLL_MAX_CAP = int(os.environ.get("MIRETR_FAST_UNROLL_MAX_CAP", "64"))
KNN_UNROLL_MAX_CAP = int(os.environ.get("MIRETR_FAST_KNN_UNROLL_MAX_CAP", "32"))
# On CPU the shifting loop is faster (it stops at the insertion point and the arrays sit in cache: measured
# 1.3-2x faster than the unrolled sweep at limit 32 / 64), so CPU launches use it; tests set this to run the
# unrolled kernels on CPU too.
UNROLL_ON_CPU = False
_OPTIONS = {"enable_backward": False, "fuse_fp": False}
_EMPTY = 2147483647  # index of an empty top-k entry (INT32_MAX: beaten by every real candidate on ties)


@wp.func
def sq_dist(a: Any, b: Any):
    d = a - b
    return d[0] * d[0] + d[1] * d[1] + d[2] * d[2]


@wp.func
def beats(d: Any, i: wp.int32, e: Any, f: wp.int32):
    """(d, i) ranks before (e, f): smaller squared distance, ties by smaller index."""
    return d < e or (d == e and i < f)


@wp.func
def query_of(q_order: wp.array(dtype=wp.int32), t: int):
    """The query thread t processes: q_order[t], or t when q_order is empty."""
    if q_order.shape[0] > 0:
        return int(q_order[t])
    return t


@wp.kernel
def radius_count(
    q_points: wp.array(dtype=Any),
    q_cloud: wp.array(dtype=wp.int32),
    q_order: wp.array(dtype=wp.int32),
    sorted_points: wp.array(dtype=Any),
    origin: wp.array2d(dtype=wp.float64),
    cell: wp.array(dtype=wp.float64),
    dims: wp.array2d(dtype=wp.int64),
    base: wp.array(dtype=wp.int64),
    cell_lb: wp.array(dtype=wp.int32),
    cell_keys: wp.array(dtype=wp.int64),
    cell_start: wp.array(dtype=wp.int32),
    num_cells: wp.array(dtype=wp.int32),
    r2: Any,
    counts: wp.array(dtype=wp.int64),
):
    """counts[q] = number of same-cloud supports with squared distance < r2 (no cap)."""
    ncell = num_cells[0]
    if ncell == GRID_UNUSABLE:
        return
    qi = query_of(q_order, wp.tid())
    q = q_points[qi]
    c = q_cloud[qi]
    total = wp.int64(0)
    if dims[c, 0] > wp.int64(0):
        h = cell[c]
        cx, bx, ax = cell_and_gaps(wp.float64(q[0]), origin[c, 0], h, dims[c, 0])
        cy, by, ay = cell_and_gaps(wp.float64(q[1]), origin[c, 1], h, dims[c, 1])
        cz, bz, az = cell_and_gaps(wp.float64(q[2]), origin[c, 2], h, dims[c, 2])
        reach2 = trim_reach2(wp.float64(r2), h)
        nx = int(dims[c, 0])
        for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(dims[c, 2]) - 1) + 1):
            gz = face_gap(iz, cz, bz, az)
            for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(dims[c, 1]) - 1) + 1):
                gy = face_gap(iy, cy, by, ay)
                g2 = gy * gy + gz * gz
                if g2 < reach2:  # rows and x-neighbours out of reach are skipped (cell_grid.TRIM_SLACK)
                    x0, x1 = trimmed_x_run(cx, nx, bx, ax, g2, reach2)
                    run = cell_run(c, x0, x1, iy, iz, dims, base, cell_lb, cell_keys, cell_start, ncell)
                    for j in range(run[0], run[1]):
                        if sq_dist(q, sorted_points[j]) < r2:
                            total += wp.int64(1)
    counts[qi] = total


for _vec, _s in ((wp.vec3f, wp.float32), (wp.vec3d, wp.float64)):
    _pts = wp.array(dtype=_vec)
    wp.overload(radius_count, {"q_points": _pts, "sorted_points": _pts, "r2": _s})


def _options(cap: int, unrolled: bool) -> dict:
    """Module options of a capacity's kernel: unrolled ones let their ``range(cap)`` loops unroll."""
    if unrolled:
        return dict(_OPTIONS, max_unroll=max(cap, 16))
    return dict(_OPTIONS)


# Staged radius selection: in-range candidates are first appended to a per-thread local-memory buffer of
# STAGE_SIZE entries (a store each), and only after the cell scan are they inserted into the register top-k,
# all lanes of a warp inserting together. With the insertion inside the scan, lanes take the insertion branch
# at different candidates, so a warp pays the cap-long insertion at almost every candidate any lane inserts
# (divergence); staged, it pays it once per buffered candidate. A full buffer is inserted and the scan resumes
# (exact in any order: the top-k is a total order with ties by index).
# H100, run 11 (bench_neighbors, 100k / 1M points on two sphere shells, ~40 neighbours in range): staged is
# 26 % / 34 % faster at limit 64, even at 32, and 18 % / 29 % slower at 16 (a 16-long insertion is cheap
# enough that the buffer's local-memory traffic costs more than the divergence it saves). Run 12 (trimmed
# stencils) again: staged 0.467 vs direct 0.521 ms at 100k and limit 32, 2.40 vs 3.22 ms at 1M. So CUDA radius
# searches use it from capacity STAGED_MIN_CAP (bench A/B labels "warp-staged" / "warp-direct").
STAGE_SIZE = 64
STAGED_MIN_CAP = 32
# The staged kernels' common case, a query whose in-range candidates all fit the buffer (~40 on the benchmark
# cloud at limit 64): sort the buffer (an insertion sort, ~n^2/4 compare-moves in local memory) and writes
# it out instead of inserting every entry into the cap-long register list (cap compares and 4 selects each).
# Used from capacity STAGED_SORT_MIN_CAP; not yet measured on a GPU (bench label "warp-staged-sort"), so off.
# ptxas sm_90, float32: 148 registers against 120 at capacity 32, 216 against 248 at 64.
STAGED_SORT_MIN_CAP = 1 << 30
# The buffered kernel (:func:`_make_radius_buffered`: no register top-k at all, float32, capacities <=
# STAGE_SIZE) from this capacity; not yet measured on a GPU (bench label "warp-buffered"), so off.
BUFFERED_MIN_CAP = 1 << 30
# The two-launch family (:mod:`kernels.radius_rows`: an unsorted scan into the output rows, then a warp sorts
# each row; float32, capacities 32 and 64) from this capacity. H100, run 16 (100k points, side by side): at
# limit 64 0.426 ms against the register kernel's 0.570 and HashGrid's 0.512; at limit 32 it loses (0.524 vs
# 0.448), so it serves capacity 64 only. MIRETR_FAST_ROWS_MIN_CAP sets it for a whole process.
ROWS_MIN_CAP = int(os.environ.get("MIRETR_FAST_ROWS_MIN_CAP", "64"))


def _make_insert(cap: int, scalar):
    """The unrolled register insertion of (d2, idx) into the sorted (dd, ii), as a function returning them
    (inlined by the compiler, so the arrays stay in registers)."""
    dvec = wp.types.vector(length=cap, dtype=scalar)
    ivec = wp.types.vector(length=cap, dtype=wp.int32)
    last = cap - 1

    @wp.func
    def insert_sorted(dd: dvec, ii: ivec, d2: scalar, idx: wp.int32):
        if beats(d2, idx, dd[last], ii[last]):
            hi = bool(True)  # (d2, idx) beats entry p (rows are sorted: once false, false below too)
            for p in range(last, 0, -1):
                lo = beats(d2, idx, dd[p - 1], ii[p - 1])
                dd[p] = wp.where(lo, dd[p - 1], wp.where(hi, d2, dd[p]))
                ii[p] = wp.where(lo, ii[p - 1], wp.where(hi, idx, ii[p]))
                hi = lo
            dd[0] = wp.where(hi, d2, dd[0])
            ii[0] = wp.where(hi, idx, ii[0])
        return dd, ii

    return insert_sorted


@functools.cache  # built on first use: building every variant at import took ~1.4 s per process
def _make_radius(cap: int, scalar, unrolled: bool, staged: bool = False, sort_buffer: bool = False):
    """radius_select for one capacity and scalar type: the shifting-loop or the unrolled insertion inside the
    cell scan (written out: as a function call it costs registers, ptxas sm_90), or with ``staged`` (unrolled
    only) the staged insertion after the scan (see STAGE_SIZE). With ``sort_buffer`` (staged only), a query
    whose whole scan fits the buffer sorts the buffer instead (STAGED_SORT_MIN_CAP)."""
    vec3 = wp.types.vector(3, scalar)
    dvec = wp.types.vector(length=cap, dtype=scalar)
    ivec = wp.types.vector(length=cap, dtype=wp.int32)
    sdvec = wp.types.vector(length=STAGE_SIZE if staged else 1, dtype=scalar)
    sivec = wp.types.vector(length=STAGE_SIZE if staged else 1, dtype=wp.int32)
    insert_sorted = _make_insert(cap, scalar)
    last = cap - 1

    @wp.kernel(module="unique", module_options=_options(cap, unrolled))
    def radius_select(
        q_points: wp.array(dtype=vec3),
        q_cloud: wp.array(dtype=wp.int32),
        q_order: wp.array(dtype=wp.int32),
        sorted_points: wp.array(dtype=vec3),
        sorted_index: wp.array(dtype=wp.int32),
        origin: wp.array2d(dtype=wp.float64),
        cell: wp.array(dtype=wp.float64),
        dims: wp.array2d(dtype=wp.int64),
        base: wp.array(dtype=wp.int64),
        cell_lb: wp.array(dtype=wp.int32),
        cell_keys: wp.array(dtype=wp.int64),
        cell_start: wp.array(dtype=wp.int32),
        num_cells: wp.array(dtype=wp.int32),
        r2: scalar,
        limit: int,
        pad: wp.int64,
        out: wp.array2d(dtype=wp.int64),
    ):
        ncell = num_cells[0]
        if ncell == GRID_UNUSABLE:  # a counted grid whose keys outgrew its table: the host rebuilds
            return
        qi = query_of(q_order, wp.tid())
        q = q_points[qi]
        c = q_cloud[qi]
        off = cap - limit  # sentinel entries in front (module docstring)
        dd = dvec()
        ii = ivec()
        for p in range(cap):
            dd[p] = wp.where(p < off, scalar(-wp.inf), scalar(wp.inf))
            ii[p] = wp.where(p < off, -1, _EMPTY)
        direct = bool(False)  # the output is written (sort_buffer)
        if wp.static(staged):
            sd = sdvec()
            si = sivec()
            first = bool(True)
            nx = int(dims[c, 0])
            if nx > 0:
                ny = int(dims[c, 1])
                nz = int(dims[c, 2])
                h = cell[c]
                cx, bx, ax = cell_and_gaps(wp.float64(q[0]), origin[c, 0], h, dims[c, 0])
                cy, by, ay = cell_and_gaps(wp.float64(q[1]), origin[c, 1], h, dims[c, 1])
                cz, bz, az = cell_and_gaps(wp.float64(q[2]), origin[c, 2], h, dims[c, 2])
                reach2 = trim_reach2(wp.float64(r2), h)
                # one flat scan over the 9 rows of the stencil (row r: iz = cz - 1 + r / 3, iy = cy - 1 + r % 3),
                # resumable, so that the insertion below has a single call site (fewer registers)
                row = int(-1)
                j = int(0)
                j_end = int(0)
                done = bool(False)
                while not done:
                    buffered = int(0)
                    while buffered < STAGE_SIZE and not done:
                        if j < j_end:
                            d2 = sq_dist(q, sorted_points[j])
                            if d2 < r2:
                                sd[buffered] = d2
                                si[buffered] = sorted_index[j]
                                buffered += 1
                            j += 1
                        else:
                            row += 1
                            if row == 9:
                                done = True
                            else:
                                iz = cz - 1 + row // 3
                                iy = cy - 1 + row % 3
                                j = 0
                                j_end = 0
                                if iz >= 0 and iz < nz and iy >= 0 and iy < ny:
                                    gz = face_gap(iz, cz, bz, az)
                                    gy = face_gap(iy, cy, by, ay)
                                    g2 = gy * gy + gz * gz
                                    if g2 < reach2:  # (trimmed stencil: cell_grid.TRIM_SLACK)
                                        x0, x1 = trimmed_x_run(cx, nx, bx, ax, g2, reach2)
                                        run = cell_run(c, x0, x1, iy, iz, dims, base, cell_lb, cell_keys,
                                                       cell_start, ncell)
                                        j = run[0]
                                        j_end = run[1]
                    if wp.static(sort_buffer):
                        if first and done:
                            # every candidate is in the buffer: insertion-sort it by (d2, index) and write the
                            # closest `limit` out directly (no pass over the cap-long register list per entry)
                            for k in range(1, buffered):
                                kd = sd[k]
                                ki = si[k]
                                j = k - 1
                                while j >= 0:
                                    if beats(kd, ki, sd[j], si[j]):
                                        sd[j + 1] = sd[j]
                                        si[j + 1] = si[j]
                                        j -= 1
                                    else:
                                        break
                                sd[j + 1] = kd
                                si[j + 1] = ki
                            n = wp.min(buffered, limit)
                            for p in range(limit):
                                if p < n:
                                    out[qi, p] = wp.int64(si[p])
                                else:
                                    out[qi, p] = pad
                            direct = True
                        first = False
                    if not direct:
                        for e in range(buffered):  # all lanes of a warp insert together (the STAGE_SIZE comment)
                            dd, ii = insert_sorted(dd, ii, sd[e], si[e])
        else:
            cnt = int(0)  # real entries (the shifting loop's start; unused when unrolled)
            if dims[c, 0] > wp.int64(0):
                h = cell[c]
                cx, bx, ax = cell_and_gaps(wp.float64(q[0]), origin[c, 0], h, dims[c, 0])
                cy, by, ay = cell_and_gaps(wp.float64(q[1]), origin[c, 1], h, dims[c, 1])
                cz, bz, az = cell_and_gaps(wp.float64(q[2]), origin[c, 2], h, dims[c, 2])
                reach2 = trim_reach2(wp.float64(r2), h)
                nx = int(dims[c, 0])
                for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(dims[c, 2]) - 1) + 1):
                    gz = face_gap(iz, cz, bz, az)
                    for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(dims[c, 1]) - 1) + 1):
                        gy = face_gap(iy, cy, by, ay)
                        g2 = gy * gy + gz * gz
                        if g2 < reach2:  # rows out of reach are skipped (trimmed stencil: cell_grid.TRIM_SLACK)
                            x0, x1 = trimmed_x_run(cx, nx, bx, ax, g2, reach2)
                            run = cell_run(c, x0, x1, iy, iz, dims, base, cell_lb, cell_keys, cell_start, ncell)
                            for j in range(run[0], run[1]):
                                d2 = sq_dist(q, sorted_points[j])
                                if d2 < r2:
                                    idx = sorted_index[j]
                                    if beats(d2, idx, dd[last], ii[last]):
                                        if wp.static(unrolled):
                                            # unrolled insertion (module docstring): constant indices, two selects
                                            # per entry; hi: (d2, idx) beats entry p (rows are sorted)
                                            hi = bool(True)
                                            for p in range(last, 0, -1):
                                                lo = beats(d2, idx, dd[p - 1], ii[p - 1])
                                                dd[p] = wp.where(lo, dd[p - 1], wp.where(hi, d2, dd[p]))
                                                ii[p] = wp.where(lo, ii[p - 1], wp.where(hi, idx, ii[p]))
                                                hi = lo
                                            dd[0] = wp.where(hi, d2, dd[0])
                                            ii[0] = wp.where(hi, idx, ii[0])
                                        else:
                                            p = off + wp.min(cnt, limit - 1)
                                            while p > 0 and beats(d2, idx, dd[p - 1], ii[p - 1]):
                                                dd[p] = dd[p - 1]
                                                ii[p] = ii[p - 1]
                                                p -= 1
                                            dd[p] = d2
                                            ii[p] = idx
                                            cnt = wp.min(cnt + 1, limit)
        if not direct:
            for p in range(cap):
                if p >= off:
                    out[qi, p - off] = wp.where(ii[p] == _EMPTY, pad, wp.int64(ii[p]))

    return radius_select


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return (uint64_t(__float_as_uint(d2)) << 32) | uint64_t(uint32_t(idx));
#else
uint32_t u;
__builtin_memcpy(&u, &d2, 4);
return (uint64_t(u) << 32) | uint64_t(uint32_t(idx));
#endif
""")
def entry_key(d2: wp.float32, idx: wp.int32) -> wp.uint64:
    """(d2, idx) as one key whose unsigned order is :func:`beats`' order: d2 >= 0, so its bits order as the
    value does; the index (>= 0) breaks ties."""
    ...


@functools.cache
def _make_radius_buffered(cap: int):
    """float32 radius_select without a register top-k, for capacities up to STAGE_SIZE: in-range candidates
    are appended to a local-memory buffer of (d2, index) keys (:func:`entry_key`, one 8-byte store) during the
    scan, which is insertion-sorted once at the end (one 64-bit compare and move per step). A query with more
    than STAGE_SIZE candidates scans again, inserting into a sorted list of its closest ``limit`` by shifting
    (the "loop" insertion; few queries at MIRETR's limits), which the final sort then passes in O(limit).
    Without the cap-long register arrays the kernel holds far fewer registers (more resident warps)."""
    kvec = wp.types.vector(length=STAGE_SIZE, dtype=wp.uint64)
    low32 = wp.uint64(4294967295)

    @wp.kernel(module="unique", module_options=_options(cap, False))
    def radius_select(
        q_points: wp.array(dtype=wp.vec3f),
        q_cloud: wp.array(dtype=wp.int32),
        q_order: wp.array(dtype=wp.int32),
        sorted_points: wp.array(dtype=wp.vec3f),
        sorted_index: wp.array(dtype=wp.int32),
        origin: wp.array2d(dtype=wp.float64),
        cell: wp.array(dtype=wp.float64),
        dims: wp.array2d(dtype=wp.int64),
        base: wp.array(dtype=wp.int64),
        cell_lb: wp.array(dtype=wp.int32),
        cell_keys: wp.array(dtype=wp.int64),
        cell_start: wp.array(dtype=wp.int32),
        num_cells: wp.array(dtype=wp.int32),
        r2: wp.float32,
        limit: int,
        pad: wp.int64,
        out: wp.array2d(dtype=wp.int64),
    ):
        ncell = num_cells[0]
        if ncell == GRID_UNUSABLE:  # a counted grid whose keys outgrew its table: the host rebuilds
            return
        qi = query_of(q_order, wp.tid())
        q = q_points[qi]
        c = q_cloud[qi]
        buf = kvec()
        n = int(0)  # entries in the buffer
        nx = int(dims[c, 0])
        if nx > 0:
            h = cell[c]
            cx, bx, ax = cell_and_gaps(wp.float64(q[0]), origin[c, 0], h, dims[c, 0])
            cy, by, ay = cell_and_gaps(wp.float64(q[1]), origin[c, 1], h, dims[c, 1])
            cz, bz, az = cell_and_gaps(wp.float64(q[2]), origin[c, 2], h, dims[c, 2])
            reach2 = trim_reach2(wp.float64(r2), h)
            insert = bool(False)  # second pass: the buffer is the sorted closest-`limit` list
            scanning = bool(True)
            while scanning:
                overflow = bool(False)
                for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(dims[c, 2]) - 1) + 1):
                    gz = face_gap(iz, cz, bz, az)
                    for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(dims[c, 1]) - 1) + 1):
                        gy = face_gap(iy, cy, by, ay)
                        g2 = gy * gy + gz * gz
                        if g2 < reach2 and not overflow:  # trimmed stencil: cell_grid.TRIM_SLACK
                            x0, x1 = trimmed_x_run(cx, nx, bx, ax, g2, reach2)
                            run = cell_run(c, x0, x1, iy, iz, dims, base, cell_lb, cell_keys, cell_start, ncell)
                            for j in range(run[0], run[1]):
                                d2 = sq_dist(q, sorted_points[j])
                                if d2 < r2:
                                    key = entry_key(d2, sorted_index[j])
                                    if not insert:
                                        if n == STAGE_SIZE:
                                            overflow = True
                                            break
                                        buf[n] = key
                                        n += 1
                                    elif n < limit or key < buf[limit - 1]:
                                        p = wp.min(n, limit - 1)
                                        while p > 0:
                                            if key < buf[p - 1]:
                                                buf[p] = buf[p - 1]
                                                p -= 1
                                            else:
                                                break
                                        buf[p] = key
                                        n = wp.min(n + 1, limit)
                scanning = False
                if overflow:  # more candidates than the buffer holds: scan again, inserting
                    insert = True
                    scanning = True
                    n = 0
        # insertion sort of the buffer (a sorted second-pass list passes in O(n))
        for k in range(1, n):
            key = buf[k]
            p = k
            while p > 0:
                if key < buf[p - 1]:
                    buf[p] = buf[p - 1]
                    p -= 1
                else:
                    break
            buf[p] = key
        m = wp.min(n, limit)
        for p in range(limit):
            if p < m:
                out[qi, p] = wp.int64(buf[p] & low32)
            else:
                out[qi, p] = pad

    return radius_select


@functools.cache
def _make_knn(cap: int, scalar, unrolled: bool):
    vec3 = wp.types.vector(3, scalar)
    dvec = wp.types.vector(length=cap, dtype=scalar)
    ivec = wp.types.vector(length=cap, dtype=wp.int32)
    last = cap - 1

    @wp.kernel(module="unique", module_options=_options(cap, unrolled))
    def knn_select(
        q_points: wp.array(dtype=vec3),
        q_cloud: wp.array(dtype=wp.int32),
        q_order: wp.array(dtype=wp.int32),
        sorted_points: wp.array(dtype=vec3),
        sorted_index: wp.array(dtype=wp.int32),
        origin: wp.array2d(dtype=wp.float64),
        cell: wp.array(dtype=wp.float64),
        dims: wp.array2d(dtype=wp.int64),
        base: wp.array(dtype=wp.int64),
        cell_lb: wp.array(dtype=wp.int32),
        cell_keys: wp.array(dtype=wp.int64),
        cell_start: wp.array(dtype=wp.int32),
        num_cells: wp.array(dtype=wp.int32),
        k: int,
        pad: wp.int64,
        out_dist: wp.array2d(dtype=scalar),
        out_index: wp.array2d(dtype=wp.int64),
    ):
        ncell = num_cells[0]
        if ncell == GRID_UNUSABLE:  # a counted grid whose keys outgrew its table: the host rebuilds
            return
        qi = query_of(q_order, wp.tid())
        q = q_points[qi]
        c = q_cloud[qi]
        off = cap - k
        dd = dvec()
        ii = ivec()
        for p in range(cap):
            dd[p] = wp.where(p < off, scalar(-wp.inf), scalar(wp.inf))
            ii[p] = wp.where(p < off, -1, _EMPTY)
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
                        # (a runtime trip count, so the loop and its insertion code are emitted once)
                        face = wp.abs(iz - cz) == ring or wp.abs(iy - cy) == ring
                        parts = wp.where(face, 1, 2)
                        for part in range(parts):
                            xa = cx - ring + 2 * ring * part
                            xb = xa
                            if face:
                                xa = wp.max(cx - ring, 0)
                                xb = wp.min(cx + ring, nx - 1)
                            ok = xa >= 0 and xb <= nx - 1 and xa <= xb
                            if ok:
                                run = cell_run(c, xa, xb, iy, iz, dims, base, cell_lb, cell_keys, cell_start, ncell)
                                for j in range(run[0], run[1]):
                                    d2 = sq_dist(q, sorted_points[j])
                                    idx = sorted_index[j]
                                    if beats(d2, idx, dd[last], ii[last]):
                                        if wp.static(unrolled):
                                            # unrolled insertion (module docstring): constant indices, two selects per entry
                                            hi = bool(True)  # (d2, idx) beats entry p (rows are sorted: once false, false below too)
                                            for p in range(last, 0, -1):
                                                lo = beats(d2, idx, dd[p - 1], ii[p - 1])
                                                dd[p] = wp.where(lo, dd[p - 1], wp.where(hi, d2, dd[p]))
                                                ii[p] = wp.where(lo, ii[p - 1], wp.where(hi, idx, ii[p]))
                                                hi = lo
                                            dd[0] = wp.where(hi, d2, dd[0])
                                            ii[0] = wp.where(hi, idx, ii[0])
                                        else:
                                            p = off + wp.min(cnt, k - 1)
                                            while p > 0 and beats(d2, idx, dd[p - 1], ii[p - 1]):
                                                dd[p] = dd[p - 1]
                                                ii[p] = ii[p - 1]
                                                p -= 1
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
                elif ii[last] != _EMPTY:  # k candidates held; entry last is the k-th
                    b = wp.max(bound, wp.float64(0.0))
                    if wp.float64(dd[last]) < b * b * wp.float64(0.99999):
                        done = True
                ring += 1
        for p in range(cap):
            if p >= off:
                if ii[p] == _EMPTY:
                    out_index[qi, p - off] = pad
                    out_dist[qi, p - off] = scalar(wp.inf)
                else:
                    out_index[qi, p - off] = wp.int64(ii[p])
                    out_dist[qi, p - off] = dd[p]

    return knn_select


@functools.cache
def _make_multi(cap: int, scalar, unrolled: bool):
    """Capped radius search of several query sets against one multi-stage grid (see
    :mod:`miretr_fast.kernels.cell_grid`, flat layout) in one launch: the pyramid's conv, pooling and
    upsampling queries of every stage. Set ``s`` is row ``lay[o_sets + 8 s:]`` = (first stacked query point,
    query count, grid stage, limit, pad value, flat output offset, first thread, self flag) and radius^2
    ``lay_f[o_r2 + s]``. A self set (its queries are its grid stage's points, flag 1) runs in cell order: its
    local thread u takes the stacked point ``sorted_index[first + u]`` (the stage's points occupy sorted
    positions [first, first + count), as keys grow with the stage). The selection per query is that of
    ``radius_select``; indices are stage-local."""
    vec3 = wp.types.vector(3, scalar)
    dvec = wp.types.vector(length=cap, dtype=scalar)
    ivec = wp.types.vector(length=cap, dtype=wp.int32)
    last = cap - 1

    @wp.kernel(module="unique", module_options=_options(cap, unrolled))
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
        cell_lb: wp.array(dtype=wp.int32),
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
        if lay[row + 7] != wp.int64(0):
            local = wp.int64(sorted_index[int(lay[row] + local)]) - lay[row]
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
        off = cap - limit
        dd = dvec()
        ii = ivec()
        for p in range(cap):
            dd[p] = wp.where(p < off, scalar(-wp.inf), scalar(wp.inf))
            ii[p] = wp.where(p < off, -1, _EMPTY)
        cnt = int(0)
        nx = lay[o_dims + 3 * c]
        if nx > wp.int64(0):
            ny = lay[o_dims + 3 * c + 1]
            nz = lay[o_dims + 3 * c + 2]
            h = lay_f[o_cell + c]
            cx, bx, ax = cell_and_gaps(wp.float64(q[0]), lay_f[3 * c], h, nx)
            cy, by, ay = cell_and_gaps(wp.float64(q[1]), lay_f[3 * c + 1], h, ny)
            cz, bz, az = cell_and_gaps(wp.float64(q[2]), lay_f[3 * c + 2], h, nz)
            reach2 = trim_reach2(wp.float64(r2), h)
            for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(nz) - 1) + 1):
                gz = face_gap(iz, cz, bz, az)
                for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(ny) - 1) + 1):
                    gy = face_gap(iy, cy, by, ay)
                    g2 = gy * gy + gz * gz
                    if g2 < reach2:  # rows out of reach are skipped (trimmed stencil: cell_grid.TRIM_SLACK)
                        x0, x1 = trimmed_x_run(cx, int(nx), bx, ax, g2, reach2)
                        run = flat_cell_run(c, x0, x1, iy, iz, lay, o_dims, o_base, cell_lb, cell_keys, cell_start,
                                            ncell)
                        for j in range(run[0], run[1]):
                            d2 = sq_dist(q, sorted_points[j])
                            if d2 < r2:
                                idx = sorted_index[j] - shift
                                if beats(d2, idx, dd[last], ii[last]):
                                    if wp.static(unrolled):
                                        # unrolled insertion (module docstring): constant indices, two selects
                                        # per entry; hi: (d2, idx) beats entry p (rows are sorted)
                                        hi = bool(True)
                                        for p in range(last, 0, -1):
                                            lo = beats(d2, idx, dd[p - 1], ii[p - 1])
                                            dd[p] = wp.where(lo, dd[p - 1], wp.where(hi, d2, dd[p]))
                                            ii[p] = wp.where(lo, ii[p - 1], wp.where(hi, idx, ii[p]))
                                            hi = lo
                                        dd[0] = wp.where(hi, d2, dd[0])
                                        ii[0] = wp.where(hi, idx, ii[0])
                                    else:
                                        p = off + wp.min(cnt, limit - 1)
                                        while p > 0 and beats(d2, idx, dd[p - 1], ii[p - 1]):
                                            dd[p] = dd[p - 1]
                                            ii[p] = ii[p - 1]
                                            p -= 1
                                        dd[p] = d2
                                        ii[p] = idx
                                        cnt = wp.min(cnt + 1, limit)
        for p in range(cap):
            if p >= off:
                out[int(dst + wp.int64(p - off))] = wp.where(ii[p] == _EMPTY, pad, wp.int64(ii[p]))

    return multi_radius_select


def capacity(limit: int) -> int:
    """The smallest compiled capacity >= limit (ValueError above the largest)."""
    for cap in CAPACITIES:
        if limit <= cap:
            return cap
    raise ValueError(f"neighbour limit {limit} exceeds the largest supported capacity {CAPACITIES[-1]}")


def _variant(limit: int, scalar, cuda: bool, cut: int) -> tuple:
    cap = capacity(limit)
    return (cap, scalar, cap <= cut and (cuda or UNROLL_ON_CPU))


def radius_select_kernel(limit: int, scalar, cuda: bool = False):
    """radius_select for ``limit``: the unrolled (register) insertion on CUDA up to UNROLL_MAX_CAP, staged
    from STAGED_MIN_CAP (or a family switched on by BUFFERED_MIN_CAP / ROWS_MIN_CAP; a
    :func:`kernels.radius_rows.is_rows_kernel` kernel takes a counts array and needs ``sort_rows`` after it)."""
    key = _variant(limit, scalar, cuda, UNROLL_MAX_CAP)
    if key[2] and ROWS_MIN_CAP <= key[0] and scalar == wp.float32:
        from . import radius_rows  # noqa: PLC0415 (it imports this module)

        if key[0] in radius_rows.CAPACITIES:
            return radius_rows.rows_kernel(key[0])
    if key[2] and BUFFERED_MIN_CAP <= key[0] <= STAGE_SIZE and scalar == wp.float32:
        return _make_radius_buffered(key[0])
    if key[2] and key[0] >= STAGED_MIN_CAP:
        return _make_radius(key[0], key[1], True, staged=True, sort_buffer=key[0] >= STAGED_SORT_MIN_CAP)
    return _make_radius(*key)


def knn_select_kernel(k: int, scalar, cuda: bool = False):
    return _make_knn(*_variant(k, scalar, cuda, KNN_UNROLL_MAX_CAP))


def multi_radius_select_kernel(limit: int, scalar, cuda: bool = False):
    return _make_multi(*_variant(limit, scalar, cuda, UNROLL_MAX_CAP))
