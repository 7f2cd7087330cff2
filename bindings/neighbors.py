"""``radius_search``, ``knn`` and ``radius_count`` on Warp: a sorted sparse cell grid + one thread per query.

Inputs are already validated by :mod:`miretr_fast.ops.neighbors`. All buffers are torch tensors viewed by
Warp without copies, on torch's current stream. Host syncs: none for radius search and radius count (their
grid is laid out on the device by ``cell_grid.radius_layout``: the key range is then unknown to the host, so
the sort takes all key bits and the dense table its largest size, used when a device flag says the keys fit);
kNN reads the per-cloud bounding boxes (B x 6 values, to choose cell sizes and key packing) and the per-cloud
occupied-cell counts to refine its cell size. Outputs are integer indices (and, for kNN, squared distances): nothing to differentiate
here; :func:`miretr_fast.ops.knn` recomputes differentiable distances from the indices when asked.

Cell sizes. Radius search: ``radius * (1 + 1e-4)`` (so the 3x3x3 stencil provably holds every neighbour
despite float rounding), enlarged when a cloud's extent would need more than ``axis_cap`` cells per axis
(far-off points: the grid stays sparse either way, only the key space is bounded). kNN: first a volumetric
estimate (about k points per cell if the cloud filled its box), then, since real clouds are surfaces, shrunk
once so that occupied cells hold about ``max(2, k / 2)`` points on average (surface scaling, one rebuild).

Cell lookup. When the key range over all clouds is small (:func:`dense_table_ok`: at most
``DENSE_CELLS_PER_POINT * N + DENSE_CELLS_SLACK`` keys, so at most 4 bytes x 8 = 32 bytes per point, less than
the grid's other buffers), the grid also uses the dense table ``cell_lb``, filled by the scatter launch (no
launch of its own), which turns a row lookup into two loads; otherwise (far-off points, huge empty extents)
queries binary-search the occupied cells, whose memory is bounded by N (radius grids mark this case with a
negative ``num_cells``, see ``cell_grid.grid_run``).

Query order. A self search (the query tensor is the support tensor: same storage, shape and strides) runs its
threads in the grid's cell order (``q_order = sorted_index``, see :mod:`miretr_fast.kernels.neighbors`), which
makes a warp's loads coherent on CUDA. Each query still uses its own cloud id from ``q_lengths``, so the
results do not depend on this choice. Distinct query sets keep their input order: sorting them would cost a
key pass plus a radix sort per call, and the pyramid's distinct sets (pooling and upsampling queries) are
grid_subsample outputs, already in voxel order.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import warp as wp

from miretr_fast.kernels import cell_grid as g
from miretr_fast.kernels import neighbors as k
from miretr_fast.reference.neighbors import pyramid_neighbors as reference_pyramid_neighbors

from . import runtime
from .batching import cloud_ids, cloud_ids_and_bounds, inclusive_scan, run_starts, sort_pairs

_KEY_BITS = 62
_MAX_AXIS = 1 << 20  # cell coordinates stay int32
# dense cell table when the key range is at most DENSE_CELLS_PER_POINT * N + DENSE_CELLS_SLACK (module docstring)
DENSE_CELLS_PER_POINT = 8
DENSE_CELLS_SLACK = 1024


def dense_table_ok(total: int, n: int) -> bool:
    """Whether a grid of ``n`` points and ``total`` cell keys gets the dense table ``cell_lb``."""
    return total <= DENSE_CELLS_PER_POINT * n + DENSE_CELLS_SLACK and total < (1 << 31) - 1


def dense_table(total: int, n: int, device) -> torch.Tensor:
    """The (total + 1,) int32 buffer of ``cell_lb`` if :func:`dense_table_ok`, else an empty tensor (the
    kernels then binary-search the occupied cells). The scatter launch fills it (over max(n, total + 1)
    threads)."""
    return torch.empty(total + 1 if dense_table_ok(total, n) else 0, dtype=torch.int32, device=device)


@dataclass
class CellGrid:
    """A built grid (see :mod:`miretr_fast.kernels.cell_grid`); all tensors on the supports' device."""

    sorted_points: torch.Tensor  # (Ns, 3) supports in cell order
    sorted_index: torch.Tensor  # (Ns,) int32 stacked support index of each sorted point
    origin: torch.Tensor  # (B, 3) float64
    cell: torch.Tensor  # (B,) float64
    dims: torch.Tensor  # (B, 3) int64, 0 for an empty cloud
    base: torch.Tensor  # (B,) int64 first key of each cloud
    cell_lb: torch.Tensor  # (total + 1,) int32 dense lower bounds per key, or empty (see dense_table)
    cell_keys: torch.Tensor  # (Ns,) int64, first num_cells sorted unique
    cell_start: torch.Tensor  # (Ns + 1,) int32
    num_cells: torch.Tensor  # (1,) int32; -count - 1 when a device-laid-out grid does not use cell_lb
    occupied: torch.Tensor | None  # (B,) int64 occupied cells per cloud (only built for kNN grids)
    cloud: torch.Tensor  # (Ns,) int32 cloud of every support, in input order (reused as query cloud ids)

    def args(self, vec) -> list:
        # tensors, not wp.array objects: runtime.launch passes them as cheap zero-copy descriptors
        return [
            runtime.typed(self.sorted_points, vec), self.sorted_index, self.origin, self.cell, self.dims,
            self.base, self.cell_lb, self.cell_keys, self.cell_start, self.num_cells,
        ]


