"""Building the cell grid of radius search and kNN (:mod:`miretr_fast.kernels.cell_grid`) in few launches,
with the value checks of user input fused in.

Pipeline (all on the supports' device, torch's current stream):

1. one fill of an int32 workspace, then ``cloud_bounds.cloud_ids_and_boxes`` over the supports (and over
   distinct queries): cloud ids, per-cloud boxes from warp-reduced int atomics, non-finite flags;
2. ``cell_grid.grid_layout`` (one thread): origin, cell size (the radius rule or the kNN rule), dims, key
   bases, the dense-table flag, and a small ``report`` of what validation needs;
3. then one of three builds:

   * *checked* (user input, see ``ops._validate.device_checked_entry``): the report is copied to pinned
     memory (:class:`PendingChecks`) and the points are sorted by counting into a dense table of the
     largest size (``count_cells``, ``torch.cumsum``, ``scatter_counted``); the caller launches its query,
     then ``PendingChecks.finish`` reads the report, raising the host checks' ``ValueError`` for bad input.
     If the key range outgrew the table (far-off clusters), the grid marked itself unusable, the query
     kernels returned at once, and the caller rebuilds with the exact key range:
   * *exact* (``total`` given): ``cell_keys_kernel``, a radix sort of only the bits in use,
     ``gather_and_table`` (sorted points, the dense table or the binary-search fallback over the sorted
     point keys, ``cell_grid.grid_run`` with an empty ``cell_start``);
   * *trusted* (inside ``ops.trusted_inputs``): as exact, with every key bit and the largest table, used when
     the device flag says the range fits; nothing is read back.

A checked radius search is thus 5 Warp launches, a scan, a copy and no host wait (the report has landed by
the time it is read); the host computes no layout and counts no occupied cells, and kNN needs no second build
(its cell rule is surface-aware up front). Run 11 (H100, 100k points): 0.40 ms per call, of which 0.18 ms GPU:
host time was the cost, much of it allocations, fills and views. So checked builds allocate nothing: their
buffers live in a :class:`Workspace` per thread, device and stream, kept between calls and grown on demand,
whose invariants the kernels restore every call (box slots and flags at INT32_MAX, counts at 0). A counted
grid is thus only valid until the next checked build on the same thread and stream (the searches use it
within their call); :func:`release_workspaces` frees the buffers.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import torch
import warp as wp

from miretr_fast.kernels import cell_grid as g
from miretr_fast.kernels import cloud_bounds as cb
from miretr_fast.ops import _validate as check

from . import runtime
from .batching import sort_pairs

KEY_BITS = 62
MAX_AXIS = 1 << 20  # cell coordinates stay int32
# dense cell table when the key range is at most DENSE_CELLS_PER_POINT * N + DENSE_CELLS_SLACK (4 bytes x 8 =
# 32 bytes per point, less than the grid's other buffers); tests lower or raise these to force either lookup
DENSE_CELLS_PER_POINT = 8
DENSE_CELLS_SLACK = 1024
_INT32_MAX = 2147483647


@dataclass
class CellGrid:
    """A built grid; all tensors on the supports' device."""

    sorted_points: torch.Tensor  # (Ns, 3) supports in cell order
    sorted_index: torch.Tensor  # (Ns,) int32 stacked support index of each sorted point
    origin: torch.Tensor  # (B, 3) float64
    cell: torch.Tensor  # (B,) float64
    dims: torch.Tensor  # (B, 3) int64, 0 for an empty cloud
    base: torch.Tensor  # (B,) int64 first key of each cloud
    cell_lb: torch.Tensor  # (K,) int32 dense lower bound per key (used when num_cells >= 0)
    cell_keys: torch.Tensor  # (Ns,) int64 cell key of each sorted point (ascending)
    cell_start: torch.Tensor  # empty: lookups are sorted positions (cell_grid.grid_run)
    num_cells: torch.Tensor  # (1,) int32: Ns with the dense table, -Ns - 1 without
    cloud: torch.Tensor  # (Ns,) int32 cloud of every support, in input order (reused as query cloud ids)
    # a workspace grid's prepared query launches (kernel -> runtime.PreparedLaunch); None: plain launches
    queries: dict | None = None
    _args: tuple | None = None

    def args(self, vec) -> list:
        # tensors, not wp.array objects: runtime.launch passes them as cheap zero-copy descriptors; the list is
        # kept (the same objects each call let a prepared query launch skip re-packing them)
        if self._args is None or self._args[0] is not vec:
            self._args = (vec, [
                runtime.typed(self.sorted_points, vec), self.sorted_index, self.origin, self.cell, self.dims,
                self.base, self.cell_lb, self.cell_keys, self.cell_start, self.num_cells,
            ])
        return list(self._args[1])

    def launch_query(self, kernel, dim: int, inputs: list, varying: tuple, device: torch.device) -> None:
        """Launch a query kernel over this grid: prepared (only ``varying`` positions re-packed) for a
        workspace grid, a plain :func:`runtime.launch` otherwise."""
        if self.queries is None:
            runtime.launch(kernel, dim, inputs, device)
            return
        prepared = self.queries.get(kernel)
        if prepared is None:
            prepared = self.queries[kernel] = runtime.PreparedLaunch(kernel, device, varying=varying)
        prepared(dim, inputs)


