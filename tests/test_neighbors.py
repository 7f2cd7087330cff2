"""radius_search / knn / radius_count: parity torch vs Warp, scipy cKDTree oracle, adversarial cases, bad input."""
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from helpers import random_stacked_points
from miretr_fast import ops
from miretr_fast.kernels import radius_rows as kr


def _scipy_radius(q, s, ql, sl, r, limit):
    """Independent oracle: per cloud cKDTree in float64, sorted by (distance, index), truncated."""
    ns = s.shape[0]
    out = np.full((q.shape[0], limit), ns, dtype=np.int64)
    qo, so = np.concatenate([[0], np.cumsum(ql)]), np.concatenate([[0], np.cumsum(sl)])
    for b in range(len(ql)):
        if sl[b] == 0:
            continue
        sp = s[so[b]:so[b + 1]].astype(np.float64)
        tree = cKDTree(sp)
        for i in range(qo[b], qo[b + 1]):
            cand = np.array(tree.query_ball_point(q[i].astype(np.float64), r), dtype=np.int64)
            d = ((sp[cand] - q[i]) ** 2).sum(1) if len(cand) else np.zeros(0)
            keep = np.lexsort((cand, d))[:limit]
            out[i, : len(keep)] = cand[keep] + so[b]
    return out


def _scipy_knn(q, s, ql, sl, k):
    ns = s.shape[0]
    idx = np.full((q.shape[0], k), ns, dtype=np.int64)
    dist = np.full((q.shape[0], k), np.inf)
    qo, so = np.concatenate([[0], np.cumsum(ql)]), np.concatenate([[0], np.cumsum(sl)])
    for b in range(len(ql)):
        m = int(sl[b])
        if m == 0 or ql[b] == 0:
            continue
        kk = min(k, m)
        d, i = cKDTree(s[so[b]:so[b + 1]].astype(np.float64)).query(q[qo[b]:qo[b + 1]].astype(np.float64), k=kk)
        d, i = d.reshape(-1, kk), i.reshape(-1, kk)
        idx[qo[b]:qo[b + 1], :kk] = i + so[b]
        dist[qo[b]:qo[b + 1], :kk] = d**2
    return dist, idx


def _both_radius(q, s, ql, sl, r, limit):
    a = ops.radius_search(q, s, ql, sl, r, limit, backend="torch")
    b = ops.radius_search(q, s, ql, sl, r, limit, backend="warp")
    assert a.dtype == torch.int64 and a.shape == (q.shape[0], limit)
    assert torch.equal(a, b)
    return a


def _both_knn(q, s, k, ql=None, sl=None):
    da, ia = ops.knn(q, s, k, ql, sl, backend="torch")
    db, ib = ops.knn(q, s, k, ql, sl, backend="warp")
    assert torch.equal(ia, ib)
    assert torch.equal(da, db)  # same arithmetic, FMA off: bitwise equal
    return da, ia


def test_radius_parity_and_scipy_oracle():
    q, ql = random_stacked_points([300, 0, 500])
    s, sl = random_stacked_points([400, 100, 600])
    got = _both_radius(q, s, ql, sl, 0.15, 16)
    want = _scipy_radius(q.numpy(), s.numpy(), ql.numpy(), sl.numpy(), 0.15, 16)
    assert np.array_equal(got.numpy(), want)
    # the cap keeps the closest ones: some rows are full, and they hold the 16 nearest of a larger set
    counts = ops.radius_count(q, s, ql, sl, 0.15, backend="warp")
    assert torch.equal(counts, ops.radius_count(q, s, ql, sl, 0.15, backend="torch"))
    assert int(counts.max()) > 16 and torch.equal((got < s.shape[0]).sum(1), counts.clamp(max=16))