def _bounds(points: torch.Tensor, lengths: torch.Tensor):
    """Cloud id per point, and as Python lists (one device read): per-cloud min and max corners, sizes."""
    cloud, mins, maxs = cloud_ids_and_bounds(points, lengths)
    rows = torch.cat([mins, maxs, lengths.to(torch.float64)[:, None]], 1).tolist()
    return cloud, [r[0:3] for r in rows], [r[3:6] for r in rows], [int(r[6]) for r in rows]


def _axis_cap(b: int) -> int:
    return max(2, min(_MAX_AXIS, int((2.0**_KEY_BITS / max(b, 1)) ** (1.0 / 3.0)) - 1))


def _layout_lists(mins: list, maxs: list, counts: list[int], cells: list[float], cap: int):
    """Host-side grid layout per cloud in plain Python: origin, cell size (enlarged to the axis cap), dims,
    key base (lists) and the total key count."""
    origin, cell, dims, base = [], [], [], []
    total = 0
    for c in range(len(counts)):
        base.append(total)
        if counts[c] == 0:
            origin.append([0.0, 0.0, 0.0])
            cell.append(1.0)
            dims.append([0, 0, 0])
            continue
        ext = [hi - lo for hi, lo in zip(maxs[c], mins[c])]
        h = max(cells[c], max(ext) / (cap - 1), 1e-300)
        # the same float64 expression as the kernels' cell_coord for the largest coordinate
        d = [min(max(int(math.floor(e / h)) + 1, 1), cap) for e in ext]
        origin.append(list(mins[c]))
        cell.append(h)
        dims.append(d)
        total += d[0] * d[1] * d[2]
    return origin, cell, dims, base, total


def _layout(mins: list, maxs: list, counts: list[int], cells: list[float]):
    """:func:`_layout_lists` with the axis cap of ``len(counts)`` clouds, as float64 / int64 CPU tensors."""
    origin, cell, dims, base, total = _layout_lists(mins, maxs, counts, cells, _axis_cap(len(counts)))
    return (torch.tensor(origin, dtype=torch.float64), torch.tensor(cell, dtype=torch.float64),
            torch.tensor(dims, dtype=torch.int64), torch.tensor(base, dtype=torch.int64), total)


def _to_device(origin, cell, dims, base, device):
    """The host layout on ``device`` in two copies (one float64, one int64 buffer), as contiguous views."""
    b = cell.shape[0]
    floats = torch.cat([origin.reshape(-1), cell]).to(device)
    ints = torch.cat([dims.reshape(-1), base]).to(device)
    return floats[:3 * b].view(b, 3), floats[3 * b:], ints[:3 * b].view(b, 3), ints[3 * b:]