def dense_table_ok(total: int, n: int) -> bool:
    """Whether a grid of ``n`` points and ``total`` cell keys gets the dense table ``cell_lb``."""
    return total <= DENSE_CELLS_PER_POINT * n + DENSE_CELLS_SLACK and total < (1 << 31) - 1


def dense_capacity(n: int) -> int:
    """The most keys a dense table of ``n`` points may have (see :func:`dense_table_ok`; -1: none)."""
    return max(-1, min(DENSE_CELLS_PER_POINT * n + DENSE_CELLS_SLACK, (1 << 31) - 2))


def axis_cap(b: int) -> int:
    """Cells per axis at most, so that ``b`` clouds' keys fit KEY_BITS."""
    return max(2, min(MAX_AXIS, int((2.0**KEY_BITS / max(b, 1)) ** (1.0 / 3.0)) - 1))


def _box_launch(n: int, device: torch.device) -> tuple[int, int]:
    """(threads, points per lane) of a ``cloud_ids_and_boxes`` launch over ``n`` points: CUDA 8 points per
    lane (enough threads to hide latency, few atomics), CPU few long loops; whole warps."""
    per = 8 if device.type == "cuda" else max(1, n // 64)
    return -(-n // (32 * per)) * 32, per


def _boxes(points: torch.Tensor, lengths: torch.Tensor, slots: torch.Tensor, status: torch.Tensor,
           cloud: torch.Tensor) -> None:
    threads, per = _box_launch(points.shape[0], points.device)
    runtime.launch(cb.cloud_ids_and_boxes, threads,
                   [runtime.typed(points, runtime.vec3_dtype(points.dtype)), lengths, per, cloud, slots, status],
                   points.device)


def _raise_invalid(report: list[int], b: int, nq: int, ns: int, distinct_q: bool, own_q_lengths: bool) -> None:
    """The host checks' errors (``ops.neighbors``' argument names), from the report of
    :func:`cell_grid.grid_layout`, in their order."""
    if report[1] or (not distinct_q and report[0]):
        raise ValueError("q_points contains NaN or inf")
    if report[0]:
        raise ValueError("s_points contains NaN or inf")
    s_values = report[3:3 + b]
    q_values = report[3 + b:] if own_q_lengths else s_values
    check.check_length_values(q_values, "q_lengths", nq)
    check.check_length_values(s_values, "s_lengths", ns)


class PendingChecks:
    """The value checks of a checked build, read back after the caller has launched its query: the report of
    :func:`cell_grid.grid_layout` is copied to pinned host memory right after the layout (CUDA), so by the
    time the host has issued the rest of the build and the query, the copy has long landed and reading it
    does not stall the host behind the GPU. ``finish`` raises the host checks' ValueError for bad input
    (the kernels ran on it safely: clamped cloud ids and cells, outputs then discarded) and tells whether
    the counted grid was usable. One instance per workspace plan, re-armed by :meth:`start` each call."""

    def __init__(self, report: torch.Tensor, b: int, nq: int, ns: int, distinct_q: bool, own_q_lengths: bool):
        self.meta = (b, nq, ns, distinct_q, own_q_lengths)
        self.num_supports = ns
        self.report = report
        self.event = None
        if report.device.type == "cuda":
            self.host = torch.empty(report.numel(), dtype=torch.int64, pin_memory=True)
            self.event = torch.cuda.Event()
        else:
            self.host = report

    def start(self) -> "PendingChecks":
        """Queue the report's copy (after the layout launch, on the current stream)."""
        if self.event is not None:
            self.host.copy_(self.report, non_blocking=True)
            self.event.record()
        return self

    def finish(self) -> int | None:
        """Raise ValueError for invalid values; return None when the counted grid served the queries, else the
        key range (the caller rebuilds by sorting, with exactly its bits)."""
        if self.event is not None:
            self.event.synchronize()
        report = self.host.tolist()
        _raise_invalid(report, *self.meta)
        total = report[2]
        return None if dense_table_ok(total, self.num_supports) else total


class Workspace:
    """The buffers of the checked (counted) builds of one thread, device and stream, kept between calls.

    Layout: ``head`` int32 = [dense flag, num_cells, 2 non-finite flags, support box slots, query box slots]
    (everything from the flags on holds INT32_MAX between calls: ``count_cells`` refills what the layout read),
    ``counts`` int32 (all 0 between calls: ``scatter_counted`` decrements each count back), ``cell_lb`` int32,
    ``ints`` int32 (cloud ids, query cloud ids, sorted index, keys), ``longs`` int64 (dims, bases, report),
    ``reals`` float64 (origins, cell sizes), sorted points per dtype. Buffers grow (by at least 1.25x) when a
    call needs more; the views of each call signature (:class:`_Plan`) are kept for the next identical call.
    ``clean`` is False while a build is being issued: one interrupted on the host (an exception between
    launches) leaves it False, and the next build re-initialises the invariant buffers first."""

    MAX_PLANS = 8

    def __init__(self, device: torch.device):
        self.device = device
        self.buffers: dict[str, torch.Tensor] = {}
        self.plans: dict[tuple, _Plan] = {}
        self.clean = True

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.buffers.values())

    def _buffer(self, name: str, numel: int, dtype: torch.dtype, fill: int | None, rows: int = 0) -> torch.Tensor:
        """The named buffer with at least ``numel`` entries (``rows`` > 0: (rows, 3) points), grown if needed
        (which drops every plan: their views point into the old buffers)."""
        have = self.buffers.get(name)
        size = rows if rows else numel
        if have is not None and have.shape[0] >= size:
            return have
        size = max(size, int(1.25 * have.shape[0]) if have is not None else 0)
        shape = (size, 3) if rows else (size,)
        if fill is None:
            t = torch.empty(shape, dtype=dtype, device=self.device)
        else:
            t = torch.full(shape, fill, dtype=dtype, device=self.device)
        self.buffers[name] = t
        self.plans.clear()
        return t

    def reinitialise(self) -> None:
        """Restore the invariants (after a build interrupted on the host)."""
        if "head" in self.buffers:
            self.buffers["head"][2:].fill_(_INT32_MAX)
        if "counts" in self.buffers:
            self.buffers["counts"].zero_()
        self.clean = True

    def plan(self, n: int, nq: int, b: int, bq: int, q_ids: bool, distinct_q: bool, own_q_lengths: bool,
             dtype: torch.dtype) -> "_Plan":
        key = (n, nq, b, bq, q_ids, distinct_q, own_q_lengths, dtype)
        plan = self.plans.get(key)
        if plan is None:
            # size every buffer first (growing one drops the plans), then take the views
            s_slots, q_slots, table = _plan_sizes(n, b, q_ids)
            sizes = {"head": (4 + s_slots + q_slots, torch.int32, _INT32_MAX),
                     "counts": (table, torch.int32, 0), "cell_lb": (table, torch.int32, None),
                     "ints": (3 * n + (nq if q_ids else 0), torch.int32, None),
                     "longs": (4 * b + 3 + b + bq, torch.int64, None), "reals": (4 * b, torch.float64, None)}
            for name, (numel, dt, fill) in sizes.items():
                self._buffer(name, numel, dt, fill)
            self._buffer(f"points_{dtype}", 0, dtype, None, rows=n)
            if len(self.plans) >= self.MAX_PLANS:
                self.plans.pop(next(iter(self.plans)))
            plan = self.plans[key] = _Plan(self, n, nq, b, bq, q_ids, distinct_q, own_q_lengths, dtype)
        return plan


def _plan_sizes(n: int, b: int, q_ids: bool) -> tuple[int, int, int]:
    """(support box slots, query box slots, dense table entries) of a counted build."""
    s_slots = cb.NUM_SLOTS * b * 6
    return s_slots, s_slots if q_ids else 0, max(dense_capacity(n), 0) + 1


class _Plan:
    """Views of a :class:`Workspace` for one call signature, and the pieces of its build that do not change."""

    def __init__(self, ws: Workspace, n, nq, b, bq, q_ids, distinct_q, own_q_lengths, dtype):
        buf = ws.buffers
        head = buf["head"]
        s_slots, q_slots, table = _plan_sizes(n, b, q_ids)
        self.dense, self.num_cells, self.status = head[0:1], head[1:2], head[2:4]
        self.status_s, self.status_q = head[2:3], head[3:4]
        self.s_slots, self.q_slots = head[4:4 + s_slots], head[4 + s_slots:4 + s_slots + q_slots]
        self.reset = head[2:4 + s_slots + q_slots]
        ints = buf["ints"]
        self.cloud = ints[:n]
        self.q_cloud = ints[n:n + nq] if q_ids else self.cloud
        self.sorted_index, self.key_of = ints[n + (nq if q_ids else 0):][:n], ints[2 * n + (nq if q_ids else 0):][:n]
        longs, reals = buf["longs"], buf["reals"]
        self.dims, self.base = longs[:3 * b].view(b, 3), longs[3 * b:4 * b]
        self.no_lengths = longs[:0]
        self.report = longs[4 * b:4 * b + 3 + b + bq]
        self.origin, self.cell = reals[:3 * b].view(b, 3), reals[3 * b:4 * b]
        self.cell2d = self.cell.view(b, 1)
        self.counts, self.cell_lb = buf["counts"][:table], buf["cell_lb"][:table]
        self.sorted_points = buf[f"points_{dtype}"][:n]
        self.vec = runtime.vec3_dtype(dtype)
        self.grid = CellGrid(self.sorted_points, self.sorted_index, self.origin, self.cell, self.dims, self.base,
                             self.cell_lb, self.no_lengths, ints[:0], self.num_cells, self.cloud)
        self.checks = PendingChecks(self.report, b, nq, n, distinct_q, own_q_lengths)
        self.axis_cap = wp.int64(axis_cap(b))
        self.capacity = wp.int64(dense_capacity(n))
        self.box_s = _box_launch(n, ws.device)
        self.box_q = _box_launch(nq, ws.device)
        self.sorted_typed = runtime.typed(self.sorted_points, self.vec)
        dev = ws.device
        # the build's launches, arguments packed once (runtime.PreparedLaunch); varying: the inputs and scalars
        self.boxes_s = runtime.PreparedLaunch(cb.cloud_ids_and_boxes, dev, varying=(0, 1))
        self.boxes_q = runtime.PreparedLaunch(cb.cloud_ids_and_boxes, dev, varying=(0, 1))
        self.layout = runtime.PreparedLaunch(g.grid_layout, dev, varying=(1, 2, 4, 5))
        self.count = runtime.PreparedLaunch(g.count_cells, dev, varying=(0,))
        self.scatter = runtime.PreparedLaunch(g.scatter_counted, dev, varying=(0,))
        self.queries: dict = {}  # query kernel -> its PreparedLaunch (CellGrid.launch_query)
        self.grid.queries = self.queries


_workspaces = threading.local()


def workspace(device: torch.device) -> Workspace:
    """This thread's workspace for ``device`` and its current stream."""
    table = getattr(_workspaces, "table", None)
    if table is None:
        table = _workspaces.table = {}
    key = runtime.stream_key(device)
    ws = table.get(key)
    if ws is None:
        ws = table[key] = Workspace(device)
    return ws


def release_workspaces() -> int:
    """Free this thread's kept build buffers (every device and stream); returns the bytes released. The next
    checked search allocates them again."""
    table = getattr(_workspaces, "table", None) or {}
    freed = sum(ws.nbytes() for ws in table.values())
    table.clear()
    return freed


def _counted_build(s_points, s_lengths, q_points, q_lengths, min_cell: float, knn_k: int, self_points: bool,
                   own_q_lengths: bool):
    """The checked build (module docstring), on a kept workspace: 4 or 5 Warp launches, a scan and the
    report's copy; no allocation once the signature has been seen."""
    device, n, b = s_points.device, s_points.shape[0], s_lengths.numel()
    distinct_q = not self_points
    q_ids = distinct_q or own_q_lengths
    nq = n if self_points else q_points.shape[0]
    ws = workspace(device)
    plan = ws.plan(n, nq, b, q_lengths.numel() if own_q_lengths else 0, q_ids, distinct_q, own_q_lengths,
                   s_points.dtype)
    if not ws.clean:
        ws.reinitialise()
    ws.clean = False
    vec = plan.vec
    wpts = runtime.typed(s_points, vec)
    plan.boxes_s(plan.box_s[0], [wpts, s_lengths, plan.box_s[1], plan.cloud, plan.s_slots, plan.status_s])
    if q_ids:
        qp = s_points if self_points else q_points
        ql = q_lengths if own_q_lengths else s_lengths
        plan.boxes_q(plan.box_q[0], [runtime.typed(qp, vec), ql, plan.box_q[1], plan.q_cloud, plan.q_slots,
                                     plan.status_q])
    plan.layout(1, [plan.s_slots, s_lengths, q_lengths if own_q_lengths else plan.no_lengths, plan.status,
                    wp.float64(min_cell), int(knn_k), plan.axis_cap, plan.capacity, plan.origin, plan.cell2d,
                    plan.dims, plan.base, plan.dense, plan.report])
    pending = plan.checks.start()
    plan.count(n, [wpts, plan.cloud, plan.origin, plan.cell, plan.dims, plan.base, plan.dense, plan.key_of,
                   plan.counts, plan.reset])
    torch.cumsum(plan.counts, 0, out=plan.cell_lb)
    plan.scatter(n, [wpts, plan.key_of, plan.cell_lb, plan.counts, plan.dense, plan.sorted_typed,
                     plan.sorted_index, plan.num_cells])
    ws.clean = True
    return plan.grid, plan.q_cloud, pending


def build_grid(s_points: torch.Tensor, s_lengths: torch.Tensor, *, radius: float | None = None, knn_k: int = 0,
               q_points: torch.Tensor | None = None, q_lengths: torch.Tensor | None = None,
               checked: bool = False, total: int | None = None) -> tuple[CellGrid, torch.Tensor, PendingChecks | None]:
    """Grid of the supports for radius queries (cells at least ``radius * (1 + 1e-4)`` wide, so the 3x3x3
    stencil holds every neighbour despite rounding) or kNN queries (``knn_k``, the layout kernel's rule).

    Three ways to build (the module docstring): ``checked`` (user input: counting sort into a dense table of
    the largest size, values checked by the returned :class:`PendingChecks`, whose ``finish`` the caller
    must call after launching its query); ``total`` given (the key range, known from a checked build whose
    keys outgrew the table: radix sort with exactly those bits); neither (trusted input: radix sort of every
    key bit, no read).

    Args:
        s_points: (Ns, 3) contiguous float32/float64 supports, Ns >= 1; s_lengths: (B,) int64, B >= 1.
        q_points, q_lengths: the queries, when they are not the supports (q_points None or the same tensor)
            or their lengths are another tensor: their cloud ids are computed (and validated when checked).

    Returns:
        (grid, q_cloud, pending): q_cloud (Nq,) int32 cloud ids of the queries (the grid's own for a self
        search); pending None unless checked.
    """
    device, n, b = s_points.device, s_points.shape[0], s_lengths.numel()
    self_points = q_points is None or q_points is s_points
    own_q_lengths = q_lengths is not None and q_lengths is not s_lengths
    min_cell = radius * (1.0 + 1e-4) if radius is not None else 0.0
    if checked:
        return _counted_build(s_points, s_lengths, q_points, q_lengths, min_cell, knn_k, self_points, own_q_lengths)
    distinct_q = not self_points
    q_ids = distinct_q or own_q_lengths  # the queries need cloud ids of their own
    nq = n if self_points else q_points.shape[0]
    bq = q_lengths.numel() if own_q_lengths else 0
    capacity = dense_capacity(n)
    # few allocations (host time is the cost at these sizes); int32: slots | query slots | 2 non-finite flags
    # (INT32_MAX = none seen) | dense flag | lookup mode, then cloud ids, query cloud ids, sorted index, and
    # the sort's values or the counted keys
    s_slots = cb.NUM_SLOTS * b * 6
    q_slots = s_slots if q_ids else 0
    head = s_slots + q_slots + 4
    ws = torch.full((head,), _INT32_MAX, dtype=torch.int32, device=device)
    i32 = torch.empty(n + (nq if q_ids else 0) + 2 * n, dtype=torch.int32, device=device)
    i64 = torch.empty(2 * n + 4 * b + 3 + b + bq, dtype=torch.int64, device=device)
    floats = torch.empty(4 * b, dtype=torch.float64, device=device)
    status, dense, num_cells = ws[head - 4:head - 2], ws[head - 2:head - 1], ws[head - 1:]
    cloud, order = i32[:n], i32[i32.numel() - 2 * n:]
    k0 = 2 * n
    dims, base, report = i64[k0:k0 + 3 * b].view(b, 3), i64[k0 + 3 * b:k0 + 4 * b], i64[k0 + 4 * b:]
    origin, cell = floats[:3 * b].view(b, 3), floats[3 * b:]
    _boxes(s_points, s_lengths, ws[:s_slots], status[0:1], cloud)
    q_cloud = cloud
    if q_ids:
        q_cloud = i32[n:n + nq]
        _boxes(s_points if self_points else q_points, q_lengths if own_q_lengths else s_lengths,
               ws[s_slots:s_slots + q_slots], status[1:2], q_cloud)
    runtime.launch(g.grid_layout, 1,
                   [ws[:s_slots], s_lengths, q_lengths if own_q_lengths else s_lengths[:0], status,
                    wp.float64(min_cell), int(knn_k), wp.int64(axis_cap(b)), wp.int64(capacity),
                    origin, cell.view(b, 1), dims, base, dense, report], device)
    vec = runtime.vec3_dtype(s_points.dtype)
    wpts = runtime.typed(s_points, vec)
    sorted_points = torch.empty((n, 3), dtype=s_points.dtype, device=device)
    keys = i64[:2 * n]
    if total is not None:
        table = total + 1 if dense_table_ok(total, n) else 0
        largest = max(total, 2) - 1
    else:
        table = capacity + 1
        largest = (1 << KEY_BITS) - 1
    runtime.launch(g.cell_keys_kernel, n, [wpts, cloud, origin, cell, dims, base, keys, order], device)
    sort_pairs(keys, order, n, largest)
    cell_lb = torch.empty(max(table, 0), dtype=torch.int32, device=device)
    skeys, sorder = keys[:n], order[:n]
    runtime.launch(g.gather_and_table, max(n, cell_lb.numel()),
                   [wpts, sorder, skeys, n, dense, cell_lb, runtime.typed(sorted_points, vec), num_cells],
                   device)
    grid = CellGrid(sorted_points, sorder, origin, cell, dims, base, cell_lb, skeys, ws[:0], num_cells, cloud)
    return grid, q_cloud, None
