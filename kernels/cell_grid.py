"""A sparse uniform cell grid over a stacked batch of support clouds.

Per cloud ``c`` the grid has an origin ``origin[c]`` (the cloud's minimum corner, float64), a cell size
``cell[c]`` and ``dims[c]`` cells per axis; a point's cell is ``floor((p - origin) / cell)`` (float64,
clamped to the grid: queries and supports map alike, so a clamped point loses no neighbour). Cell keys
``base[c] + ix + nx * (iy + ny * iz)`` are disjoint between clouds, so one sort of the points by key groups
every cloud's points by cell in a single launch sequence. A query scans runs of cells along x (contiguous
keys), one run per (iy, iz) row of its stencil; a run's sorted points are ``[lb(key(x0)), lb(key(x1) + 1))``
with ``lb(key)`` = the first sorted point whose cell key is >= key. Two ways to evaluate ``lb``
(:func:`grid_run`):

* dense table (the key range ``total`` over all clouds is small, a few cells per point, see
  ``bindings.grid_build.dense_table_ok``; the layout kernel's ``dense`` flag): ``cell_lb`` (int32) holds
  ``lb`` for every key, so a row costs two loads;
* sparse fallback (huge empty extents, where a table per key would blow up memory): two binary searches over
  the sorted keys (of the occupied cells with their first points, ``cell_keys`` / ``cell_start``, in the fused
  pyramid; of every sorted point, with an empty ``cell_start``, in ``bindings.grid_build``).

Builds: ``bindings.grid_build`` (radius search, kNN): ``cloud_bounds.cloud_ids_and_boxes`` ->
:func:`grid_layout` (device) -> either counting (:func:`count_cells`, a prefix sum that is the dense table,
:func:`scatter_counted`) or :func:`cell_keys_kernel` + radix sort + :func:`gather_and_table`. The fused pyramid
(``bindings.pyramid``): host layout -> :func:`multi_cell_keys` -> radix sort -> run starts + scan ->
:func:`scatter_gather_cells` (dense table by :func:`fill_dense`).
"""
from typing import Any

import warp as wp

from .cloud_bounds import slot_box

# num_cells value of a counted grid (count_cells + scatter_counted) whose key range outgrew its dense table:
# query kernels then return at once, and the host (which learns it from its one read) rebuilds by sorting
GRID_UNUSABLE = wp.constant(-2147483648)

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.func
def cell_coord(x: wp.float64, lo: wp.float64, h: wp.float64, n: wp.int64):
    """Cell index of coordinate x along one axis, clamped to [0, n - 1]."""
    f = wp.floor((x - lo) / h)
    f = wp.max(f, wp.float64(0.0))
    f = wp.min(f, wp.float64(n - wp.int64(1)))
    return wp.int32(f)


# Stencil trimming (radius queries, cells at least as wide as the radius). A query q in cell ci along an axis
# sits at gaps ``below`` / ``above`` (in cell units) from the faces of its cell; a support in a neighbouring
# row or cell is at least the squared gaps away (summed over the axes where it is not in q's cell), so rows
# and the x-neighbour cells whose gaps already reach the radius are skipped (bench cloud at 100k points: 16 %
# fewer candidates, 10 % fewer rows). The gaps are lowered by TRIM_SLACK (cell units; covers the float64
# rounding of (x - lo) / h for cell indices up to 2^20) before rounding to float32, and the squared reach
# (radius / cell)^2 is raised by 1e-5 relative (covers float32 rounding of gaps, sums, and the scalar-dtype
# distance test), so a support the distance test accepts is never skipped.
TRIM_SLACK = wp.constant(wp.float64(1.0e-9))


@wp.func
def cell_and_gaps(x: wp.float64, lo: wp.float64, h: wp.float64, n: wp.int64):
    """(:func:`cell_coord` of x, gap down to the cell's lower face, gap up to its upper face): the gaps in cell
    units, lowered by TRIM_SLACK, clipped at 0 (a query clamped into an edge cell from outside is at gap 0
    of the far side)."""
    u = (x - lo) / h
    f = wp.floor(u)
    f = wp.max(f, wp.float64(0.0))
    f = wp.min(f, wp.float64(n - wp.int64(1)))
    below = wp.max(u - f - TRIM_SLACK, wp.float64(0.0))
    above = wp.max(f + wp.float64(1.0) - u - TRIM_SLACK, wp.float64(0.0))
    return wp.int32(f), wp.float32(below), wp.float32(above)


@wp.func
def trim_reach2(r2: wp.float64, h: wp.float64):
    """(radius / cell)^2 raised by the trimming margin (see TRIM_SLACK), float32."""
    return wp.float32(r2 / (h * h) * wp.float64(1.00001))