def _build(points: torch.Tensor, cloud: torch.Tensor, origin, cell, dims, base, total: int | None,
           count_occupied: bool = False, dense: torch.Tensor | None = None) -> CellGrid:
    """Sort the supports into the grid. The layout (origin, cell, dims, base) comes from the host (CPU
    tensors, ``total`` keys) or, with ``total=None``, already on the device from :func:`radius_layout_on_device`
    with its ``dense`` flag: then the key range is unknown here, so the sort takes every key bit and the
    dense table gets its largest size (used only if the flag says it fits)."""
    device, n, b = points.device, points.shape[0], dims.shape[0]
    if total is not None:
        origin, cell, dims, base = _to_device(origin, cell, dims, base, device)
    vec = runtime.vec3_dtype(points.dtype)
    keys = torch.empty(2 * n, dtype=torch.int64, device=device)
    order = torch.empty(2 * n, dtype=torch.int32, device=device)
    flags = torch.empty(n, dtype=torch.int32, device=device)
    cell_id = torch.empty(n, dtype=torch.int32, device=device)
    cell_keys = torch.empty(n, dtype=torch.int64, device=device)
    cell_start = torch.empty(n + 1, dtype=torch.int32, device=device)
    sorted_points = torch.empty((n, 3), dtype=points.dtype, device=device)
    wpts = runtime.typed(points, vec)
    with runtime.torch_stream(device):
        runtime.launch(g.cell_keys_kernel, n,
                       [wpts, cloud, origin, cell,
                        dims, base, keys,
                        order], device)
        sort_pairs(keys, order, n, max(total, 2) - 1 if total is not None else (1 << _KEY_BITS) - 1)
        skeys = keys[:n]
        run_starts(skeys, flags)
        inclusive_scan(flags, cell_id)
        if total is not None:
            cell_lb = dense_table(total, n, device)
            runtime.launch(g.scatter_cells, max(n, cell_lb.numel()),
                           [skeys, flags, cell_id, cell_keys, cell_start, cell_lb], device)
            num_cells = cell_id[n - 1:]
        else:
            cell_lb = torch.empty(dense_capacity(n) + 1, dtype=torch.int32, device=device)
            num_cells = torch.empty(1, dtype=torch.int32, device=device)
            runtime.launch(g.scatter_cells_flagged, max(n, cell_lb.numel()),
                           [skeys, flags, cell_id, cell_keys, cell_start, cell_lb, dense, num_cells], device)
        sorder = order[:n]
        runtime.launch(g.gather_sorted, n, [wpts, sorder, runtime.typed(sorted_points, vec)],
                       device)
    occupied = None
    if count_occupied:
        occupied = torch.zeros(b, dtype=torch.int64, device=device)
        occupied.index_add_(0, cloud[sorder.long()].long(), flags.long())
    return CellGrid(sorted_points, sorder, origin, cell, dims, base, cell_lb, cell_keys, cell_start,
                    num_cells, occupied, cloud)


def dense_capacity(n: int) -> int:
    """The most keys a dense table of ``n`` points may have (see :func:`dense_table_ok`; -1: none)."""
    return max(-1, min(DENSE_CELLS_PER_POINT * n + DENSE_CELLS_SLACK, (1 << 31) - 2))


def radius_layout_on_device(s_points: torch.Tensor, s_lengths: torch.Tensor, min_cell: float):
    """Cloud ids, and the grid layout of :func:`_layout_lists` computed on the device (no host read):
    (cloud, origin (B, 3), cell (B,), dims (B, 3), base (B,), dense (1,) int32)."""
    device, b, n = s_points.device, s_lengths.numel(), s_points.shape[0]
    cloud, lo, hi = cloud_ids_and_bounds(s_points, s_lengths)
    origin = torch.empty((b, 3), dtype=torch.float64, device=device)
    cell = torch.empty((b, 1), dtype=torch.float64, device=device)
    dims = torch.empty((b, 3), dtype=torch.int64, device=device)
    base = torch.empty(b, dtype=torch.int64, device=device)
    dense = torch.empty(1, dtype=torch.int32, device=device)
    runtime.launch(g.radius_layout, 1, [lo, hi, s_lengths, wp.float64(min_cell), wp.int64(_axis_cap(b)),
                                        wp.int64(dense_capacity(n)), origin, cell, dims, base, dense], device)
    return cloud, origin, cell.view(b), dims, base, dense


def radius_grid(s_points: torch.Tensor, s_lengths: torch.Tensor, radius: float) -> CellGrid:
    """Grid for radius queries: cells at least ``radius`` wide, laid out on the device (no host read)."""
    cloud, origin, cell, dims, base, dense = radius_layout_on_device(s_points, s_lengths, radius * (1.0 + 1e-4))
    return _build(s_points, cloud, origin, cell, dims, base, None, dense=dense)


