"""Instance-aware geometric transformer: the stacked two-cloud layout against per-cloud evaluation, and the
mask head's split first layer against the concatenation formula (float64, eval mode: no dropout)."""
from __future__ import annotations

import dataclasses

import pytest
import torch

import miretr_fast
from miretr_fast.model import get_config
from miretr_fast.model.transformer import InstanceAwareGeometricTransformer, LocalRPEAttention, MaskHead


def _cloud_knn(points: torch.Tensor, k: int, offset: int, pad: int) -> torch.Tensor:
    """(n, k) kNN of one cloud, self included, in indices shifted by ``offset``; slots beyond the cloud's size
    padded with ``pad``."""
    n = points.shape[0]
    order = torch.cdist(points, points).argsort(dim=1)[:, :k] + offset
    if n < k:
        order = torch.cat([order, order.new_full((n, k - n), pad)], dim=1)
    return order


@pytest.fixture(scope="module")
def clouds():
    g = torch.Generator().manual_seed(0)
    n, m, k, d = 23, 6, 8, 16  # the model cloud has fewer points than k: padded rows
    ref, src = torch.rand(n, 3, generator=g, dtype=torch.float64), torch.rand(m, 3, generator=g, dtype=torch.float64)
    stacked = torch.cat([_cloud_knn(ref, k, 0, n + m), _cloud_knn(src, k, n, n + m)])
    return {"n": n, "m": m, "k": k, "d": d, "knn": stacked, "g": g}


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_stacked_local_attention_equals_each_cloud_alone(clouds, backend):
    n, m, k, d, knn, g = (clouds[key] for key in ("n", "m", "k", "d", "knn", "g"))
    torch.manual_seed(0)
    layer = LocalRPEAttention(d, 2, 0.1).double().eval()
    x = torch.randn(n + m, d, generator=g, dtype=torch.float64)
    emb = torch.randn(n + m, k, d, generator=g, dtype=torch.float64)
    ref_mask = torch.rand(n, k, generator=g) > 0.3
    stacked_mask = torch.cat([ref_mask, torch.ones(m, k, dtype=torch.bool)])
    with miretr_fast.use_backend(backend):
        together = layer(x, knn, emb, stacked_mask)
        ref_knn = torch.where(knn[:n] < n, knn[:n], n)
        src_knn = torch.where(knn[n:] < n + m, knn[n:] - n, m)
        alone = torch.cat([layer(x[:n], ref_knn, emb[:n], ref_mask), layer(x[n:], src_knn, emb[n:], None)])
    torch.testing.assert_close(together, alone, rtol=1e-12, atol=1e-12)


def test_mask_head_split_weight_equals_concatenation():
    g = torch.Generator().manual_seed(1)
    n, k, d = 11, 5, 8
    torch.manual_seed(1)
    head = MaskHead(d).double()
    y = torch.randn(n, d, generator=g, dtype=torch.float64)
    knn = torch.randint(0, n + 1, (n, k), generator=g)  # n = padding: gathers the zero row
    geo = torch.randn(n, k, d, generator=g, dtype=torch.float64)
    got = head(y, knn, head.geodesic_term(geo))
    yp = head.out_proj(y)
    yp_pad = torch.cat([yp, torch.zeros(1, d, dtype=torch.float64)])
    want = head.mlp(torch.cat([yp_pad[knn] - yp[:, None, :], geo], dim=-1)).squeeze(-1)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    got.sum().backward()  # both halves of the first layer's weight are trained
    grad = head.mlp[0].weight.grad
    assert grad[:, :d].abs().sum() > 0 and grad[:, d:].abs().sum() > 0


def test_transformer_scene_rows_do_not_see_the_model_through_self_attention(clouds):
    """Changing the model cloud's features changes the scene's outputs only through cross-attention: with
    the cross-attention output projections zeroed, the scene rows and masks are unchanged."""
    n, m, k, knn, g = (clouds[key] for key in ("n", "m", "k", "knn", "g"))
    cfg = dataclasses.replace(get_config("tiny").transformer, num_neighbors=k, input_dim=12)
    torch.manual_seed(2)
    net = InstanceAwareGeometricTransformer(cfg).double().eval()
    with torch.no_grad():
        for block in net.cross_attn:
            block.linear.weight.zero_()
            block.linear.bias.zero_()
    d = cfg.hidden_dim
    feats = torch.randn(n + m, 12, generator=g, dtype=torch.float64)
    emb = torch.randn(n + m, k, d, generator=g, dtype=torch.float64)
    mask_emb, geo = (torch.randn(n, k, d, generator=g, dtype=torch.float64) for _ in range(2))
    first = net(feats, n, knn, emb, mask_emb, geo)
    feats2 = feats.clone()
    feats2[n:] += 5.0
    second = net(feats2, n, knn, emb, mask_emb, geo)
    torch.testing.assert_close(first["ref_feats"], second["ref_feats"], rtol=1e-12, atol=1e-12)
    assert not torch.allclose(first["src_feats"], second["src_feats"])
    for a, b in zip(first["masks"], second["masks"]):
        assert torch.equal(a, b)
    assert first["ref_feats"].shape == (n, cfg.output_dim) and first["src_feats"].shape == (m, cfg.output_dim)


def test_transformer_rejects_inconsistent_stacking(clouds):
    n, m, k, knn = (clouds[key] for key in ("n", "m", "k", "knn"))
    cfg = dataclasses.replace(get_config("tiny").transformer, num_neighbors=k, input_dim=12)
    net = InstanceAwareGeometricTransformer(cfg).double().eval()
    d = cfg.hidden_dim
    feats = torch.zeros(n + m, 12, dtype=torch.float64)
    emb = torch.zeros(n + m, k, d, dtype=torch.float64)
    side = torch.zeros(n, k, d, dtype=torch.float64)
    with pytest.raises(ValueError, match="stack"):
        net(feats[:-1], n, knn, emb, side, side)
    with pytest.raises(ValueError, match="stack"):
        net(feats, n + m + 1, knn, emb, side, side)
