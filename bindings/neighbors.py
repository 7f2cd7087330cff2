"""``radius_search``, ``knn`` and ``radius_count`` on Warp: a sorted sparse cell grid + one thread per query.

Inputs are validated by :mod:`miretr_fast.ops.neighbors`: fully on the host for the plain entries, or, for
the ``unchecked`` entries the public ops call on user input, only their types and shapes, the values being
checked by the grid build itself with its one device read (:mod:`miretr_fast.bindings.grid_build`). Inside
``ops.trusted_inputs`` nothing is read back. All buffers are torch tensors viewed by Warp without copies, on
torch's current stream. Outputs are integer indices (and, for kNN, squared distances): nothing to
differentiate here; :func:`miretr_fast.ops.knn` recomputes differentiable distances from the indices when
asked.

Cell sizes (:func:`miretr_fast.kernels.cell_grid.grid_layout`). Radius search: ``radius * (1 + 1e-4)`` (so
the 3x3x3 stencil provably holds every neighbour despite float rounding), enlarged when a cloud's extent
would need more than ``axis_cap`` cells per axis (far-off points: the grid stays sparse either way, only the
key space is bounded). kNN: the smaller of a volumetric and a surface estimate, about max(2, k / 2) points
per occupied cell on surface data, in one build.

Cell lookup. When the key range over all clouds is small (``grid_build.dense_table_ok``: at most
``DENSE_CELLS_PER_POINT * N + DENSE_CELLS_SLACK`` keys, so at most 4 bytes x 8 = 32 bytes per point), the grid
has the dense table ``cell_lb`` and a row lookup is two loads; otherwise (far-off points, huge empty extents)
queries binary-search the sorted point keys, whose memory is bounded by N.

Query order. A self search (the query tensor is the support tensor: same storage, shape and strides) runs its
threads in the grid's cell order (``q_order = sorted_index``, see :mod:`miretr_fast.kernels.neighbors`), which
makes a warp's loads coherent on CUDA. Each query still uses its own cloud id from ``q_lengths``, so the
results do not depend on this choice. Distinct query sets keep their input order: sorting them would cost a
key pass plus a radix sort per call, and the pyramid's distinct sets (pooling and upsampling queries) are
grid_subsample outputs, already in voxel order.
"""
from __future__ import annotations

import math

import torch
import warp as wp

from miretr_fast.kernels import neighbors as k, radius_rows as kr
from miretr_fast.ops import _validate as check
from miretr_fast.reference.neighbors import pyramid_neighbors as reference_pyramid_neighbors

from . import runtime
from .grid_build import CellGrid, axis_cap, build_grid, dense_capacity, dense_table_ok  # noqa: F401 (re-exported)


def dense_table(total: int, n: int, device) -> torch.Tensor:
    """The (total + 1,) int32 buffer of ``cell_lb`` if :func:`dense_table_ok`, else an empty tensor (the
    kernels then binary-search the occupied cells). The scatter launch fills it (over max(n, total + 1)
    threads). Used by the fused pyramid (``bindings.pyramid``)."""
    return torch.empty(total + 1 if dense_table_ok(total, n) else 0, dtype=torch.int32, device=device)


def _layout_lists(mins: list, maxs: list, counts: list[int], cells: list[float], cap: int):
    """Host-side grid layout per cloud in plain Python (the fused pyramid's; ``cell_grid.grid_layout`` is
    the device twin): origin, cell size (enlarged to the axis cap), dims, key base (lists) and the total key
    count."""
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


def radius_grid(s_points: torch.Tensor, s_lengths: torch.Tensor, radius: float) -> CellGrid:
    """Grid for radius queries (trusted inputs: no host read)."""
    return build_grid(s_points, s_lengths, radius=radius)[0]