@wp.func
def face_gap(i: int, ci: int, below: wp.float32, above: wp.float32):
    """Gap (cell units) from the query to row i along one axis: 0 in its own row, else the face gap."""
    return wp.where(i < ci, below, wp.where(i > ci, above, wp.float32(0.0)))


@wp.func
def trimmed_x_run(cx: int, nx: int, below: wp.float32, above: wp.float32, row_gap2: wp.float32,
                  reach2: wp.float32):
    """(x0, x1) of a row at squared gap ``row_gap2``: q's cell, with each x-neighbour kept only if in reach."""
    x0 = cx
    x1 = cx
    if cx > 0 and below * below + row_gap2 < reach2:
        x0 = cx - 1
    if cx < nx - 1 and above * above + row_gap2 < reach2:
        x1 = cx + 1
    return x0, x1


@wp.func
def cell_key(c: int, ix: int, iy: int, iz: int, dims: wp.array2d(dtype=wp.int64), base: wp.array(dtype=wp.int64)):
    return base[c] + wp.int64(ix) + dims[c, 0] * (wp.int64(iy) + dims[c, 1] * wp.int64(iz))


@wp.func
def lower_bound(keys: wp.array(dtype=wp.int64), n: int, key: wp.int64):
    """First position in sorted keys[0:n] whose key is >= key."""
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.func
def grid_run(
    k0: wp.int64,
    k1: wp.int64,
    cell_lb: wp.array(dtype=wp.int32),
    cell_keys: wp.array(dtype=wp.int64),
    cell_start: wp.array(dtype=wp.int32),
    num_cells: int,
):
    """Sorted-point range [begin, end) of the cells with keys k0..k1: two loads from the dense table
    ``cell_lb`` when there is one (non-empty) and ``num_cells >= 0``, else two binary searches over the
    occupied ``cell_keys`` (``num_cells`` of them, or ``-num_cells - 1``: the mark of a grid laid out on the
    trusted grid whose key range outgrew its table, see ``bindings.grid_build``). With an empty
    ``cell_start`` (grids of :func:`grid_layout` + :func:`gather_and_table`), ``cell_keys`` holds every sorted
    point's key (duplicates included): the lower bounds are then the sorted positions themselves."""
    if cell_lb.shape[0] > 0 and num_cells >= 0:
        return wp.vec2i(cell_lb[int(k0)], cell_lb[int(k1) + 1])
    count = num_cells
    if count < 0:
        count = -num_cells - 1
    a = lower_bound(cell_keys, count, k0)
    b = lower_bound(cell_keys, count, k1 + wp.int64(1))
    if cell_start.shape[0] == 0:  # cell_keys are the sorted points' own keys (grid_build): positions are direct
        return wp.vec2i(a, b)
    return wp.vec2i(cell_start[a], cell_start[b])


@wp.func
def cell_run(
    c: int,
    x0: int,
    x1: int,
    iy: int,
    iz: int,
    dims: wp.array2d(dtype=wp.int64),
    base: wp.array(dtype=wp.int64),
    cell_lb: wp.array(dtype=wp.int32),
    cell_keys: wp.array(dtype=wp.int64),
    cell_start: wp.array(dtype=wp.int32),
    num_cells: int,
):
    """Sorted-point range [begin, end) of the cells x0..x1 of row (iy, iz) of cloud c (see :func:`grid_run`)."""
    k0 = cell_key(c, x0, iy, iz, dims, base)
    return grid_run(k0, k0 + wp.int64(x1 - x0), cell_lb, cell_keys, cell_start, num_cells)


@wp.func
def fill_dense(key: int, sorted_keys: wp.array(dtype=wp.int64), n: int, cell_lb: wp.array(dtype=wp.int32)):
    """cell_lb[key] = first position in sorted_keys[0:n] whose key is >= key, if key is in the (possibly
    empty) table. Run by thread ``key`` of the scatter launch, which covers max(N, total + 1) threads, so the
    table costs no launch of its own; neighbouring threads search neighbouring keys, so their loads coincide."""
    if key < cell_lb.shape[0]:
        cell_lb[key] = wp.int32(lower_bound(sorted_keys, n, wp.int64(key)))


