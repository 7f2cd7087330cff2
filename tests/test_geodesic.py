"""geodesic_distances: scipy shortest paths, a hop-bounded oracle, torch vs warp parity, bad input."""
import numpy as np
import pytest
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from scipy.spatial import cKDTree

from miretr_fast import ops


def knn_stacked(points, lengths, k):
    """Per-cloud kNN (self first), padded with N where a cloud has fewer than k points."""
    n = points.shape[0]
    out = np.full((n, k), n, dtype=np.int64)
    start = 0
    for ln in lengths:
        p = points[start:start + ln].double().numpy()
        kk = min(k, ln)
        if kk:
            _, idx = cKDTree(p).query(p, kk)
            out[start:start + ln, :kk] = np.asarray(idx).reshape(ln, kk) + start
        start += ln
    return torch.from_numpy(out)


def local_graph(points, nbr, i, max_edge):
    """Dense float64 weight matrix of point i's local graph (node 0 = i), built from the documented rule."""
    n, kk = nbr.shape
    ids = [int(x) for x in [i] + list(nbr[i])]
    rows = {g: set(nbr[g].tolist()) for g in ids if g < n}
    w = np.zeros((kk + 1, kk + 1))
    for a, ga in enumerate(ids):
        for b, gb in enumerate(ids):
            if ga >= n or gb >= n or ga == gb:
                continue
            if gb in rows[ga] or ga in rows[gb]:
                length = np.linalg.norm(points[ga] - points[gb])
                if length <= max_edge:
                    w[a, b] = length
    return ids, w


def oracle(points, nbr, max_edge, max_steps=None):
    """scipy shortest paths in each local graph; with max_steps, a layered (hop-counted) DP instead."""
    points, nbr = points.double().numpy(), nbr.numpy()
    n, kk = nbr.shape
    out = np.full((n, kk), np.inf)
    for i in range(n):
        ids, w = local_graph(points, nbr, i, max_edge)
        if max_steps is None:
            dist = shortest_path(csr_matrix(w), directed=False, indices=[j for j, g in enumerate(ids) if g == i])
            dist = dist.min(axis=0)
        else:
            dist = np.array([0.0 if g == i else np.inf for g in ids])
            wi = np.where(w > 0, w, np.inf)
            for _ in range(max_steps):
                dist = np.minimum(dist, (dist[:, None] + wi).min(axis=0))
        out[i] = dist[1:]
        out[i, nbr[i] >= n] = np.inf
    return out


def scene(lengths, k, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(sum(lengths), 3, generator=g, dtype=torch.float64)
    return pts.to(dtype), knn_stacked(pts, lengths, k)


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_matches_scipy_local_shortest_paths(backend):
    lengths = [120, 90]
    pts, nbr = scene(lengths, 8)
    got = ops.geodesic_distances(pts, lengths, nbr, 0.16, 64, backend=backend).numpy()
    want = oracle(pts, nbr, 0.16)
    assert np.isinf(want).any() and np.isfinite(want).any()  # the case exercises both outcomes
    assert np.array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=1e-12, atol=1e-12)
    # paths are real paths: never shorter than the straight line, and the listed self is at 0
    euclid = np.linalg.norm(pts.numpy()[:, None] - np.concatenate([pts.numpy(), np.zeros((1, 3))])[nbr.numpy()], axis=-1)
    assert np.all(got[np.isfinite(got)] >= euclid[np.isfinite(got)] - 1e-12)
    np.testing.assert_array_equal(got[:, 0], 0.0)