def test_knn_parity_and_scipy_oracle():
    q, ql = random_stacked_points([300, 200])
    s, sl = random_stacked_points([500, 10])  # second cloud smaller than k: padded
    d, i = _both_knn(q, s, 16, ql, sl)
    wd, wi = _scipy_knn(q.numpy(), s.numpy(), ql.numpy(), sl.numpy(), 16)
    assert np.array_equal(i.numpy(), wi)
    assert np.allclose(d.numpy(), wd, rtol=1e-5, atol=1e-7)
    assert torch.isinf(d[300:, 10:]).all() and (i[300:, 10:] == s.shape[0]).all()


def test_duplicates_ties_by_smaller_index():
    base = torch.rand(40, 3)
    s = torch.cat([base, base, base])  # every point three times
    d, i = _both_knn(base, s, 5)
    assert torch.equal(i[:, :3], torch.arange(40)[:, None] + torch.tensor([0, 40, 80]))
    assert (d[:, :3] == 0).all()
    r = _both_radius(base, s, [40], [120], 0.3, 16)
    assert torch.equal(r[:, :3], i[:, :3])


def test_all_points_in_one_cell_and_identical_points():
    s = torch.rand(300, 3) * 1e-4
    _both_radius(s, s, [300], [300], 1.0, 16)
    _both_knn(s, s, 16)
    same = torch.zeros(50, 3)
    d, i = _both_knn(same, same, 8)
    assert torch.equal(i, torch.arange(8).expand(50, 8)) and (d == 0).all()


def test_far_off_coordinates_and_clustered_extent():
    # two tight clusters 1e5 apart in the same cloud: huge empty extent, the grid must stay sparse
    a = torch.rand(200, 3) * 0.05
    s = torch.cat([a, a + 1e5]).to(torch.float32)
    got = _both_radius(s, s, [400], [400], 0.01, 16)
    assert ((got < 200) | (got == 400))[:200].all() and ((got >= 200))[200:].all()
    _both_knn(s, s, 16)
    # the far cluster is quantised by float32 (ulp 0.008 at 1e5): float64 scipy orders its ties differently
    want = _scipy_knn(s.numpy(), s.numpy(), np.array([400]), np.array([400]), 16)[1]
    assert np.array_equal(ops.knn(s, s, 16, backend="warp")[1][:200].numpy(), want[:200])


def test_queries_outside_support_box():
    s = torch.rand(200, 3)
    q = torch.cat([torch.rand(50, 3) * 3 - 1, torch.full((5, 3), 50.0)])
    _both_radius(q, s, [55], [200], 0.2, 16)
    d, i = _both_knn(q, s, 4)
    assert np.array_equal(i.numpy(), _scipy_knn(q.numpy(), s.numpy(), np.array([55]), np.array([200]), 4)[1])


def test_radius_smaller_than_every_distance_and_empty():
    s = torch.rand(100, 3)
    q = s + 0.5
    r = _both_radius(q, s, [100], [100], 1e-6, 16)
    assert (r == 100).all()
    assert ops.radius_search(q[:0], s, [0], [100], 0.1, 16, backend="warp").shape == (0, 16)
    e = ops.radius_search(q, s[:0], [100], [0], 0.1, 4, backend="warp")
    assert (e == 0).all() and e.shape == (100, 4)
    d, i = ops.knn(q, s[:0], 3, backend="warp")
    assert torch.isinf(d).all() and (i == 0).all()