@wp.func
def point_key(p: Any, c: wp.int32, origin: wp.array2d(dtype=wp.float64), cell: wp.array(dtype=wp.float64),
              dims: wp.array2d(dtype=wp.int64), base: wp.array(dtype=wp.int64)):
    """The cell key of point p of cloud c."""
    h = cell[c]
    ix = cell_coord(wp.float64(p[0]), origin[c, 0], h, dims[c, 0])
    iy = cell_coord(wp.float64(p[1]), origin[c, 1], h, dims[c, 1])
    iz = cell_coord(wp.float64(p[2]), origin[c, 2], h, dims[c, 2])
    return cell_key(int(c), ix, iy, iz, dims, base)


@wp.kernel
def cell_keys_kernel(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    origin: wp.array2d(dtype=wp.float64),
    cell: wp.array(dtype=wp.float64),
    dims: wp.array2d(dtype=wp.int64),
    base: wp.array(dtype=wp.int64),
    keys: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    keys[i] = point_key(points[i], cloud[i], origin, cell, dims, base)
    order[i] = i


@wp.func
def scatter_cell(j: int, n: int, keys: wp.array(dtype=wp.int64), flags: wp.array(dtype=wp.int32),
                 cell_id: wp.array(dtype=wp.int32), cell_keys: wp.array(dtype=wp.int64),
                 cell_start: wp.array(dtype=wp.int32)):
    """Sorted point j < n of a run start writes its cell's key and first point; the last point writes the
    sentinel cell_start[num_cells] = n."""
    if flags[j] == 1:
        cell_keys[cell_id[j] - 1] = keys[j]
        cell_start[cell_id[j] - 1] = j
    if j == n - 1:
        cell_start[cell_id[j]] = n


@wp.kernel
def grid_layout(
    slots: wp.array(dtype=wp.int32),
    lengths: wp.array(dtype=wp.int64),
    q_lengths: wp.array(dtype=wp.int64),
    status: wp.array(dtype=wp.int32),
    min_cell: wp.float64,
    knn_k: int,
    cap: wp.int64,
    capacity: wp.int64,
    origin: wp.array2d(dtype=wp.float64),
    cell: wp.array2d(dtype=wp.float64),
    dims: wp.array2d(dtype=wp.int64),
    base: wp.array(dtype=wp.int64),
    dense: wp.array(dtype=wp.int32),
    report: wp.array(dtype=wp.int64),
):
    """One thread: the grid layout from the clouds' boxes (``cloud_bounds.slot_box``), as
    ``bindings.neighbors._layout_lists`` does on the host, with the cell size rule of the grid's use:

    * radius grids (``knn_k == 0``): ``min_cell``;
    * kNN grids: ``min(h_vol, h_surf)`` with ``h_vol = (V * min(k, n) / n)^(1/3)`` (about k points per cell
      if the cloud filled its box, V the box volume with every side at least 1e-3 of the longest) and
      ``h_surf = (A * max(1, k / 4) / n)^(1/2)`` (A the box's surface area: real clouds are surfaces, about
      half the box's area, so occupied cells then hold about max(2, k / 2) points). A too small cell only
      costs the query a ring more; a too large one makes it scan a volume's worth of points.

    Both are enlarged when an extent would need more than ``cap`` cells per axis. ``dense[0]`` = 1 when the
    key range fits the dense table of ``capacity`` keys. ``report`` (int64, 3 + B + Bq) gets what the host's
    one validation read needs: [non-finite supports, non-finite queries (0/1), total keys, lengths...,
    q_lengths...] (``status`` = the bounds passes' non-finite flags, INT32_MAX = none)."""
    b = lengths.shape[0]
    total = wp.int64(0)
    for c in range(b):
        base[c] = total
        report[3 + c] = lengths[c]
        lo, hi = slot_box(slots, b, c)
        if lengths[c] <= wp.int64(0) or lo[0] > hi[0]:
            # empty, or no finite point: one cell, so that every point's key stays inside the table even for
            # input the host will reject (a cloud id clamped onto a cloud of length <= 0); queries of an empty
            # cloud scan that one empty cell
            for d in range(3):
                origin[c, d] = wp.float64(0.0)
                dims[c, d] = wp.int64(1)
            cell[c, 0] = wp.float64(1.0)
            total = total + wp.int64(1)
            continue
        ext = hi - lo
        emax = wp.max(ext[0], wp.max(ext[1], ext[2]))
        h = min_cell
        if knn_k > 0:
            h = wp.float64(1.0)  # all points coincide: one cell
            if emax > wp.float64(0.0):
                e = wp.vec3d(wp.max(ext[0], emax * wp.float64(1.0e-3)), wp.max(ext[1], emax * wp.float64(1.0e-3)),
                             wp.max(ext[2], emax * wp.float64(1.0e-3)))
                count = wp.float64(lengths[c])
                kk = wp.min(wp.float64(knn_k), count)
                h_vol = wp.pow(e[0] * e[1] * e[2] * kk / count, wp.float64(1.0 / 3.0))
                area = wp.float64(2.0) * (e[0] * e[1] + e[1] * e[2] + e[0] * e[2])
                h_surf = wp.sqrt(area * wp.max(wp.float64(1.0), wp.float64(knn_k) / wp.float64(4.0)) / count)
                h = wp.min(h_vol, h_surf)
        h = wp.max(h, wp.max(emax / wp.float64(cap - wp.int64(1)), wp.float64(1.0e-300)))
        cells = wp.int64(1)
        for d in range(3):
            nd = wp.int64(wp.floor(ext[d] / h)) + wp.int64(1)
            nd = wp.min(wp.max(nd, wp.int64(1)), cap)
            origin[c, d] = lo[d]
            dims[c, d] = nd
            cells = cells * nd
        cell[c, 0] = h
        total = total + cells
    for c in range(q_lengths.shape[0]):
        report[3 + b + c] = q_lengths[c]
    report[0] = wp.where(status[0] != 2147483647, wp.int64(1), wp.int64(0))
    report[1] = wp.where(status[1] != 2147483647, wp.int64(1), wp.int64(0))
    report[2] = total
    flag = wp.int32(0)
    if total <= capacity:
        flag = wp.int32(1)
    dense[0] = flag


@wp.kernel
def gather_and_table(
    points: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int32),
    sorted_keys: wp.array(dtype=wp.int64),
    n: int,
    dense: wp.array(dtype=wp.int32),
    cell_lb: wp.array(dtype=wp.int32),
    sorted_points: wp.array(dtype=Any),
    num_cells: wp.array(dtype=wp.int32),
):
    """The rest of a :func:`grid_layout` grid after the sort, in one launch over max(n, len(cell_lb))
    threads: the supports in cell order, the dense table (:func:`fill_dense`) when ``dense[0]``, and
    ``num_cells[0]`` = n (table used) or -n - 1 (lookups binary-search the n sorted keys, see
    :func:`grid_run`). No unique-cell arrays: the sorted keys serve the fallback directly."""
    j = wp.tid()
    use = dense[0]
    if j < n:
        sorted_points[j] = points[order[j]]
    if j == 0:
        if use != 0:
            num_cells[0] = n
        else:
            num_cells[0] = -n - 1
    if use != 0:
        fill_dense(j, sorted_keys, n, cell_lb)


