"""precompute_pyramid and calibrate_neighbor_limits: stage construction, neighbour semantics, parity."""
import math

import numpy as np
import pytest
import torch

from miretr_fast import ops

V = 0.02


def _pair():
    g = torch.Generator().manual_seed(3)
    scene = torch.rand(1500, 3, generator=g) * 0.6
    model = torch.rand(500, 3, generator=g) * 0.2 + 3.0
    return torch.cat([scene, model]), torch.tensor([1500, 500])


def test_pyramid_structure_and_parity():
    points, lengths = _pair()
    limits = [20, 18, 16, 16]
    pyr = {b: ops.precompute_pyramid(points, lengths, 4, V, 2.5 * V, limits, backend=b) for b in ("torch", "warp")}
    t, w = pyr["torch"], pyr["warp"]
    assert isinstance(t, ops.Pyramid)
    assert len(t.points) == 4 and len(t.subsampling) == 3 and len(t.upsampling) == 3
    assert t.points[0] is points  # stage 0 is the input, not subsampled again
    for s in range(1, 4):
        p, n = ops.grid_subsample(t.points[s - 1], t.lengths[s - 1], 2 * V * 2 ** (s - 1), backend="torch")
        assert torch.equal(p, t.points[s]) and torch.equal(n, t.lengths[s])
    for s in range(4):
        r, lim = 2.5 * V * 2**s, limits[s]
        assert torch.equal(t.neighbors[s], ops.radius_search(t.points[s], t.points[s], t.lengths[s], t.lengths[s], r, lim, backend="torch"))
        if s < 3:
            assert t.subsampling[s].shape == (t.points[s + 1].shape[0], lim)
            assert torch.equal(t.upsampling[s], ops.radius_search(t.points[s], t.points[s + 1], t.lengths[s], t.lengths[s + 1], 2 * r, lim, backend="torch"))
            assert int(t.subsampling[s].max()) <= t.points[s].shape[0]
    for field in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
        for a, b in zip(getattr(t, field), getattr(w, field)):
            assert torch.equal(a, b) if a.dtype == torch.int64 else torch.allclose(a, b, atol=1e-6)
    moved = t.to("cpu")
    assert all(torch.equal(a, b) for a, b in zip(moved.neighbors, t.neighbors))


def test_calibrate_matches_numpy_histogram():
    points, lengths = _pair()
    got = {b: ops.calibrate_neighbor_limits([(points, lengths)] * 3, 3, V, 2.5 * V, backend=b) for b in ("torch", "warp")}
    assert got["torch"] == got["warp"]
    hist_n = math.ceil(4 / 3 * math.pi * 3.5**3)
    pts, lens = [points], [lengths]
    for s in range(2):
        p, n = ops.grid_subsample(pts[-1], lens[-1], 2 * V * 2**s, backend="torch")
        pts.append(p)
        lens.append(n)
    want = []
    for s in range(3):
        c = ops.radius_count(pts[s], pts[s], lens[s], lens[s], 2.5 * V * 2**s, backend="torch").numpy()
        hist = np.bincount(np.minimum(c, hist_n), minlength=hist_n + 1)[:hist_n]
        # the three samples are identical: summing copies of a histogram leaves the percentile unchanged
        cum = np.cumsum(hist)
        want.append(max(1, int((cum < 0.8 * cum[-1]).sum())))
    assert got["torch"] == want
    assert all(isinstance(v, int) and v >= 1 for v in want)


def test_bad_input():
    points, lengths = _pair()
    with pytest.raises(ValueError, match="neighbor_limits"):
        ops.precompute_pyramid(points, lengths, 4, V, 2.5 * V, [10, 10])
    with pytest.raises(ValueError, match="neighbor_limits\\[1\\]"):
        ops.precompute_pyramid(points, lengths, 2, V, 2.5 * V, [10, 0])
    with pytest.raises(ValueError, match="voxel_size"):
        ops.precompute_pyramid(points, lengths, 2, -1.0, 2.5 * V, [10, 10])
    with pytest.raises(ValueError, match="keep_ratio"):
        ops.calibrate_neighbor_limits([(points, lengths)], 2, V, 2.5 * V, keep_ratio=1.5)
    with pytest.raises(ValueError, match="at least one"):
        ops.calibrate_neighbor_limits([], 2, V, 2.5 * V)


@pytest.mark.cuda
def test_cuda_pyramid_parity():
    points, lengths = _pair()
    t = ops.precompute_pyramid(points, lengths, 4, V, 2.5 * V, [38, 36, 36, 38], backend="torch")
    w = ops.precompute_pyramid(points.cuda(), lengths.cuda(), 4, V, 2.5 * V, [38, 36, 36, 38], backend="warp")
    for field in ("lengths", "neighbors", "subsampling", "upsampling"):
        for a, b in zip(getattr(t, field), getattr(w, field)):
            assert torch.equal(a, b.cpu())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_warp_pyramid_matches_composed(dtype):
    """bindings.pyramid's fused path (one read per stage, one grid for all stages, one query launch) equals
    the composed grid_subsample + pyramid_neighbors path bit for bit, empty clouds and odd sizes included."""
    from miretr_fast.bindings import pyramid as bp
    from miretr_fast.bindings import runtime

    runtime.ensure_init()
    g = torch.Generator().manual_seed(1)
    for lens, stages, limits in (([300, 0, 200], 3, [20, 10, 40]), ([400, 1, 250, 3], 5, [16, 17, 33, 8, 64]),
                                 ([700], 1, [5])):
        n = sum(lens)
        pts = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.5 + 7.0).to(dtype)
        radii = [0.025 * 2**s for s in range(stages)]
        fused = bp._fused(pts, torch.tensor(lens), stages, 0.01, radii, limits)
        composed = bp._composed(pts, torch.tensor(lens), stages, 0.01, radii, limits)
        for a, b in zip(fused, composed):
            assert len(a) == len(b)
            assert all(x.dtype == y.dtype and torch.equal(x, y) for x, y in zip(a, b))