def _across_faces(dtype, offset: float, r: float, seed: int):
    """Queries each with one support at r * s (s < 1) along an axis, face or body diagonal, the query placed so
    that its gaps to the faces it crosses are just under the support's offsets along them (by 1e-7 relative
    in float64, 1e-6 in float32): the support lies just across those faces, in a stencil cell whose face-gap
    bound is within 1e-5 .. 1e-7 of the distance. Two anchor supports pin the grid origin and extent (cell
    r (1 + 1e-4), cell_grid.grid_layout). Returns (q, s, index of each query's support)."""
    g = torch.Generator().manual_seed(seed)
    h = r * (1.0 + 1e-4)
    dirs = []
    for d in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1]):
        for signs in ([1, 1, 1], [-1, 1, 1], [1, -1, 1], [1, 1, -1], [-1, -1, -1]):
            dirs.append([a * b for a, b in zip(d, signs)])
    dirs = torch.tensor(dirs, dtype=torch.float64)
    unit = dirs / dirs.norm(dim=1, keepdim=True)
    scales = [1 - 1e-5, 1 - 1e-3] + ([1 - 1e-7] if dtype == torch.float64 else [])
    tight = 1e-7 if dtype == torch.float64 else 1e-6
    qs, ss = [], []
    for sc in scales:
        cells = torch.randint(1, 8, (len(dirs), 3), generator=g).to(torch.float64)
        step = r * sc * unit.abs()  # the support's offset along each axis
        # axis a with dirs[a] > 0: gap up to the upper face = step (1 - tight); < 0: gap down; 0: mid-cell
        q = torch.where(dirs > 0, (cells + 1) * h - step * (1 - tight),
                        torch.where(dirs < 0, cells * h + step * (1 - tight), (cells + 0.5) * h))
        qs.append(q)
        ss.append(q + r * sc * unit)
    q, sup = torch.cat(qs), torch.cat(ss)
    anchors = torch.tensor([[0.0, 0.0, 0.0], [10 * h] * 3], dtype=torch.float64)
    pts = torch.cat([anchors, sup]) + offset
    return (q + offset).to(dtype), pts.to(dtype), torch.arange(q.shape[0]) + 2


def _radius_family(monkeypatch, family: str) -> None:
    """Select a radius top-k kernel family by the kernels.neighbors switches: "loop" (the CPU default's
    shifting insertion), "unrolled" / "direct" (the register insertion in the scan), "staged", "staged-sort",
    "buffered", "rows" or "rows-r64" (kernels.radius_rows, its scan capped at 64 registers); on the CPU every
    family but "loop" runs the kernels CUDA would."""
    from miretr_fast.kernels import neighbors as kn

    monkeypatch.setattr(kn, "UNROLL_ON_CPU", family != "loop")
    monkeypatch.setattr(kn, "STAGED_MIN_CAP", 0 if family.startswith("staged") else 1 << 30)
    monkeypatch.setattr(kn, "STAGED_SORT_MIN_CAP", 0 if family == "staged-sort" else 1 << 30)
    monkeypatch.setattr(kn, "BUFFERED_MIN_CAP", 0 if family == "buffered" else 1 << 30)
    monkeypatch.setattr(kn, "ROWS_MIN_CAP", 0 if family.startswith("rows") else 1 << 30)
    monkeypatch.setattr(kr, "MAX_REGISTERS", 64 if family == "rows-r64" else None)


@pytest.mark.parametrize("variant", ["loop", "unrolled", "staged", "staged-sort", "buffered", "rows"])
@pytest.mark.parametrize("dtype,offset", [(torch.float32, 0.0), (torch.float64, 0.0), (torch.float64, 1e6)])
def test_trimmed_stencil_keeps_neighbours_at_the_reach(monkeypatch, variant, dtype, offset):
    """The radius kernels skip stencil rows and x-neighbour cells whose face gaps reach the radius
    (cell_grid.TRIM_SLACK); supports just across the faces at just under the radius (:func:`_across_faces`)
    are still found, as the reference finds them, by the search (each top-k variant), the counts and the fused
    pyramid kernel (a reach cut by 5e-5 relative fails this test)."""
    from miretr_fast.bindings import pyramid as bp

    _radius_family(monkeypatch, variant)
    r = 0.1
    q, s, own = _across_faces(dtype, offset, r, seed=3)
    ql, sl = torch.tensor([q.shape[0]]), torch.tensor([s.shape[0]])
    got = _both_radius(q, s, ql, sl, r, 32 if variant == "rows" else 16)  # rows: capacities 32 and 64
    assert (got == own[:, None]).any(1).all()  # every query found its support across the faces
    counts = ops.radius_count(q, s, ql, sl, r, backend="warp")
    assert torch.equal(counts, ops.radius_count(q, s, ql, sl, r, backend="torch"))
    # the fused pyramid's multi-set kernel (one stage, its conv neighbours): the queries are the supports
    both = torch.cat([s, q])
    bl = torch.tensor([both.shape[0]])
    conv = bp._fused(both, bl, 1, r / 2.5, [r], [16])[2][0]
    assert torch.equal(conv, ops.radius_search(both, both, bl, bl, r, 16, backend="torch"))
    assert (conv[s.shape[0]:] == own[:, None]).any(1).all()