@wp.kernel
def count_cells(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    origin: wp.array2d(dtype=wp.float64),
    cell: wp.array(dtype=wp.float64),
    dims: wp.array2d(dtype=wp.int64),
    base: wp.array(dtype=wp.int64),
    dense: wp.array(dtype=wp.int32),
    key_of: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    reset: wp.array(dtype=wp.int32),
):
    """Counting sort, pass 1 (grids whose key range fits the dense table, ``dense[0]``): each point's cell
    key, and counts[key + 1] += 1, so that an inclusive prefix sum of ``counts`` (zeroed, capacity + 1
    entries) is the dense table ``cell_lb`` itself. No radix sort: at 100k points its host cost (several
    CUB launches, ~80 us) was the largest item of a radius search.

    Also refills ``reset`` (the box slots and non-finite flags the layout has read, in stream order before
    this launch) with INT32_MAX, so a kept workspace (``bindings.grid_build``) needs no fill launch; the
    counts return to 0 in :func:`scatter_counted`."""
    i = wp.tid()
    for r in range(i, reset.shape[0], points.shape[0]):
        reset[r] = 2147483647
    if dense[0] == 0:
        return
    key = int(point_key(points[i], cloud[i], origin, cell, dims, base))
    key_of[i] = wp.int32(key)
    wp.atomic_add(counts, key + 1, 1)


@wp.kernel
def scatter_counted(
    points: wp.array(dtype=Any),
    key_of: wp.array(dtype=wp.int32),
    cell_lb: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    dense: wp.array(dtype=wp.int32),
    sorted_points: wp.array(dtype=Any),
    sorted_index: wp.array(dtype=wp.int32),
    num_cells: wp.array(dtype=wp.int32),
):
    """Counting sort, pass 2: point i goes to cell_lb[key] + (its cell's remaining count - 1), taken with an
    atomic decrement of ``counts`` (pass 1's, no longer needed). The order inside a cell is whatever the
    atomics give: the query kernels' results do not depend on scan order (ties go by index). Sets
    num_cells[0] = N (dense lookups), or GRID_UNUSABLE when the keys did not fit."""
    i = wp.tid()
    n = points.shape[0]
    if dense[0] == 0:
        if i == 0:
            num_cells[0] = GRID_UNUSABLE
        return
    key = int(key_of[i])
    pos = int(cell_lb[key]) + int(wp.atomic_sub(counts, key + 1, 1)) - 1
    sorted_points[pos] = points[i]
    sorted_index[pos] = wp.int32(i)
    if i == 0:
        num_cells[0] = wp.int32(n)