@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("max_steps", [1, 2, 3])
def test_hop_bound(backend, max_steps):
    pts, nbr = scene([150], 10, seed=1)
    got = ops.geodesic_distances(pts, [150], nbr, 0.2, max_steps, backend=backend).numpy()
    want = oracle(pts, nbr, 0.2, max_steps)
    assert np.array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=1e-12)
    if max_steps == 1:  # one hop: the direct edge or nothing
        unlimited = oracle(pts, nbr, 0.2)
        assert (np.isinf(want) & np.isfinite(unlimited)).any()


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_equals_global_scipy_on_a_curve(backend):
    """On a sampled arc every shortest path between kNN neighbours stays inside the neighbour set, so the
    local geodesic equals scipy's shortest path over the whole symmetric graph."""
    t = torch.linspace(0, 3.0, 60, dtype=torch.float64)
    pts = torch.stack([torch.cos(t), torch.sin(t), 0.1 * t], 1)
    nbr = knn_stacked(pts, [60], 7)
    max_edge = 0.12
    p = pts.numpy()
    rows = np.repeat(np.arange(60), 7)
    cols = nbr.numpy().ravel()
    lens = np.linalg.norm(p[rows] - p[cols], axis=1)
    keep = (lens <= max_edge) & (rows != cols)
    graph = csr_matrix((lens[keep], (rows[keep], cols[keep])), shape=(60, 60))
    full = shortest_path(graph, directed=False)
    want = np.take_along_axis(full, nbr.numpy(), 1)
    got = ops.geodesic_distances(pts, [60], nbr, max_edge, 32, backend=backend).numpy()
    assert np.isfinite(want).all()
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert (got > np.linalg.norm(p[:, None] - p[nbr.numpy()], axis=-1) + 1e-9).any()  # really curved paths


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_parity_torch_warp(dtype):
    lengths = [200, 0, 57, 3]  # an empty cloud and one smaller than k (padded rows)
    pts, nbr = scene(lengths, 12, dtype=dtype, seed=2)
    a = ops.geodesic_distances(pts, lengths, nbr, 0.18, 5, backend="torch")
    b = ops.geodesic_distances(pts, lengths, nbr, 0.18, 5, backend="warp")
    assert a.dtype == b.dtype == dtype
    assert torch.equal(torch.isinf(a), torch.isinf(b))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(b[torch.isfinite(a)], a[torch.isfinite(a)], rtol=tol, atol=tol)
    assert torch.isinf(a[-3:, 3:]).all()  # padding slots of the 3-point cloud


def test_more_than_64_local_nodes():
    """k + 1 > 64: the Warp adjacency bitmask spans two words (bit 63 included)."""
    pts, nbr = scene([70], 66, seed=4)
    want = oracle(pts, nbr, 0.3)
    assert np.isfinite(want[:, 63:]).any()
    for backend in ("torch", "warp"):
        got = ops.geodesic_distances(pts, [70], nbr, 0.3, 64, backend=backend).numpy()
        assert np.array_equal(np.isinf(got), np.isinf(want))
        np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=1e-12)


def test_duplicate_and_empty():
    pts, nbr = scene([30], 5)
    nbr[:, 4] = nbr[:, 1]  # a duplicated neighbour gets the same distance
    for backend in ("torch", "warp"):
        d = ops.geodesic_distances(pts, [30], nbr, 0.5, 8, backend=backend)
        torch.testing.assert_close(d[:, 4], d[:, 1])
        assert ops.geodesic_distances(torch.zeros(0, 3), [0], torch.zeros(0, 4, dtype=torch.int64), 0.1, 3,
                                      backend=backend).shape == (0, 4)


def test_bad_input():
    pts, nbr = scene([20, 20], 4)
    f = ops.geodesic_distances
    bad = nbr.clone()
    bad[3, 2] = 25  # point of the other cloud
    with pytest.raises(ValueError, match="another cloud"):
        f(pts, [20, 20], bad, 0.1, 4)
    with pytest.raises(ValueError, match="lengths must sum"):
        f(pts, [20, 19], nbr, 0.1, 4)
    with pytest.raises(ValueError, match="neighbor_idx values"):
        f(pts, [20, 20], torch.where(nbr == 0, 41, nbr), 0.1, 4)
    with pytest.raises(ValueError, match="neighbor_idx must have shape"):
        f(pts, [20, 20], nbr[:-1], 0.1, 4)
    with pytest.raises(ValueError, match="max_edge"):
        f(pts, [20, 20], nbr, 0.0, 4)
    with pytest.raises(ValueError, match="max_steps"):
        f(pts, [20, 20], nbr, 0.1, 0)
    with pytest.raises(TypeError, match="max_steps"):
        f(pts, [20, 20], nbr, 0.1, 2.5)
    nan = pts.clone()
    nan[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        f(nan, [20, 20], nbr, 0.1, 4)


@pytest.mark.cuda
def test_cuda_parity():
    lengths = [6000, 4000]
    pts, nbr = scene(lengths, 32, dtype=torch.float32, seed=5)
    a = ops.geodesic_distances(pts, lengths, nbr, 0.03, 32, backend="torch")
    b = ops.geodesic_distances(pts.cuda(), lengths, nbr.cuda(), 0.03, 32, backend="warp").cpu()
    assert torch.isfinite(a).any() and torch.isinf(a).any()
    assert torch.equal(torch.isinf(a), torch.isinf(b))
    torch.testing.assert_close(b[torch.isfinite(a)], a[torch.isfinite(a)], rtol=1e-5, atol=1e-6)