def test_float64_radius_parity():
    q, ql = random_stacked_points([200, 100], dtype=torch.float64)
    got = _both_radius(q, q, ql, ql, 0.2, 16)
    assert (got[:, 0] == torch.arange(300)).all()  # self first at distance 0


def test_knn_sq_dists_gradcheck():
    q = torch.rand(12, 3, dtype=torch.float64, requires_grad=True)
    s = torch.rand(20, 3, dtype=torch.float64, requires_grad=True)
    d, _ = ops.knn(q, s, 4, backend="torch")
    assert d.requires_grad
    torch.autograd.gradcheck(lambda a, b: ops.knn(a, b, 4, backend="torch")[0], (q, s))


def test_knn_grad_matches_explicit_formula_warp():
    q = torch.rand(30, 3, requires_grad=True)
    s = torch.rand(50, 3)
    d, i = ops.knn(q, s, 3, backend="warp")
    d.sum().backward()
    want = (2 * (q[:, None, :] - s[i])).sum(1)
    assert torch.allclose(q.grad, want.detach(), atol=1e-6)


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_bad_input(backend):
    p = torch.rand(10, 3)
    with pytest.raises(TypeError, match="q_points"):
        ops.radius_search(p.long(), p, [10], [10], 0.1, 4, backend=backend)
    with pytest.raises(ValueError, match="s_points"):
        ops.radius_search(p, p[:, :2], [10], [10], 0.1, 4, backend=backend)
    with pytest.raises(ValueError, match="radius"):
        ops.radius_search(p, p, [10], [10], 0.0, 4, backend=backend)
    with pytest.raises(ValueError, match="neighbor_limit"):
        ops.radius_search(p, p, [10], [10], 0.1, 0, backend=backend)
    with pytest.raises(ValueError, match="q_lengths"):
        ops.radius_search(p, p, [4, 5], [10], 0.1, 4, backend=backend)
    with pytest.raises(ValueError, match="one entry per cloud"):
        ops.radius_search(p, p, [5, 5], [10], 0.1, 4, backend=backend)
    with pytest.raises(ValueError, match="NaN"):
        ops.knn(torch.full((2, 3), float("nan")), p, 2, backend=backend)
    with pytest.raises(ValueError, match="k must be"):
        ops.knn(p, p, 0, backend=backend)
    with pytest.raises(TypeError, match="dtype"):
        ops.knn(p, p.double(), 2, backend=backend)
    with pytest.raises(ValueError, match="together"):
        ops.knn(p, p, 2, q_lengths=[10], backend=backend)
    with pytest.raises(ValueError, match="backend"):
        ops.knn(p, p, 2, backend="numpy")


@pytest.mark.cuda
@pytest.mark.parametrize("family", ["direct", "staged", "staged-sort", "buffered", "rows", "rows-r64"])
@pytest.mark.parametrize("limit", [16, 32, 64])
def test_cuda_radius_kernel_families(monkeypatch, limit, family):
    """Every radius top-k family on CUDA against the reference: 2-96 candidates per query (buffers that fit,
    overflow, and more or fewer candidates than the limit), duplicated points (ties by index)."""
    from miretr_fast.kernels import neighbors as kn

    _radius_family(monkeypatch, family)
    if family.startswith("rows"):
        assert kr.is_rows_kernel(kn.radius_select_kernel(limit, kn.wp.float32, cuda=True)) == (limit > 16)
    g = torch.Generator().manual_seed(11 + limit)
    p = torch.rand(5000, 3, generator=g)
    p[100:140] = p[5]
    lengths = torch.tensor([4000, 1000])
    want = ops.radius_search(p, p, lengths, lengths, 0.16, limit, backend="torch")
    counts = ops.radius_count(p, p, lengths, lengths, 0.16, backend="torch")
    assert (counts > kn.STAGE_SIZE).any() and (counts < limit).any()
    got = ops.radius_search(p.cuda(), p.cuda(), lengths.cuda(), lengths.cuda(), 0.16, limit, backend="warp")
    assert torch.equal(got.cpu(), want)
    # the composed pyramid's path (a self search on a built grid, threads in cell order) takes them too
    from miretr_fast.bindings import pyramid as bp

    conv = bp._composed(p.cuda(), lengths.cuda(), 1, 0.16 / 2.5, [0.16], [limit])[2][0]
    assert torch.equal(conv.cpu(), want)