def knn_grid(s_points: torch.Tensor, s_lengths: torch.Tensor, kk: int) -> CellGrid:
    """Grid for kNN queries: about max(2, k / 2) points per occupied cell (see the module docstring)."""
    b = s_lengths.numel()
    cloud, mins, maxs, counts = _bounds(s_points, s_lengths)
    cells = []
    for c in range(b):
        if counts[c] == 0:
            cells.append(1.0)
            continue
        ext = [hi - lo for hi, lo in zip(maxs[c], mins[c])]
        emax = max(ext)
        if emax == 0.0:
            cells.append(1.0)  # all points coincide: one cell
            continue
        vol = math.prod(max(e, emax * 1e-3) for e in ext)
        cells.append((vol * min(kk, counts[c]) / counts[c]) ** (1.0 / 3.0))
    layout = _layout(mins, maxs, counts, cells)
    grid = _build(s_points, cloud, *layout, count_occupied=True)
    occupied = grid.occupied.cpu().tolist()
    target = max(2.0, kk / 2.0)
    refined, changed = [], False
    host_cells = layout[1].tolist()
    for c in range(b):
        h = host_cells[c]
        if counts[c] > 0 and occupied[c] > 0 and counts[c] / occupied[c] > 2.0 * target:
            h *= max(0.125, math.sqrt(target * occupied[c] / counts[c]))  # bounded: rings stay few
            changed = True
        refined.append(h)
    if not changed:
        return grid
    return _build(s_points, cloud, *_layout(mins, maxs, counts, refined), count_occupied=True)


