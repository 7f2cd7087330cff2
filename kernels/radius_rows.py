"""Capped radius search in two launches: an unsorted scan into the output rows, then a warp sorts each row.

``radius_rows`` (one thread per query, float32, capacities 32 and 64) scans the query's stencil cells like
:mod:`kernels.neighbors`' kernels but keeps no top-k: every in-range candidate is written as its
(d2 bits, index) key (:func:`kernels.neighbors.entry_key`, whose unsigned order is (squared distance, index):
ties by smaller index) straight into the query's int64 output row, and the count into ``counts``. Once the
row holds ``limit`` keys a further candidate replaces the row's largest key if it ranks before it (a scan of
the row for the new largest: rare at MIRETR's limits, where the ball mostly holds fewer), so the row ends as
the exact set of the closest ``limit``, in scan order. Without the limit-long register list (the unrolled
kernels hold 168 / 248 registers at capacity 32 / 64, ptxas sm_90) the scan keeps many warps resident.

``sort_rows`` (a warp per row, CUDA) then sorts each row as a 64-key bitonic network, two keys per lane
(keys 2l and 2l + 1 of lane l: the pairs at distance 1 are compared in registers, those at distance >= 2
through ``__shfl_xor_sync`` with lane l ^ (d / 2)), the slots past the count filled with the largest key,
and writes the indices (the keys' low 32 bits) with the padding index past the count. On the CPU
``sort_rows_serial`` runs the same network, a thread per row, over a local 64-key vector.
"""
import warp as wp

from .cell_grid import GRID_UNUSABLE, cell_and_gaps, cell_run, face_gap, trim_reach2, trimmed_x_run
from .neighbors import _options, entry_key, query_of, sq_dist

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

NETWORK = wp.constant(64)  # keys per sorted row (bitonic network size): the largest capacity of this family
_NETWORK_KEYS = wp.types.vector(length=64, dtype=wp.int64)
_LAST_KEY = wp.constant(wp.int64(9223372036854775807))  # beyond every real key (their top bit is 0: d2 >= 0)
_LOW32 = wp.constant(wp.int64(4294967295))


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __shfl_xor_sync(0xffffffffu, (long long)x, m);
#else
return x;
#endif
""")
def shfl_xor_i64(x: wp.int64, m: int) -> wp.int64: ...


@wp.func
def row_largest(out: wp.array2d(dtype=wp.int64), qi: int, limit: int):
    """(slot, key) of the largest key in out[qi, :limit]."""
    pos = int(0)
    worst = out[qi, 0]
    for p in range(1, limit):
        v = out[qi, p]
        if v > worst:
            worst = v
            pos = p
    return pos, worst


@wp.func
def keeps_min(i: int, j: int, k: int):
    """Bitonic step (block k, distance j): whether position i keeps the smaller of itself and i ^ j (its block
    of k sorts ascending when i & k == 0, and i is the lower position of the pair when i & j == 0)."""
    return ((i & j) == 0) == ((i & k) == 0)


def _make_radius_rows(cap: int, max_registers: int | None = None):
    @wp.kernel(module="unique", module_options=_options(cap, False), cuda_max_registers=max_registers)
    def radius_rows(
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
        counts: wp.array(dtype=wp.int32),
    ):
        """out[qi, :counts[qi]] <- the keys of the closest min(limit, in range) candidates, unsorted."""
        ncell = num_cells[0]
        if ncell == GRID_UNUSABLE:  # a counted grid whose keys outgrew its table: the host rebuilds
            return
        qi = query_of(q_order, wp.tid())
        q = q_points[qi]
        c = q_cloud[qi]
        n = int(0)
        worst_pos = int(0)
        worst = _LAST_KEY
        nx = int(dims[c, 0])
        if nx > 0:
            h = cell[c]
            cx, bx, ax = cell_and_gaps(wp.float64(q[0]), origin[c, 0], h, dims[c, 0])
            cy, by, ay = cell_and_gaps(wp.float64(q[1]), origin[c, 1], h, dims[c, 1])
            cz, bz, az = cell_and_gaps(wp.float64(q[2]), origin[c, 2], h, dims[c, 2])
            reach2 = trim_reach2(wp.float64(r2), h)
            for iz in range(wp.max(cz - 1, 0), wp.min(cz + 1, int(dims[c, 2]) - 1) + 1):
                gz = face_gap(iz, cz, bz, az)
                for iy in range(wp.max(cy - 1, 0), wp.min(cy + 1, int(dims[c, 1]) - 1) + 1):
                    gy = face_gap(iy, cy, by, ay)
                    g2 = gy * gy + gz * gz
                    if g2 < reach2:  # trimmed stencil: cell_grid.TRIM_SLACK
                        x0, x1 = trimmed_x_run(cx, nx, bx, ax, g2, reach2)
                        run = cell_run(c, x0, x1, iy, iz, dims, base, cell_lb, cell_keys, cell_start, ncell)
                        for j in range(run[0], run[1]):
                            d2 = sq_dist(q, sorted_points[j])
                            if d2 < r2:
                                key = wp.int64(entry_key(d2, sorted_index[j]))
                                if n < limit:
                                    out[qi, n] = key
                                    n += 1
                                    if n == limit:
                                        worst_pos, worst = row_largest(out, qi, limit)
                                elif key < worst:
                                    out[qi, worst_pos] = key
                                    worst_pos, worst = row_largest(out, qi, limit)
        counts[qi] = n

    return radius_rows


@wp.func
def row_count(counts: wp.array(dtype=wp.int32), r: int, limit: int):
    """Row r's key count, clamped to [0, limit] (a sort after a scan that aborted reads garbage)."""
    return wp.min(wp.max(int(counts[r]), 0), limit)


