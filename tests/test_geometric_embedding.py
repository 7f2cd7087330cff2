"""GeometricStructureEmbedding / GeodesicEmbedding: a dense loop oracle, shapes, rigid invariance."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from miretr_fast.nn.geometric_embedding import (
    GeodesicEmbedding,
    GeometricStructureEmbedding,
    fill_unreachable,
    sinusoidal_embedding,
)


def knn(points, k):
    _, idx = cKDTree(points.numpy()).query(points.numpy(), k)
    return torch.from_numpy(idx).long()


def np_sinusoid(x, dim):
    out = np.zeros(dim)
    for m in range(dim // 2):
        out[2 * m] = math.sin(x / 10000 ** (2 * m / dim))
        out[2 * m + 1] = math.cos(x / 10000 ** (2 * m / dim))
    return out


def linear(layer, x):
    return layer.weight.detach().double().numpy() @ x + layer.bias.detach().double().numpy()


def test_sinusoid_interleaved():
    x = torch.tensor([0.0, 0.3, 7.0], dtype=torch.float64)
    got = sinusoidal_embedding(x, 8).numpy()
    np.testing.assert_allclose(got, np.stack([np_sinusoid(v, 8) for v in x.tolist()]), rtol=1e-12, atol=1e-12)


def test_matches_dense_all_pairs_computation():
    torch.manual_seed(0)
    n, kk, dim, angle_k = 12, 5, 8, 3
    pts = torch.rand(n, 3, dtype=torch.float64)
    nbr = knn(pts, kk)  # self first
    emb = GeometricStructureEmbedding(dim, sigma_d=0.2, sigma_a=15.0, angle_k=angle_k).double()
    got = emb(pts, nbr).detach().numpy()
    p = pts.numpy()
    # dense N x N embedding from the formulas, then gathered at the kNN pairs
    dense = np.zeros((n, n, dim))
    for i in range(n):
        for j in range(n):
            rde = linear(emb.rde_proj, np_sinusoid(np.linalg.norm(p[j] - p[i]) / 0.2, dim))
            refs = [r for r in nbr[j].tolist() if r != j][:angle_k]
            best = None
            for r in refs:
                a, b = p[r] - p[j], p[j] - p[i]
                angle = math.atan2(np.linalg.norm(np.cross(a, b)), a @ b)
                e = linear(emb.rae_proj, np_sinusoid(angle * 180 / (15.0 * math.pi), dim))
                best = e if best is None else np.maximum(best, e)
            dense[i, j] = rde + best
    want = dense[np.arange(n)[:, None], nbr.numpy()]
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_shapes_padding_and_rigid_invariance():
    torch.manual_seed(1)
    n, kk = 40, 8
    pts = torch.rand(n, 3, dtype=torch.float64)
    nbr = knn(pts, kk)
    nbr[5, 6:] = n  # padded slots
    emb = GeometricStructureEmbedding(16, 0.1, 15.0).double()
    out = emb(pts, nbr)
    assert out.shape == (n, kk, 16)
    assert torch.all(out[5, 6:] == 0) and torch.any(out[5, :6] != 0)
    rot = torch.from_numpy(Rotation.random(random_state=3).as_matrix())
    moved = pts @ rot.T + torch.tensor([5.0, -2.0, 9.0], dtype=torch.float64)
    torch.testing.assert_close(emb(moved, nbr), out, rtol=1e-9, atol=1e-9)
    out.sum().backward()  # differentiable in the projections
    assert emb.rde_proj.weight.grad is not None and emb.rae_proj.weight.grad.abs().sum() > 0


def test_bad_input():
    emb = GeometricStructureEmbedding(8, 0.1, 15.0)
    pts = torch.rand(10, 3)
    with pytest.raises(ValueError, match="neighbor_idx"):
        emb(pts, torch.zeros(9, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="neighbor_idx values"):
        emb(pts, torch.full((10, 3), 11))
    with pytest.raises(ValueError, match="points"):
        emb(pts[:, :2], torch.zeros(10, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="hidden_dim"):
        GeometricStructureEmbedding(7, 0.1, 15.0)


def test_geodesic_embedding():
    geo = torch.tensor([[0.0, 0.01, float("inf")], [float("inf")] * 3, [0.02, 0.005, 0.0]], dtype=torch.float64)
    filled = fill_unreachable(geo)
    torch.testing.assert_close(filled, torch.tensor([[0.0, 0.01, 0.01], [0.02] * 3, [0.02, 0.005, 0.0]],
                                                    dtype=torch.float64))
    mod = GeodesicEmbedding(8, sigma_d=0.02).double()
    out = mod(geo)
    assert out.shape == (3, 3, 8) and torch.isfinite(out).all()
    want = linear(mod.proj, np_sinusoid(0.005 / 0.01, 8))
    np.testing.assert_allclose(out[2, 1].detach().numpy(), want, rtol=1e-12)