@pytest.mark.cuda
@pytest.mark.parametrize("limit", [16, 32, 64])
def test_cuda_parity(limit):
    g = torch.Generator().manual_seed(limit)
    q = torch.rand(20000, 3, generator=g)
    s = torch.cat([torch.rand(15000, 3, generator=g), torch.rand(5000, 3, generator=g) * 1e-3 + 1e4])
    ql, sl = torch.tensor([12000, 8000]), torch.tensor([15000, 5000])
    want_r = ops.radius_search(q, s, ql, sl, 0.05, limit, backend="torch")
    got_r = ops.radius_search(q.cuda(), s.cuda(), ql.cuda(), sl.cuda(), 0.05, limit, backend="warp")
    assert torch.equal(got_r.cpu(), want_r)
    want_d, want_i = ops.knn(q, s, limit, ql, sl, backend="torch")
    got_d, got_i = ops.knn(q.cuda(), s.cuda(), limit, ql.cuda(), sl.cuda(), backend="warp")
    assert torch.equal(got_i.cpu(), want_i) and torch.equal(got_d.cpu(), want_d)


# ---- grid lookup paths (dense cell table / binary search), query order, top-k variants ----


@pytest.fixture(params=["dense", "sparse"])
def lookup(request, monkeypatch):
    """Force the grids' cell lookup: the dense table (any key range up to 4096 cells per point; trusted grids
    allocate that many) or the binary-search fallback."""
    from miretr_fast.bindings import grid_build as gb

    if request.param == "dense":
        monkeypatch.setattr(gb, "DENSE_CELLS_PER_POINT", 4096)
    else:
        monkeypatch.setattr(gb, "DENSE_CELLS_PER_POINT", 0)
        monkeypatch.setattr(gb, "DENSE_CELLS_SLACK", -1)
    return request.param


@pytest.fixture(params=["loop", "unrolled"])
def topk(request, monkeypatch):
    """Run the CPU launches with the shifting-loop (CPU default) or the unrolled (CUDA) top-k insertion."""
    from miretr_fast.kernels import neighbors as kn

    monkeypatch.setattr(kn, "UNROLL_ON_CPU", request.param == "unrolled")
    return request.param