def same_tensor(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Same storage, shape, strides and dtype. For the points: a self search (queries = supports), run in
    cell order; for the lengths: the queries' clouds are the supports' (their cloud ids are reused)."""
    return (a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride()
            and a.dtype == b.dtype)


def _thread_order(grid: CellGrid, self_search: bool, device) -> torch.Tensor:
    """The kernels' ``q_order``: the grid's cell order for a self search, else empty (thread t = query t)."""
    return grid.sorted_index if self_search else torch.empty(0, dtype=torch.int32, device=device)


def _query_args(q_points: torch.Tensor, q_lengths: torch.Tensor, grid: CellGrid, self_search: bool,
                s_lengths: torch.Tensor | None = None):
    """Kernel query arguments: points, cloud ids and the thread order. A self search whose lengths are the
    supports' lengths tensor reuses the grid's cloud ids (no launches)."""
    vec = runtime.vec3_dtype(q_points.dtype)
    same_clouds = self_search and s_lengths is not None and same_tensor(q_lengths, s_lengths)
    q_cloud = grid.cloud if same_clouds else cloud_ids(q_lengths, q_points.shape[0])
    return vec, [runtime.typed(q_points, vec), q_cloud, _thread_order(grid, self_search, q_points.device)]


def _scalar(dtype: torch.dtype):
    return wp.float64 if dtype == torch.float64 else wp.float32


def radius_count(q_points, s_points, q_lengths, s_lengths, radius: float) -> torch.Tensor:
    """(Nq,) int64 number of same-cloud supports with squared distance < radius^2 (uncapped)."""
    device, nq = q_points.device, q_points.shape[0]
    counts = torch.zeros(nq, dtype=torch.int64, device=device)
    if nq == 0 or s_points.shape[0] == 0:
        return counts
    q_points, s_points = q_points.contiguous(), s_points.contiguous()
    grid = radius_grid(s_points, s_lengths, radius)
    vec, qargs = _query_args(q_points, q_lengths, grid, same_tensor(q_points, s_points), s_lengths)
    gargs = grid.args(vec)
    r2 = _scalar(q_points.dtype)(radius * radius)
    runtime.launch(k.radius_count, nq, qargs + [gargs[0]] + gargs[2:] + [r2, counts], device)
    return counts


def radius_search(q_points, s_points, q_lengths, s_lengths, radius: float, neighbor_limit: int) -> torch.Tensor:
    """Warp implementation of :func:`miretr_fast.ops.radius_search` (validated inputs)."""
    device, nq, ns = q_points.device, q_points.shape[0], s_points.shape[0]
    if nq == 0 or ns == 0:
        return torch.full((nq, neighbor_limit), ns, dtype=torch.int64, device=device)
    q_points, s_points = q_points.contiguous(), s_points.contiguous()
    limit = neighbor_limit
    if limit > k.CAPACITIES[-1]:
        # Larger than any compiled capacity: no query can return more than its neighbour count.
        top = int(radius_count(q_points, s_points, q_lengths, s_lengths, radius).max())
        limit = max(1, min(limit, top))
    kernel = k.radius_select_kernel(limit, _scalar(q_points.dtype), device.type == "cuda")
    grid = radius_grid(s_points, s_lengths, radius)
    vec, qargs = _query_args(q_points, q_lengths, grid, same_tensor(q_points, s_points), s_lengths)
    r2 = _scalar(q_points.dtype)(radius * radius)
    # the kernel writes every entry of its (nq, limit) body, padding included
    if limit < neighbor_limit:
        out = torch.full((nq, neighbor_limit), ns, dtype=torch.int64, device=device)
        body = torch.empty((nq, limit), dtype=torch.int64, device=device)
    else:
        out = body = torch.empty((nq, limit), dtype=torch.int64, device=device)
    runtime.launch(kernel, nq, qargs + grid.args(vec) + [r2, limit, wp.int64(ns), body], device)
    if body is not out:
        out[:, :limit].copy_(body)
    return out


def knn(q_points, s_points, kk: int, q_lengths, s_lengths):
    """Warp implementation of :func:`miretr_fast.ops.knn` (validated inputs; lengths are tensors)."""
    device, nq, ns = q_points.device, q_points.shape[0], s_points.shape[0]
    dist = torch.full((nq, kk), math.inf, dtype=q_points.dtype, device=device)
    index = torch.full((nq, kk), ns, dtype=torch.int64, device=device)
    if nq == 0 or ns == 0:
        return dist, index
    q_points, s_points = q_points.contiguous(), s_points.contiguous()
    width = kk
    if kk > k.CAPACITIES[-1]:
        # No query can have more candidates than its cloud holds.
        width = max(1, min(kk, int(s_lengths.max())))
    kernel = k.knn_select_kernel(width, _scalar(q_points.dtype), device.type == "cuda")
    grid = knn_grid(s_points, s_lengths, width)
    vec, qargs = _query_args(q_points, q_lengths, grid, same_tensor(q_points, s_points), s_lengths)
    d_body = dist if width == kk else torch.empty((nq, width), dtype=q_points.dtype, device=device)
    i_body = index if width == kk else torch.empty((nq, width), dtype=torch.int64, device=device)
    runtime.launch(kernel, nq, qargs + grid.args(vec) + [width, wp.int64(ns), d_body,
                                                          i_body], device)
    if width != kk:
        dist[:, :width].copy_(d_body)
        index[:, :width].copy_(i_body)
    return dist, index


def _radius_on_grid(grid: CellGrid, q_points, q_cloud, ns: int, radius: float, neighbor_limit: int,
                    self_search: bool = False):
    """Capped radius search of ``q_points`` (cloud ids ``q_cloud``, (Nq,) int32) in a built grid;
    ``self_search``: the queries are the grid's supports (run in cell order)."""
    device, nq = q_points.device, q_points.shape[0]
    if nq == 0 or ns == 0:
        return torch.full((nq, neighbor_limit), ns, dtype=torch.int64, device=device)
    out = torch.empty((nq, neighbor_limit), dtype=torch.int64, device=device)  # the kernel pads
    kernel = k.radius_select_kernel(neighbor_limit, _scalar(q_points.dtype), device.type == "cuda")
    vec = runtime.vec3_dtype(q_points.dtype)
    qargs = [runtime.typed(q_points.contiguous(), vec), q_cloud, _thread_order(grid, self_search, device)]
    r2 = _scalar(q_points.dtype)(radius * radius)
    runtime.launch(kernel, nq, qargs + grid.args(vec) + [r2, neighbor_limit, wp.int64(ns), out],
                   device)
    return out


def pyramid_neighbors(points: list, lengths: list, radii: list, limits: list):
    """Conv, pooling and upsampling neighbours of a pyramid, one grid per stage.

    Stage l's grid (supports = stage l, cells >= r_l) serves its conv neighbours (radius r_l), the pooling
    neighbours of stage l + 1 (radius r_l) and, as r_l = 2 r_{l-1}, the upsampling neighbours of stage l - 1.
    """
    stages = len(points)
    if any(lim > k.CAPACITIES[-1] for lim in limits):
        return _pyramid_generic(points, lengths, radii, limits)
    grids = [radius_grid(p.contiguous(), n, r) if p.shape[0] > 0 else None for p, n, r in zip(points, lengths, radii)]
    # every query cloud is some stage's support cloud: its grid already holds the cloud id of each point
    clouds = [g.cloud if g is not None else None for g in grids]
    conv, pool, up = [], [], []
    for s in range(stages):
        ns = points[s].shape[0]
        conv.append(_radius_on_grid(grids[s], points[s], clouds[s], ns, radii[s], limits[s], self_search=True))
        if s + 1 < stages:
            pool.append(_radius_on_grid(grids[s], points[s + 1], clouds[s + 1], ns, radii[s], limits[s]))
            ns1 = points[s + 1].shape[0]
            up.append(_radius_on_grid(grids[s + 1], points[s], clouds[s], ns1, 2 * radii[s], limits[s]))
    return conv, pool, up


def _pyramid_generic(points, lengths, radii, limits):
    return reference_pyramid_neighbors(points, lengths, radii, limits, search=radius_search)