@wp.kernel
def sort_rows(out: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32), limit: int, pad: wp.int64):
    """CUDA: sort out[r, :counts[r]] (keys of :func:`radius_rows`) and write out[r, :limit] as indices, the
    padding index ``pad`` past the count. dim = rows * 32: a warp per row (whole warps: blocks of 32k)."""
    tid = wp.tid()
    r = tid // 32
    lane = tid - r * 32
    n = row_count(counts, r, limit)
    i0 = 2 * lane
    e0 = _LAST_KEY
    e1 = _LAST_KEY
    if i0 < n:
        e0 = out[r, i0]
    if i0 + 1 < n:
        e1 = out[r, i0 + 1]
    kb = int(2)
    while kb <= NETWORK:
        j = kb // 2
        while j >= 2:
            m = j // 2  # the partner's lane distance
            w0 = shfl_xor_i64(e0, m)
            w1 = shfl_xor_i64(e1, m)
            e0 = wp.where(keeps_min(i0, j, kb), wp.min(e0, w0), wp.max(e0, w0))
            e1 = wp.where(keeps_min(i0 + 1, j, kb), wp.min(e1, w1), wp.max(e1, w1))
            j = j // 2
        lo = wp.min(e0, e1)  # distance 1: the lane's own pair
        hi = wp.max(e0, e1)
        up = (i0 & kb) == 0
        e0 = wp.where(up, lo, hi)
        e1 = wp.where(up, hi, lo)
        kb = kb * 2
    if i0 < limit:
        out[r, i0] = wp.where(i0 < n, e0 & _LOW32, pad)
    if i0 + 1 < limit:
        out[r, i0 + 1] = wp.where(i0 + 1 < n, e1 & _LOW32, pad)


@wp.kernel
def sort_rows_serial(out: wp.array2d(dtype=wp.int64), counts: wp.array(dtype=wp.int32), limit: int,
                     pad: wp.int64):
    """The CPU's :func:`sort_rows`: a thread per row runs the same bitonic network over a local 64-key vector."""
    r = wp.tid()
    n = row_count(counts, r, limit)
    keys = _NETWORK_KEYS()
    for i in range(NETWORK):
        keys[i] = _LAST_KEY
        if i < n:
            keys[i] = out[r, i]
    kb = int(2)
    while kb <= NETWORK:
        j = kb // 2
        while j >= 1:
            for i in range(NETWORK):
                p = i ^ j
                if p > i:
                    lo = wp.min(keys[i], keys[p])
                    hi = wp.max(keys[i], keys[p])
                    keys[i] = wp.where(keeps_min(i, j, kb), lo, hi)
                    keys[p] = wp.where(keeps_min(i, j, kb), hi, lo)
            j = j // 2
        kb = kb * 2
    for i in range(limit):
        out[r, i] = wp.where(i < n, keys[i] & _LOW32, pad)


CAPACITIES = (32, 64)
# The scan holds 80 registers (ptxas sm_90: 24 warps per SM in 256-thread blocks); capped at 64 (32 warps) it
# spills 84 bytes. Which is faster is for a GPU to say (bench labels "warp-rows" / "warp-rows-r64").
MAX_REGISTERS = None
_ROWS = {(cap, regs): _make_radius_rows(cap, regs) for cap in CAPACITIES for regs in (None, 64)}


def rows_kernel(cap: int):
    """radius_rows for a capacity of :data:`CAPACITIES` under the current MAX_REGISTERS."""
    key = (cap, MAX_REGISTERS)
    if key not in _ROWS:
        raise ValueError(f"no radius_rows kernel for capacity {cap} and register cap {MAX_REGISTERS}")
    return _ROWS[key]


def is_rows_kernel(kernel) -> bool:
    """Whether a kernel of radius_select_kernel's choice is this family's scan (it needs counts and a sort)."""
    return any(kernel is k for k in _ROWS.values())