def same_tensor(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Same storage, shape, strides and dtype. For the points: a self search (queries = supports), run in
    cell order; for the lengths: the queries' clouds are the supports' (their cloud ids are reused)."""
    return (a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride()
            and a.dtype == b.dtype)


def _thread_order(grid: CellGrid, self_search: bool, device) -> torch.Tensor:
    """The kernels' ``q_order``: the grid's cell order for a self search, else empty (thread t = query t; the
    grid's own empty int32 ``cell_start``, the same object every call of a workspace grid)."""
    return grid.sorted_index if self_search else grid.cell_start


def _grid_and_queries(q_points, s_points, q_lengths, s_lengths, checked: bool, radius: float | None = None,
                      knn_k: int = 0, total: int | None = None):
    """Build the supports' grid (see ``grid_build.build_grid`` for ``checked`` / ``total``) and the query
    kernel arguments: points, cloud ids (a self search with the supports' lengths tensor reuses the grid's)
    and thread order. Returns (grid, vec, query args, pending checks or None)."""
    self_search = same_tensor(q_points, s_points)
    same_lengths = same_tensor(q_lengths, s_lengths)
    grid, q_cloud, pending = build_grid(s_points, s_lengths, radius=radius, knn_k=knn_k,
                                        q_points=None if self_search else q_points,
                                        q_lengths=None if same_lengths else q_lengths, checked=checked,
                                        total=total)
    vec = runtime.vec3_dtype(q_points.dtype)
    return grid, vec, [runtime.typed(q_points, vec), q_cloud, _thread_order(grid, self_search, q_points.device)], \
        pending


def _searched(q_points, s_points, q_lengths, s_lengths, checked: bool, query, **grid_kw) -> None:
    """Build, run ``query(grid, vec, qargs)``, then settle a checked build's value checks (raising for bad
    input); when its counted grid's keys outgrew the dense table, rebuild by sorting and query again."""
    grid, vec, qargs, pending = _grid_and_queries(q_points, s_points, q_lengths, s_lengths, checked, **grid_kw)
    query(grid, vec, qargs)
    if pending is not None:
        total = pending.finish()
        if total is not None:
            grid, vec, qargs, _ = _grid_and_queries(q_points, s_points, q_lengths, s_lengths, False, total=total,
                                                    **grid_kw)
            query(grid, vec, qargs)


# the arguments of a query launch that change between calls on one workspace grid (CellGrid.launch_query):
# the query points, then after the grid's 10 arguments the scalars and the outputs
_QUERY_VARYING = (0, 13, 14, 15, 16)


def _scalar(dtype: torch.dtype):
    return wp.float64 if dtype == torch.float64 else wp.float32


def _device_checkable(q_points, s_points, s_lengths) -> bool:
    return q_points.shape[0] > 0 and s_points.shape[0] > 0 and s_lengths.numel() > 0


def _checked_on_host(checked: bool, q_points, s_points, q_lengths, s_lengths) -> bool:
    """The value checks of a ``checked`` call that takes a path without the checked grid build, done on the
    host; returns False (what is left to check)."""
    if checked:
        check.query_support_values(q_points, s_points, q_lengths, s_lengths)
    return False


def radius_count(q_points, s_points, q_lengths, s_lengths, radius: float, checked: bool = False) -> torch.Tensor:
    """(Nq,) int64 number of same-cloud supports with squared distance < radius^2 (uncapped)."""
    device, nq = q_points.device, q_points.shape[0]
    if not _device_checkable(q_points, s_points, s_lengths):
        _checked_on_host(checked, q_points, s_points, q_lengths, s_lengths)
        return torch.zeros(nq, dtype=torch.int64, device=device)
    q_points, s_points = q_points.contiguous(), s_points.contiguous()
    r2 = _scalar(q_points.dtype)(radius * radius)
    counts = torch.empty(nq, dtype=torch.int64, device=device)

    def query(grid, vec, qargs):
        gargs = grid.args(vec)
        grid.launch_query(k.radius_count, nq, qargs + [gargs[0]] + gargs[2:] + [r2, counts], (0, 12, 13), device)

    _searched(q_points, s_points, q_lengths, s_lengths, checked, query, radius=radius)
    return counts


class _RowSort:
    """The second launch of a :mod:`kernels.radius_rows` search (the scan leaves unsorted keys and counts):
    ``args`` / ``varying`` extend the scan's inputs, :meth:`sort` sorts the rows; a no-op for other kernels."""

    def __init__(self, kernel, nq: int, device: torch.device):
        self.device = device
        self.counts = torch.empty(nq, dtype=torch.int32, device=device) if kr.is_rows_kernel(kernel) else None
        self.args = [] if self.counts is None else [self.counts]
        self.varying = () if self.counts is None else (_QUERY_VARYING[-1] + 1,)

    def sort(self, out: torch.Tensor, limit: int, ns: int) -> None:
        if self.counts is None:
            return
        args = [out, self.counts, limit, wp.int64(ns)]
        if self.device.type == "cuda":
            runtime.launch(kr.sort_rows, out.shape[0] * 32, args, self.device)  # a warp per row
        else:
            runtime.launch(kr.sort_rows_serial, out.shape[0], args, self.device)


def radius_search(q_points, s_points, q_lengths, s_lengths, radius: float, neighbor_limit: int,
                  checked: bool = False) -> torch.Tensor:
    """Warp implementation of :func:`miretr_fast.ops.radius_search` (validated inputs, or with ``checked`` the
    value checks done here, see :func:`radius_search_unchecked`)."""
    device, nq, ns = q_points.device, q_points.shape[0], s_points.shape[0]
    if not _device_checkable(q_points, s_points, s_lengths):
        _checked_on_host(checked, q_points, s_points, q_lengths, s_lengths)
        return torch.full((nq, neighbor_limit), ns, dtype=torch.int64, device=device)
    q_points, s_points = q_points.contiguous(), s_points.contiguous()
    limit = neighbor_limit
    if limit > k.CAPACITIES[-1]:
        checked = _checked_on_host(checked, q_points, s_points, q_lengths, s_lengths)
        # Larger than any compiled capacity: no query can return more than its neighbour count.
        top = int(radius_count(q_points, s_points, q_lengths, s_lengths, radius).max())
        limit = max(1, min(limit, top))
    kernel = k.radius_select_kernel(limit, _scalar(q_points.dtype), device.type == "cuda")
    r2 = _scalar(q_points.dtype)(radius * radius)
    # the kernel writes every entry of its (nq, limit) body, padding included
    if limit < neighbor_limit:
        out = torch.full((nq, neighbor_limit), ns, dtype=torch.int64, device=device)
        body = torch.empty((nq, limit), dtype=torch.int64, device=device)
    else:
        out = body = torch.empty((nq, limit), dtype=torch.int64, device=device)

    rows = _RowSort(kernel, nq, device)

    def query(grid, vec, qargs):
        grid.launch_query(kernel, nq, qargs + grid.args(vec) + [r2, limit, wp.int64(ns), body] + rows.args,
                          _QUERY_VARYING + rows.varying, device)
        rows.sort(body, limit, ns)

    _searched(q_points, s_points, q_lengths, s_lengths, checked, query, radius=radius)
    if body is not out:
        out[:, :limit].copy_(body)
    return out


def knn(q_points, s_points, kk: int, q_lengths, s_lengths, checked: bool = False):
    """Warp implementation of :func:`miretr_fast.ops.knn` (validated inputs; lengths are tensors; with
    ``checked`` the value checks are done here, see :func:`knn_unchecked`)."""
    device, nq, ns = q_points.device, q_points.shape[0], s_points.shape[0]
    if not _device_checkable(q_points, s_points, s_lengths):
        _checked_on_host(checked, q_points, s_points, q_lengths, s_lengths)
        return (torch.full((nq, kk), math.inf, dtype=q_points.dtype, device=device),
                torch.full((nq, kk), ns, dtype=torch.int64, device=device))
    q_points, s_points = q_points.contiguous(), s_points.contiguous()
    width = kk
    if kk > k.CAPACITIES[-1]:
        checked = _checked_on_host(checked, q_points, s_points, q_lengths, s_lengths)
        # No query can have more candidates than its cloud holds.
        width = max(1, min(kk, int(s_lengths.max())))
    kernel = k.knn_select_kernel(width, _scalar(q_points.dtype), device.type == "cuda")
    if width == kk:  # the kernel writes every entry, padding included
        dist = d_body = torch.empty((nq, kk), dtype=q_points.dtype, device=device)
        index = i_body = torch.empty((nq, kk), dtype=torch.int64, device=device)
    else:
        dist = torch.full((nq, kk), math.inf, dtype=q_points.dtype, device=device)
        index = torch.full((nq, kk), ns, dtype=torch.int64, device=device)
        d_body = torch.empty((nq, width), dtype=q_points.dtype, device=device)
        i_body = torch.empty((nq, width), dtype=torch.int64, device=device)

    def query(grid, vec, qargs):
        grid.launch_query(kernel, nq, qargs + grid.args(vec) + [width, wp.int64(ns), d_body, i_body],
                          _QUERY_VARYING, device)

    _searched(q_points, s_points, q_lengths, s_lengths, checked, query, knn_k=width)
    if width != kk:
        dist[:, :width].copy_(d_body)
        index[:, :width].copy_(i_body)
    return dist, index


def radius_search_unchecked(q_points, s_points, q_lengths, s_lengths, radius: float, neighbor_limit: int):
    """:func:`radius_search` on inputs whose types, shapes and devices were checked: the grid build validates
    the values (finite points, lengths) with its one device read and raises the host checks' ValueError."""
    return radius_search(q_points, s_points, q_lengths, s_lengths, radius, neighbor_limit, checked=True)


def radius_count_unchecked(q_points, s_points, q_lengths, s_lengths, radius: float):
    return radius_count(q_points, s_points, q_lengths, s_lengths, radius, checked=True)


def knn_unchecked(q_points, s_points, kk: int, q_lengths, s_lengths):
    return knn(q_points, s_points, kk, q_lengths, s_lengths, checked=True)


# the public ops hand the value checks to these entries (see miretr_fast.ops._validate.device_checked_entry)
radius_search.unchecked = radius_search_unchecked
radius_count.unchecked = radius_count_unchecked
knn.unchecked = knn_unchecked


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
    rows = _RowSort(kernel, nq, device)
    runtime.launch(kernel, nq, qargs + grid.args(vec) + [r2, neighbor_limit, wp.int64(ns), out] + rows.args,
                   device)
    rows.sort(out, neighbor_limit, ns)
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