for _vec in (wp.vec3f, wp.vec3d):
    _pts = wp.array(dtype=_vec)
    wp.overload(cell_keys_kernel, {"points": _pts})
    wp.overload(gather_and_table, {"points": _pts, "sorted_points": _pts})
    wp.overload(count_cells, {"points": _pts})
    wp.overload(scatter_counted, {"points": _pts, "sorted_points": _pts})


# ---- one grid over every stage of a pyramid (bindings/pyramid.py) ----
# Grid clouds are (stage, cloud) pairs g = stage * B + cloud. The host layout sits in one flat int64 upload
# ``lay`` with its float64 view ``lay_f``: lay_f[3g + d] = origin, lay_f[o_cell + g] = cell size,
# lay[o_dims + 3g + d] = dims, lay[o_base + g] = key base, lay[o_stage + s] = first stacked point of stage s.


@wp.func
def flat_key(g: int, ix: int, iy: int, iz: int, lay: wp.array(dtype=wp.int64), o_dims: int, o_base: int):
    return lay[o_base + g] + wp.int64(ix) + lay[o_dims + 3 * g] * (wp.int64(iy) + lay[o_dims + 3 * g + 1] * wp.int64(iz))


@wp.func
def flat_cell_run(
    g: int,
    x0: int,
    x1: int,
    iy: int,
    iz: int,
    lay: wp.array(dtype=wp.int64),
    o_dims: int,
    o_base: int,
    cell_lb: wp.array(dtype=wp.int32),
    cell_keys: wp.array(dtype=wp.int64),
    cell_start: wp.array(dtype=wp.int32),
    num_cells: int,
):
    """:func:`cell_run` with the flat layout."""
    k0 = flat_key(g, x0, iy, iz, lay, o_dims, o_base)
    return grid_run(k0, k0 + wp.int64(x1 - x0), cell_lb, cell_keys, cell_start, num_cells)


@wp.kernel
def multi_cell_keys(
    points: wp.array(dtype=Any),
    cloud: wp.array(dtype=wp.int32),
    lay: wp.array(dtype=wp.int64),
    lay_f: wp.array(dtype=wp.float64),
    num_stages: int,
    num_clouds: int,
    o_cell: int,
    o_dims: int,
    o_base: int,
    o_stage: int,
    keys: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int32),
):
    """cell_keys_kernel over the stacked points of all stages (cloud ids stage-local)."""
    i = wp.tid()
    s = int(0)
    while s < num_stages - 1 and lay[o_stage + s + 1] <= wp.int64(i):
        s += 1
    g = s * num_clouds + int(cloud[i])
    p = points[i]
    h = lay_f[o_cell + g]
    ix = cell_coord(wp.float64(p[0]), lay_f[3 * g], h, lay[o_dims + 3 * g])
    iy = cell_coord(wp.float64(p[1]), lay_f[3 * g + 1], h, lay[o_dims + 3 * g + 1])
    iz = cell_coord(wp.float64(p[2]), lay_f[3 * g + 2], h, lay[o_dims + 3 * g + 2])
    keys[i] = flat_key(g, ix, iy, iz, lay, o_dims, o_base)
    order[i] = i


@wp.kernel
def scatter_gather_cells(
    keys: wp.array(dtype=wp.int64),
    flags: wp.array(dtype=wp.int32),
    cell_id: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int32),
    points: wp.array(dtype=Any),
    n: int,
    cell_keys: wp.array(dtype=wp.int64),
    cell_start: wp.array(dtype=wp.int32),
    sorted_points: wp.array(dtype=Any),
    cell_lb: wp.array(dtype=wp.int32),
):
    """scatter_cells + gather_sorted in one launch (``n`` sorted points; keys/order may be longer), with the
    dense table (max(n, len(cell_lb)) threads)."""
    j = wp.tid()
    if j < n:
        scatter_cell(j, n, keys, flags, cell_id, cell_keys, cell_start)
        sorted_points[j] = points[order[j]]
    fill_dense(j, keys, n, cell_lb)


for _vec in (wp.vec3f, wp.vec3d):
    _pts = wp.array(dtype=_vec)
    wp.overload(multi_cell_keys, {"points": _pts})
    wp.overload(scatter_gather_cells, {"points": _pts, "sorted_points": _pts})