def _clustered(lengths, seed):
    """Stacked clouds with duplicates (exact ties) and coarse coordinates (many equal distances)."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for m in lengths:
        p = torch.randint(0, 8, (m, 3), generator=g).to(torch.float32) * 0.05
        if m > 4:
            p[m // 2:m // 2 + m // 4] = p[:m // 4]  # a quarter are exact copies of earlier points
        parts.append(p)
    return torch.cat(parts), torch.tensor(lengths)


def _host_cell_keys(points, lengths, grid):
    """Independent float64 torch evaluation of every point's cell key from a grid's layout."""
    cloud = torch.repeat_interleave(torch.arange(lengths.numel()), lengths)
    f = torch.floor((points.double() - grid.origin[cloud]) / grid.cell[cloud, None])
    ijk = torch.minimum(f.clamp(min=0), (grid.dims[cloud] - 1).double()).long()
    return grid.base[cloud] + ijk[:, 0] + grid.dims[cloud, 0] * (ijk[:, 1] + grid.dims[cloud, 1] * ijk[:, 2])


@pytest.mark.parametrize("mode", ["trusted", "exact", "checked"])
def test_grid_picks_dense_table_unless_key_range_is_huge(mode):
    """Grids are laid out on the device: the host layout of the same boxes and cell sizes, the dense table
    used (num_cells = N) while the key range fits 8 cells per point, with an empty cloud among the others.
    Beyond that a sorted grid binary-searches its sorted point keys (num_cells = -N - 1) and a counted
    (checked) grid reports itself unusable, so the search rebuilds by sorting. Table sizes: exact when the
    key range is known, the largest otherwise."""
    from miretr_fast.bindings import grid_build as gb
    from miretr_fast.bindings import neighbors as nb
    from miretr_fast.bindings import runtime
    from miretr_fast.kernels import cell_grid as kc

    runtime.ensure_init()
    s, sl = random_stacked_points([300, 0, 200])
    parts = s.split(sl.tolist())
    mins = [p.double().amin(0).tolist() if len(p) else [0.0] * 3 for p in parts]
    maxs = [p.double().amax(0).tolist() if len(p) else [0.0] * 3 for p in parts]
    origin, cell, dims, base, total = nb._layout_lists(mins, maxs, sl.tolist(), [0.1 * (1.0 + 1e-4)] * 3,
                                                       gb.axis_cap(3))
    dims[1] = [1, 1, 1]  # the device layout gives an empty cloud one (empty) cell: keys always in range
    base[2] += 1
    total += 1
    grid, _, pending = gb.build_grid(s, sl, radius=0.1, checked=mode == "checked",
                                     total=total if mode == "exact" else None)
    assert (pending is not None) == (mode == "checked") and (pending is None or pending.finish() is None)
    assert torch.equal(grid.origin, torch.tensor(origin, dtype=torch.float64))
    assert torch.equal(grid.cell, torch.tensor(cell, dtype=torch.float64))
    assert torch.equal(grid.dims, torch.tensor(dims)) and torch.equal(grid.base, torch.tensor(base))
    assert grid.cell_lb.numel() == (total + 1 if mode == "exact" else gb.dense_capacity(500) + 1)
    assert int(grid.num_cells[0]) == 500
    keys = _host_cell_keys(s, sl, grid)
    # every support sits in its cell's range of the sorted order; cell_lb[key] = first point with a key >= key
    assert torch.equal(torch.sort(keys[grid.sorted_index.long()]).values, keys[grid.sorted_index.long()])
    assert torch.equal(grid.sorted_points, s[grid.sorted_index.long()])
    want_lb = torch.searchsorted(torch.sort(keys).values, torch.arange(total + 1))
    assert torch.equal(grid.cell_lb[:total + 1].long(), want_lb)
    a = torch.rand(200, 3) * 0.05
    far = torch.cat([a, a + 1e5])  # huge empty extent: the key range is far above 8 cells per point
    grid, _, pending = gb.build_grid(far, torch.tensor([400]), radius=0.01, checked=mode == "checked")
    if mode == "checked":
        assert int(grid.num_cells[0]) == kc.GRID_UNUSABLE and pending.finish() > gb.dense_capacity(400)
    else:
        assert int(grid.num_cells[0]) == -401 and torch.all(grid.cell_keys[1:] >= grid.cell_keys[:-1])
    got = ops.radius_search(far, far, torch.tensor([400]), torch.tensor([400]), 0.01, 16, backend="warp")
    assert torch.equal(got, ops.radius_search(far, far, torch.tensor([400]), torch.tensor([400]), 0.01, 16,
                                              backend="torch"))
    assert nb.dense_table_ok(8 * 1000 + 1024, 1000) and not nb.dense_table_ok(8 * 1000 + 1025, 1000)


@pytest.mark.parametrize("limit", [16, 20, 32, 40, 64, 128])
def test_radius_paths_self_and_distinct_queries(lookup, topk, limit):
    s, sl = _clustered([500, 0, 300, 7], seed=limit)
    s[:40] = s[0]  # 40 copies of one point: ties at distance 0 beyond limit 16 and 32
    want = ops.radius_search(s, s, sl, sl, 0.12, limit, backend="torch")
    assert int(ops.radius_count(s, s, sl, sl, 0.12, backend="torch").max()) > min(limit, 64)  # the cap binds
    got_self = ops.radius_search(s, s, sl, sl, 0.12, limit, backend="warp")  # same tensor: cell order
    got_copy = ops.radius_search(s.clone(), s, sl, sl, 0.12, limit, backend="warp")  # input order
    assert torch.equal(got_self, want) and torch.equal(got_copy, want)
    counts = ops.radius_count(s, s, sl, sl, 0.12, backend="warp")
    assert torch.equal(counts, ops.radius_count(s, s, sl, sl, 0.12, backend="torch"))
    # the same tensor split into clouds differently: each query keeps its own cloud from q_lengths
    ql = torch.tensor([300, 200, 300, 7])
    want = ops.radius_search(s, s, ql, sl, 0.12, limit, backend="torch")
    assert torch.equal(ops.radius_search(s, s, ql, sl, 0.12, limit, backend="warp"), want)
    # distinct query set with queries outside the support boxes
    q, qlen = random_stacked_points([100, 50, 80, 30], scale=0.8, offset=-0.1)
    _both_radius(q, s, qlen, sl, 0.12, limit)


@pytest.mark.parametrize("k", [16, 24, 32, 64, 128])
def test_knn_paths_self_and_distinct_queries(lookup, topk, k):
    s, sl = _clustered([600, 90, 0, 250], seed=k)  # the second cloud is smaller than k = 128: padded rows
    want_d, want_i = ops.knn(s, s, k, sl, sl, backend="torch")
    for q in (s, s.clone()):
        d, i = ops.knn(q, s, k, sl, sl, backend="warp")
        assert torch.equal(i, want_i) and torch.equal(d, want_d)
    q, ql = random_stacked_points([70, 40, 0, 60], scale=0.7)
    _both_knn(q, s, k, ql, sl)


def test_far_off_clusters_on_both_lookups(lookup, topk):
    a = torch.rand(150, 3) * 0.05
    s = torch.cat([a, a + 1e3, a[:20]])  # far cluster + duplicates of the first
    _both_radius(s, s, [320], [320], 0.01, 16)
    _both_knn(s, s, 32)


@pytest.mark.parametrize("limits", [[20, 40, 33], [16, 128, 9]])
def test_fused_pyramid_paths(lookup, topk, limits):
    from miretr_fast.bindings import pyramid as bp
    from miretr_fast.bindings import runtime

    runtime.ensure_init()
    g = torch.Generator().manual_seed(5)
    pts = torch.rand(900, 3, generator=g) * 0.12  # ~40 conv neighbours per point at stage 0
    lens = torch.tensor([600, 0, 300])
    radii = [0.025 * 2**s for s in range(3)]
    fused = bp._fused(pts, lens, 3, 0.01, radii, limits)
    composed = bp._composed(pts, lens, 3, 0.01, radii, limits)
    for a, b in zip(fused, composed):
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    t = ops.precompute_pyramid(pts, lens, 3, 0.01, 0.025, limits, backend="torch")
    assert all(torch.equal(x, y) for x, y in zip(t.neighbors, fused[2]))


@pytest.mark.parametrize("family", ["staged", "staged-sort", "buffered", "rows"])
@pytest.mark.parametrize("limit", [16, 64])
def test_staged_radius_buffer_overflow(monkeypatch, limit, family):
    """The buffering kernels (CUDA's staged one from STAGED_MIN_CAP, here forced on CPU) with far more
    in-range candidates than their buffer holds (STAGE_SIZE): each full buffer is inserted and the scan
    resumes (staged), or the query scans again with insertion (buffered); results exact."""
    from miretr_fast.kernels import neighbors as kn

    _radius_family(monkeypatch, family)
    if family == "rows":
        limit = max(limit, 32)  # the rows family's capacities are 32 and 64
    cap = kn.capacity(limit)
    want = (kn._make_radius_buffered(cap) if family == "buffered"
            else kr.rows_kernel(cap) if family == "rows"
            else kn._make_radius(cap, kn.wp.float32, True, staged=True, sort_buffer=family == "staged-sort"))
    assert kn.radius_select_kernel(limit, kn.wp.float32) is want
    g = torch.Generator().manual_seed(limit)
    s = torch.cat([torch.rand(300, 3, generator=g) * 0.01, torch.rand(200, 3, generator=g)])
    s[310:330] = s[0]  # exact duplicates: ties by index across the buffer boundary
    sl = torch.tensor([500])
    assert int(ops.radius_count(s, s, sl, sl, 0.05, backend="torch").max()) > 3 * kn.STAGE_SIZE
    _both_radius(s, s, sl, sl, 0.05, limit)
    q = torch.rand(50, 3, generator=g) * 0.01
    _both_radius(q, s, torch.tensor([50]), sl, 0.05, limit)


@pytest.mark.parametrize("family", ["staged-sort", "buffered", "rows"])
@pytest.mark.parametrize("limit", [16, 32, 64])
def test_sorted_buffer_kernels_match_reference(monkeypatch, limit, family):
    """STAGED_SORT_MIN_CAP / BUFFERED_MIN_CAP: queries whose candidates all fit the buffer (up to STAGE_SIZE,
    more or fewer than the limit) are sorted in the buffer, the rest (more than STAGE_SIZE) take the register
    top-k (staged-sort) or a second, inserting scan (buffered); exact, ties by index (duplicated points)."""
    from miretr_fast.kernels import neighbors as kn

    _radius_family(monkeypatch, family)
    if family == "rows":
        limit = {16: 20, 32: 32, 64: 64}[limit]  # capacities 32 and 64 (20: a limit below the capacity)
        assert kr.is_rows_kernel(kn.radius_select_kernel(limit, kn.wp.float32))
    g = torch.Generator().manual_seed(7 + limit)
    p = torch.rand(500, 3, generator=g)
    p[100:120] = p[5]
    lengths = torch.tensor([400, 100])  # 2-96 neighbours in range per query
    counts = ops.radius_count(p, p, lengths, lengths, 0.35, backend="torch")
    fits = counts <= kn.STAGE_SIZE
    assert fits.any() and (~fits).any() and (counts < limit).any()
    assert limit == kn.STAGE_SIZE or ((counts > limit) & fits).any()  # sorted buffers longer than the limit
    _both_radius(p, p, lengths, lengths, 0.35, limit)
    _both_radius(p.double(), p.double(), lengths, lengths, 0.35, limit)
    # the composed pyramid's self search on a built grid (threads in cell order) takes the same kernel
    from miretr_fast.bindings import pyramid as bp

    conv = bp._composed(p, lengths, 1, 0.35 / 2.5, [0.35], [limit])[2][0]
    assert torch.equal(conv, ops.radius_search(p, p, lengths, lengths, 0.35, limit, backend="torch"))


def test_default_radius_family_per_capacity():
    """The defaults measured on the H100 (bench/RESULTS.md, run 16): on CUDA, float32, the rows family serves
    capacity 64 and the register kernels 16 and 32; float64 and CPU launches never take the rows family."""
    from miretr_fast.kernels import neighbors as kn

    assert kn.ROWS_MIN_CAP == 64
    f32, f64 = kn.wp.float32, kn.wp.float64
    assert kr.is_rows_kernel(kn.radius_select_kernel(64, f32, cuda=True))
    assert kr.is_rows_kernel(kn.radius_select_kernel(40, f32, cuda=True))  # capacity 64
    assert not kr.is_rows_kernel(kn.radius_select_kernel(32, f32, cuda=True))
    assert not kr.is_rows_kernel(kn.radius_select_kernel(16, f32, cuda=True))
    assert not kr.is_rows_kernel(kn.radius_select_kernel(64, f64, cuda=True))
    assert not kr.is_rows_kernel(kn.radius_select_kernel(64, f32, cuda=False))
