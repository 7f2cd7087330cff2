"""The fused grid build of radius search / kNN (bindings/grid_build.py): cloud boxes by ordered int keys,
the device layout's cell rules, and the value checks done by its single device read."""
import numpy as np
import pytest
import torch

from miretr_fast import ops
from miretr_fast.bindings import grid_build as gb
from miretr_fast.bindings import runtime
from miretr_fast.kernels import cloud_bounds as cb


@pytest.fixture(autouse=True)
def _init():
    runtime.ensure_init()


def _boxes(points, lengths, per_lane):
    """Run the bounds kernel with ``per_lane`` points per lane; returns cloud ids, (lo, hi) per cloud, flag."""
    n, b, dev = points.shape[0], lengths.numel(), points.device
    slots = torch.full((cb.NUM_SLOTS * b * 6,), 2**31 - 1, dtype=torch.int32, device=dev)
    status = torch.full((1,), 2**31 - 1, dtype=torch.int32, device=dev)
    cloud = torch.empty(n, dtype=torch.int32, device=dev)
    threads = -(-n // (32 * per_lane)) * 32
    runtime.launch(cb.cloud_ids_and_boxes, threads,
                   [runtime.typed(points, runtime.vec3_dtype(points.dtype)), lengths, per_lane, cloud, slots,
                    status], points.device)
    keys = slots.view(cb.NUM_SLOTS, b, 6).amin(0).cpu()
    return cloud.cpu(), keys, int(status[0]) != 2**31 - 1


def _key_to_float(keys: torch.Tensor) -> torch.Tensor:
    """Independent inverse of the ordered key (numpy bit casts)."""
    k = keys.numpy().astype(np.int32)
    bits = np.where(k >= 0, k, k ^ np.int32(0x7FFFFFFF)).astype(np.int32)
    return torch.from_numpy(bits.view(np.float32).astype(np.float64))


@pytest.mark.parametrize("per_lane", [1, 3, 8, 100])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_boxes_and_cloud_ids_match_torch(per_lane, dtype):
    """Clouds of many sizes (0, 1, crossing warp chunks), signs and -0.0: exact float32 boxes, ids."""
    sizes = [1, 37, 0, 300, 5, 0, 64, 2]
    g = torch.Generator().manual_seed(per_lane)
    pts = ((torch.rand(sum(sizes), 3, generator=g) - 0.5) * 100).to(dtype)
    pts[3, 1] = -0.0
    lengths = torch.tensor(sizes)
    cloud, keys, bad = _boxes(pts, lengths, per_lane)
    assert not bad
    assert torch.equal(cloud.long(), torch.repeat_interleave(torch.arange(len(sizes)), lengths))
    lo = _key_to_float(keys[:, :3])
    hi = _key_to_float(-keys[:, 3:])
    for c, part in enumerate(pts.split(sizes)):
        if len(part) == 0:
            assert torch.all(keys[c] == 2**31 - 1)  # untouched: the layout treats the cloud as empty
            continue
        want_lo = part.float().double().amin(0)
        want_hi = part.float().double().amax(0)
        assert torch.equal(lo[c], want_lo) and torch.equal(hi[c], want_hi)


def test_boxes_flag_non_finite_and_keep_them_out():
    pts = torch.rand(100, 3)
    pts[7, 2] = float("nan")
    pts[50, 0] = float("-inf")
    cloud, keys, bad = _boxes(pts, torch.tensor([60, 40]), 2)
    assert bad
    ok = torch.ones(100, dtype=torch.bool)
    ok[[7, 50]] = False
    lo = _key_to_float(keys[:, :3])
    assert torch.equal(lo[0], pts[:60][ok[:60]].double().amin(0))
    assert torch.isfinite(lo).all()
    # float64 values beyond the float32 range are finite: clamped into range, not flagged
    big = torch.tensor([[1e300, -1e300, 0.0], [1.0, 2.0, 3.0]], dtype=torch.float64)
    _, keys, bad = _boxes(big, torch.tensor([2]), 1)
    assert not bad and torch.isfinite(_key_to_float(keys[:, :3])).all()


@pytest.mark.parametrize("lengths", [[10, 10], [-5, 100], [60, 0], [0], [-3], [40, 0, 0]])
def test_bad_lengths_cannot_index_out_of_range(lengths):
    """Lengths that do not sum to N (or are negative) give in-range cloud ids, and every point's cell key
    stays inside the layout's key range, also for points clamped onto a cloud of length <= 0; the counted
    build then sorts them in range and the search raises the host checks' error."""
    pts = torch.rand(50, 3)
    cloud, _, _ = _boxes(pts, torch.tensor(lengths), 4)
    assert int(cloud.min()) >= 0 and int(cloud.max()) < len(lengths)
    grid, _, pending = gb.build_grid(pts, torch.tensor(lengths), radius=0.3, checked=True)
    total = int(grid.dims.prod(1).sum())
    assert gb.dense_table_ok(total, 50)  # so the counted grid is used (not rebuilt)
    keys = torch.tensor(
        [int(grid.base[c]) for c in cloud.tolist()])  # lower bound of each point's key: its cloud's base
    assert int(keys.max()) < total
    assert torch.equal(torch.sort(grid.sorted_index.long()).values, torch.arange(50))
    with pytest.raises(ValueError, match="q_lengths"):  # a self search names the queries first
        pending.finish()
    with pytest.raises(ValueError, match="lengths"):
        ops.radius_search(pts, pts, torch.tensor(lengths), torch.tensor(lengths), 0.1, 8, backend="warp")


def _shell(n, seed):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    return d / d.norm(dim=1, keepdim=True)


@pytest.mark.parametrize("k", [4, 16, 32, 64])
def test_knn_cell_rule_is_surface_aware(k):
    """On a sphere surface, occupied kNN cells hold about max(2, k / 2) points (within 4x) in one build; in a
    filled cube fewer (the surface estimate is the smaller one there: the query scans a ring more), but not
    below half a point per cell."""
    for pts, low in ((_shell(20_000, k), max(2, k / 2) / 4), (torch.rand(20_000, 3), 0.5)):
        grid = gb.build_grid(pts, torch.tensor([20_000]), knn_k=k)[0]
        occupied = torch.unique(grid.cell_keys).numel()
        per_cell = 20_000 / occupied
        assert low <= per_cell <= 4 * max(2, k / 2), per_cell
        small = pts[:3000]
        da, ia = ops.knn(small, small, k, backend="torch")
        db, ib = ops.knn(small, small, k, backend="warp")
        assert torch.equal(ia, ib) and torch.equal(da, db)


def test_knn_cell_rule_degenerate_extents():
    """Points on a line, on an axis plane, and all identical: finite cells, exact kNN."""
    t = torch.linspace(0, 1, 500)[:, None]
    line = torch.cat([t, 2 * t, 0 * t], 1)
    plane = torch.cat([torch.rand(500, 2), torch.zeros(500, 1)], 1)
    same = torch.ones(300, 3)
    for pts in (line, plane, same):
        grid = gb.build_grid(pts, torch.tensor([pts.shape[0]]), knn_k=16)[0]
        assert torch.isfinite(grid.cell).all() and (grid.cell > 0).all()
        da, ia = ops.knn(pts, pts, 16, backend="torch")
        db, ib = ops.knn(pts, pts, 16, backend="warp")
        assert torch.equal(ia, ib) and torch.equal(da, db)


@pytest.mark.parametrize("op", ["radius", "count", "knn"])
def test_device_checks_raise_like_host_checks(op):
    """The warp entries validate values with the grid build's read: the torch backend's messages, for bad
    values in queries, supports, query lengths and support lengths, self and distinct searches."""
    p = torch.rand(20, 3)
    q = torch.rand(8, 3)
    nan_q, nan_s = q.clone(), p.clone()
    nan_q[3, 1] = float("nan")
    nan_s[11, 0] = float("inf")

    def call(backend, qq, ss, ql, sl):
        if op == "radius":
            return ops.radius_search(qq, ss, ql, sl, 0.3, 4, backend=backend)
        if op == "count":
            return ops.radius_count(qq, ss, ql, sl, 0.3, backend=backend)
        return ops.knn(qq, ss, 3, ql, sl, backend=backend)

    cases = [
        (nan_q, p, [4, 4], [10, 10], "q_points contains NaN"),
        (q, nan_s, [4, 4], [10, 10], "s_points contains NaN"),
        (nan_s, nan_s, [10, 10], [10, 10], "q_points contains NaN"),  # self search: named once, as queries
        (q, p, [4, 5], [10, 10], "q_lengths must sum to 8"),
        (q, p, [4, 4], [10, 11], "s_lengths must sum to 20"),
        (q, p, [-1, 9], [10, 10], "q_lengths must be non-negative"),
        (p, p, [10, 10], [25, -5], "s_lengths must be non-negative"),
    ]
    for qq, ss, ql, sl, message in cases:
        for backend in ("torch", "warp"):
            with pytest.raises(ValueError, match=message):
                call(backend, qq, ss, torch.tensor(ql), torch.tensor(sl))
    # the same lengths tensor for a self search is read once and checked under both names' rules
    lengths = torch.tensor([12, 9])
    for backend in ("torch", "warp"):
        with pytest.raises(ValueError, match="q_lengths must sum to 20"):
            call(backend, p, p, lengths, lengths)


def test_trusted_build_reads_nothing(monkeypatch):
    """Inside trusted_inputs the warp search never reads the device (no report.tolist())."""
    calls = []
    real = torch.Tensor.tolist

    def spy(self):
        calls.append(self.shape)
        return real(self)

    p = torch.rand(300, 3)
    lengths = torch.tensor([100, 200])
    want = ops.radius_search(p, p, lengths, lengths, 0.2, 8, backend="torch")
    monkeypatch.setattr(torch.Tensor, "tolist", spy)
    with ops.trusted_inputs():
        got = ops.radius_search(p, p, lengths, lengths, 0.2, 8, backend="warp")
        ops.knn(p, p, 8, lengths, lengths, backend="warp")
    assert calls == [] and torch.equal(got, want)
    ops.radius_search(p, p, lengths, lengths, 0.2, 8, backend="warp")
    assert len(calls) == 1  # checked: exactly the one report read


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_boxes_and_fused_build(dtype):
    """The warp-reduced boxes (full warps, __reduce_min_sync) against torch, and both builds on CUDA: sorted
    keys and dense table against torch's sort and searchsorted, results against the torch reference. (No
    CPU Warp kernels here: the GPU machine has no CPU compiler for them.)"""
    sizes = [1, 37, 0, 3000, 5, 0, 6400, 2]
    g = torch.Generator().manual_seed(3)
    pts = ((torch.rand(sum(sizes), 3, generator=g) - 0.5) * 100).to(dtype)
    lengths = torch.tensor(sizes)
    cloud, keys, bad = _boxes(pts.cuda(), lengths.cuda(), 8)
    assert not bad
    assert torch.equal(cloud.long(), torch.repeat_interleave(torch.arange(len(sizes)), lengths))
    lo, hi = _key_to_float(keys[:, :3]), _key_to_float(-keys[:, 3:])
    for c, part in enumerate(pts.split(sizes)):
        if len(part):
            assert torch.equal(lo[c], part.float().double().amin(0)) and torch.equal(hi[c], part.float().double().amax(0))
    for radius in (7.0, 0.7):  # dense table; a key range beyond it (counted grid unusable, rebuilt)
        for checked in (False, True):
            grid, _, pending = gb.build_grid(pts.cuda(), lengths.cuda(), radius=radius, checked=checked)
            total = int(grid.dims.prod(1).sum())
            dense = gb.dense_table_ok(total, pts.shape[0])
            if pending is not None:
                assert (pending.finish() is None) == dense
            if not dense:
                continue
            assert int(grid.num_cells[0]) == pts.shape[0]
            order = grid.sorted_index.long().cpu()
            assert torch.equal(torch.sort(order).values, torch.arange(pts.shape[0]))
            assert torch.equal(grid.sorted_points.cpu(), pts[order])
            lb = grid.cell_lb.cpu().long()
            assert torch.all(lb[1:total + 1] >= lb[:total]) and int(lb[total]) == pts.shape[0]
    q = pts[::7].contiguous()
    ql = torch.bincount(torch.repeat_interleave(torch.arange(len(sizes)), lengths)[::7], minlength=len(sizes))
    for radius in (7.0, 0.7):
        want = ops.radius_search(q, pts, ql, lengths, radius, 16, backend="torch")
        got = ops.radius_search(q.cuda(), pts.cuda(), ql.cuda(), lengths.cuda(), radius, 16, backend="warp")
        assert torch.equal(got.cpu(), want)
        wd, wi = ops.knn(q, pts, 16, ql, lengths, backend="torch")
        gd, gi = ops.knn(q.cuda(), pts.cuda(), 16, ql.cuda(), lengths.cuda(), backend="warp")
        assert torch.equal(gi.cpu(), wi) and torch.equal(gd.cpu(), wd)
    bad_pts = pts.cuda().clone()
    bad_pts[100, 2] = float("nan")
    with pytest.raises(ValueError, match="s_points contains NaN"):
        ops.radius_search(pts.cuda(), bad_pts, lengths.cuda(), lengths.cuda(), 0.7, 16, backend="warp")


# ---- the kept workspace of checked builds ----


def _search_both(q, s, ql, sl, radius, limit, k):
    got = ops.radius_search(q, s, ql, sl, radius, limit, backend="warp")
    assert torch.equal(got, ops.radius_search(q, s, ql, sl, radius, limit, backend="torch"))
    gd, gi = ops.knn(q, s, k, ql, sl, backend="warp")
    wd, wi = ops.knn(q, s, k, ql, sl, backend="torch")
    assert torch.equal(gi, wi) and torch.equal(gd, wd)


def test_workspace_serves_changing_signatures_and_is_reused():
    """Checked searches of alternating sizes, cloud counts, dtypes and query kinds share one workspace: every
    result exact, the buffers grown (not re-made) as sizes rise and a repeated signature reusing its plan (no
    new buffer, the same views)."""
    gb.release_workspaces()
    g = torch.Generator().manual_seed(11)
    cases = []
    for n, b, dtype in [(400, 2, torch.float32), (1500, 3, torch.float32), (300, 1, torch.float64),
                        (1500, 3, torch.float32), (2500, 5, torch.float64)]:
        s = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.6).to(dtype)
        sl = torch.tensor([n // b] * (b - 1) + [n - (b - 1) * (n // b)])
        cases.append((s, sl))
    for s, sl in cases + cases[::-1]:
        _search_both(s, s, sl, sl, 0.08, 16, 8)  # self search
        q = s[::3].contiguous()
        ql = torch.bincount(torch.repeat_interleave(torch.arange(sl.numel()), sl)[::3], minlength=sl.numel())
        _search_both(q, s, ql, sl, 0.08, 32, 5)  # distinct queries with their own lengths
    ws = gb.workspace(torch.device("cpu"))
    buffers = {k: v.data_ptr() for k, v in ws.buffers.items()}
    plans = dict(ws.plans)
    s, sl = cases[1]
    _search_both(s, s, sl, sl, 0.08, 16, 8)
    assert {k: v.data_ptr() for k, v in ws.buffers.items()} == buffers
    assert all(ws.plans[k] is plans[k] for k in plans if k in ws.plans)
    assert gb.release_workspaces() > 0 and gb.workspace(torch.device("cpu")).buffers == {}


def test_workspace_invariants_survive_bad_input_and_interrupted_builds(monkeypatch):
    """Bad values raise (the kernels still ran and restored the slots and counts); a build interrupted on
    the host between its launches leaves the workspace marked, and the next one re-initialises it: results
    stay exact either way."""
    g = torch.Generator().manual_seed(12)
    s = torch.rand(800, 3, generator=g)
    sl = torch.tensor([500, 300])
    _search_both(s, s, sl, sl, 0.1, 16, 8)
    bad = s.clone()
    bad[10, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        ops.radius_search(bad, bad, sl, sl, 0.1, 16, backend="warp")
    with pytest.raises(ValueError, match="lengths"):
        ops.radius_search(s, s, torch.tensor([500, 200]), torch.tensor([500, 200]), 0.1, 16, backend="warp")
    _search_both(s, s, sl, sl, 0.1, 16, 8)
    real_launch = runtime.PreparedLaunch.__call__  # the builds' launches

    def interrupted(points, at: int):
        calls = {"n": 0}

        def failing_launch(self, *args, **kw):
            calls["n"] += 1
            if calls["n"] == at:
                raise KeyboardInterrupt
            return real_launch(self, *args, **kw)

        monkeypatch.setattr(runtime.PreparedLaunch, "__call__", failing_launch)
        with pytest.raises(KeyboardInterrupt):
            ops.radius_search(points, points, sl, sl, 0.1, 16, backend="warp")
        monkeypatch.setattr(runtime.PreparedLaunch, "__call__", real_launch)
        assert not gb.workspace(torch.device("cpu")).clean

    interrupted(bad, 2)  # the boxes flagged the NaN, the layout (which reads and then clears it) never ran
    _search_both(s, s, sl, sl, 0.1, 16, 8)  # a stale flag would raise here
    interrupted(s, 4)  # the cells were counted, the scatter (which counts them back to 0) never ran
    _search_both(s, s, sl, sl, 0.1, 16, 8)  # stale counts would misplace points
    assert gb.workspace(torch.device("cpu")).clean


def test_workspaces_are_per_thread():
    import threading

    s = torch.rand(300, 3)
    sl = torch.tensor([300])
    seen = []

    def work():
        _search_both(s, s, sl, sl, 0.1, 16, 4)
        seen.append(gb.workspace(torch.device("cpu")))

    t = threading.Thread(target=work)
    t.start()
    t.join()
    work()
    assert len(seen) == 2 and seen[0] is not seen[1]


def test_prepared_launch_repacks_what_changed():
    """runtime.PreparedLaunch: varying arguments are re-packed every call; a fixed one passed as another
    object is re-packed too (and becomes the fixed one); a changed launch size is applied."""
    prepared = runtime.PreparedLaunch(cb.cloud_ids_and_boxes, torch.device("cpu"), varying=(0, 1))

    def run(points, lengths, cloud, per_lane=1):
        b = lengths.numel()
        slots = torch.full((cb.NUM_SLOTS * b * 6,), 2**31 - 1, dtype=torch.int32)
        status = torch.full((1,), 2**31 - 1, dtype=torch.int32)
        threads = -(-points.shape[0] // (32 * per_lane)) * 32
        prepared(threads, [runtime.typed(points, runtime.vec3_dtype(points.dtype)), lengths, per_lane, cloud, slots,
                           status])
        return slots.view(cb.NUM_SLOTS, b, 6).amin(0)

    cloud = torch.empty(64, dtype=torch.int32)
    a, b = torch.rand(64, 3), torch.rand(64, 3) + 5.0
    keys_a = run(a, torch.tensor([64]), cloud)
    keys_b = run(b, torch.tensor([30, 34]), cloud)  # varying: new points and lengths
    assert torch.equal(cloud.long(), torch.repeat_interleave(torch.arange(2), torch.tensor([30, 34])))
    assert not torch.equal(keys_a[0], keys_b[0])
    other = torch.empty(64, dtype=torch.int32)
    run(a, torch.tensor([10, 54]), other, per_lane=2)  # a new object at a fixed position, another size
    assert torch.equal(other.long(), torch.repeat_interleave(torch.arange(2), torch.tensor([10, 54])))
    assert torch.equal(cloud.long(), torch.repeat_interleave(torch.arange(2), torch.tensor([30, 34])))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_workspaces_per_stream_and_signature():
    """On CUDA: checked searches of changing signatures on the default and a side stream, each exact against
    the torch reference (on the CPU: the GPU machine has no CPU compiler for Warp), one workspace per stream,
    reused by a repeated call."""
    g = torch.Generator().manual_seed(21)
    cases = []
    for n, b in [(3000, 2), (9000, 3), (3000, 2)]:
        s = torch.rand(n, 3, generator=g)
        sl = torch.tensor([n // b] * (b - 1) + [n - (b - 1) * (n // b)])
        cases.append((s, sl, ops.radius_search(s, s, sl, sl, 0.05, 16, backend="torch"),
                      ops.knn(s, s, 8, sl, sl, backend="torch")))
    side = torch.cuda.Stream()
    for stream in (torch.cuda.current_stream(), side, torch.cuda.current_stream()):
        with torch.cuda.stream(stream):
            for s, sl, want_r, (want_d, want_i) in cases:
                sc, slc = s.cuda(), sl.cuda()
                got = ops.radius_search(sc, sc, slc, slc, 0.05, 16, backend="warp")
                gd, gi = ops.knn(sc, sc, 8, slc, slc, backend="warp")
                assert torch.equal(got.cpu(), want_r) and torch.equal(gi.cpu(), want_i)
                assert torch.equal(gd.cpu(), want_d)
        torch.cuda.synchronize()
    dev = torch.device("cuda")
    main_ws = gb.workspace(dev)
    with torch.cuda.stream(side):
        assert gb.workspace(dev) is not main_ws


def test_prepared_launch_repacks_non_contiguous_fixed_arguments():
    """A fixed argument that is not contiguous is passed as a copy: the copy dies with its call, so each
    call packs a fresh one (a change to the original shows in the next launch)."""
    prepared = runtime.PreparedLaunch(cb.cloud_ids_and_boxes, torch.device("cpu"))
    points = torch.rand(64, 3)
    lengths_storage = torch.tensor([[20, 0], [44, 0]])
    lengths = lengths_storage[:, 0]  # strided view: not contiguous
    assert not lengths.is_contiguous()
    cloud = torch.empty(64, dtype=torch.int32)
    slots = torch.full((cb.NUM_SLOTS * 2 * 6,), 2**31 - 1, dtype=torch.int32)
    status = torch.full((1,), 2**31 - 1, dtype=torch.int32)
    args = [runtime.typed(points, runtime.vec3_dtype(points.dtype)), lengths, 1, cloud, slots, status]
    prepared(64, args)
    assert int((cloud == 0).sum()) == 20
    lengths_storage[0, 0], lengths_storage[1, 0] = 50, 14
    prepared(64, args)  # the same objects: the view's new values must be copied again
    assert int((cloud == 0).sum()) == 50
