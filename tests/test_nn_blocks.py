"""miretr_fast.nn: kernel point disposition, KPConv module, KPConv-FPN blocks."""
from __future__ import annotations

import math
import os
import subprocess
import sys

import pytest
import torch

import miretr_fast
from miretr_fast import nn as mnn
from miretr_fast import ops


def radius_neighbors(q, s, radius, limit):
    """Brute-force (M, limit) neighbours with d^2 < r^2, closest first, padded with len(s)."""
    d2 = ((q[:, None, :] - s[None, :, :]) ** 2).sum(-1)
    d2 = torch.where(d2 < radius**2, d2, torch.full_like(d2, float("inf")))
    vals, order = torch.sort(d2, dim=1, stable=True)
    idx = torch.where(torch.isinf(vals), torch.full_like(order, s.shape[0]), order)[:, :limit]
    if idx.shape[1] < limit:
        idx = torch.cat([idx, torch.full((q.shape[0], limit - idx.shape[1]), s.shape[0])], dim=1)
    return idx


def two_stage(n=120, voxel=0.1, dtype=torch.float64):
    """Fine points, coarse points (every 4th), conv neighbours per stage, pool and upsample neighbours."""
    g = torch.Generator().manual_seed(0)
    fine = torch.rand((n, 3), generator=g, dtype=torch.float64).to(dtype)
    coarse = fine[::4].contiguous()
    r0, r1 = 2.5 * voxel, 5.0 * voxel
    return dict(
        points=[fine, coarse],
        neighbors=[radius_neighbors(fine, fine, r0, 20), radius_neighbors(coarse, coarse, r1, 20)],
        subsampling=[radius_neighbors(coarse, fine, r0, 20)],
        upsampling=[radius_neighbors(fine, coarse, 2 * r0, 20)],
        radius=[r0, r1],
        sigma=[2.0 * voxel, 4.0 * voxel],
    )


def test_kernel_disposition_is_deterministic_and_well_spread():
    a = mnn.kernel_disposition(15)
    b = mnn.kernel_disposition(15)
    assert torch.equal(a, b) and a.shape == (15, 3)
    assert torch.all(a[0] == 0)  # fixed centre
    radii = a[1:].norm(dim=1)
    assert bool((radii <= 1.0).all())
    assert abs(float(radii.mean()) - 0.66) < 1e-9
    d = torch.cdist(a, a) + torch.eye(15) * 10
    # 14 points spread on a 0.66 shell: the closest pair is far from collapsing (random draws give ~0.1)
    assert float(d.min()) > 0.45
    assert not torch.equal(mnn.kernel_disposition(15, seed=1), a)


def test_kernel_points_seeded_scaled_rotated():
    kp = mnn.kernel_points(15, 0.25, seed=3)
    assert kp.dtype == torch.float32 and kp.shape == (15, 3)
    assert torch.equal(kp, mnn.kernel_points(15, 0.25, seed=3))
    assert not torch.equal(kp, mnn.kernel_points(15, 0.25, seed=4))
    assert torch.all(kp[0] == 0)
    base = mnn.kernel_disposition(15)
    # rotation about z keeps z and the xy radius of each point, up to the 0.01 noise
    torch.testing.assert_close(kp[:, 2].double() / 0.25, base[:, 2], atol=0.05, rtol=0)
    with pytest.raises(ValueError, match="radius"):
        mnn.kernel_points(15, 0.0)


def test_kpconv_module_buffer_init_and_forward():
    conv = mnn.KPConv(4, 8, radius=0.25, sigma=0.2, seed=1)
    assert "kernel_points" in conv.state_dict() and "weights" in conv.state_dict()
    assert conv.bias is None and conv.weights.shape == (15, 4, 8)
    bound = 1.0 / math.sqrt(4 * 8)  # kaiming-uniform(a=sqrt(5)) on (K, C_in, C_out): fan_in = C_in * C_out
    wmax = float(conv.weights.detach().abs().max())
    assert 0.5 * bound < wmax <= bound
    st = two_stage(dtype=torch.float32)
    pts, nb = st["points"][0], st["neighbors"][0]
    f = torch.rand((pts.shape[0], 4))
    out = conv(f, pts, pts, nb)
    expected = ops.kpconv(pts, pts, nb, f, conv.kernel_points, conv.weights, 0.2, backend="torch")
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)
    biased = mnn.KPConv(4, 8, radius=0.25, sigma=0.2, seed=1, bias=True)
    with torch.no_grad():
        biased.weights.copy_(conv.weights)
        biased.bias.fill_(0.5)
    torch.testing.assert_close(biased(f, pts, pts, nb), out + 0.5)
    reloaded = mnn.KPConv(4, 8, radius=0.25, sigma=0.2, seed=99)
    reloaded.load_state_dict(conv.state_dict())
    assert torch.equal(reloaded.kernel_points, conv.kernel_points)


@pytest.fixture(params=["batch_norm", "channels"])
def group_norm_stats(request, monkeypatch):
    """Both ways the torch reference computes the GroupNorm statistics (miretr_fast.reference.group_norm.STATS;
    the warp backend's default path on the CPU)."""
    from miretr_fast.reference import group_norm

    monkeypatch.setattr(group_norm, "STATS", request.param)
    return request.param


def test_group_norm_normalises_each_group_over_points(group_norm_stats):
    gn = mnn.GroupNorm(4, 8)
    x = torch.randn(50, 8) * 3 + 2
    y = gn(x)
    groups = y.view(50, 4, 2).permute(1, 0, 2).reshape(4, -1)
    torch.testing.assert_close(groups.mean(1), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(groups.var(1, unbiased=False), torch.ones(4), atol=1e-3, rtol=0)
    with pytest.raises(ValueError, match="divisible"):
        mnn.GroupNorm(32, 48)


@pytest.mark.parametrize("n", [70, 1])
def test_group_norm_equals_torch_group_norm_on_the_transposed_layout(group_norm_stats, n):
    """Both formulations against nn.GroupNorm on (1, C, N), float64: values, contiguity, gradients of the
    input and of both affine parameters; also for a single point (each group's values are its channels)."""
    g = torch.Generator().manual_seed(3)
    gn = mnn.GroupNorm(8, 32).double()
    with torch.no_grad():
        gn.norm.weight.copy_(torch.rand(32, generator=g, dtype=torch.float64) + 0.5)
        gn.norm.bias.copy_(torch.randn(32, generator=g, dtype=torch.float64))
    x = (torch.randn(n, 32, generator=g, dtype=torch.float64) * 2 + 1).requires_grad_(True)
    x_ref = x.detach().clone().requires_grad_(True)
    y = gn(x)
    want = gn.norm(x_ref.t().unsqueeze(0)).squeeze(0).t()
    assert y.is_contiguous()
    torch.testing.assert_close(y, want, rtol=1e-12, atol=1e-12)
    grad = torch.randn(n, 32, generator=g, dtype=torch.float64)
    y.backward(grad)
    grads = (x.grad.clone(), gn.norm.weight.grad.clone(), gn.norm.bias.grad.clone())
    gn.zero_grad()
    want.backward(grad)
    for got, ref in zip(grads, (x_ref.grad, gn.norm.weight.grad, gn.norm.bias.grad)):
        torch.testing.assert_close(got, ref, rtol=1e-11, atol=1e-11)


def test_unary_block_has_no_bias_and_leaky_relu():
    block = mnn.UnaryBlock(6, 32)
    assert block.mlp.bias is None
    y = block(torch.randn(40, 6))
    assert y.shape == (40, 32)
    assert bool((y < 0).any())  # LeakyReLU(0.1) lets negatives through, scaled
    plain = mnn.UnaryBlock(6, 32, group_norm=None, has_relu=False)
    x = torch.randn(5, 6)
    torch.testing.assert_close(plain(x), x @ plain.mlp.weight.t())


def test_blocks_forward_shapes_and_backend_parity():
    st = two_stage()
    fine, coarse = st["points"]
    simple = mnn.SimpleBlock(1, 64, st["radius"][0], st["sigma"][0], seed=0).double()
    res = mnn.ResnetBottleneckBlock(64, 128, st["radius"][0], st["sigma"][0], seed=1).double()
    strided = mnn.ResnetBottleneckBlock(128, 128, st["radius"][0], st["sigma"][0], strided=True, seed=2).double()
    res2 = mnn.ResnetBottleneckBlock(128, 256, st["radius"][1], st["sigma"][1], seed=3).double()
    assert isinstance(strided.shortcut, torch.nn.Identity) and not isinstance(res.shortcut, torch.nn.Identity)
    ones = torch.ones((fine.shape[0], 1), dtype=torch.float64)

    def forward(backend):
        with miretr_fast.use_backend(backend):
            x0 = simple(ones, fine, fine, st["neighbors"][0])
            x0 = res(x0, fine, fine, st["neighbors"][0])
            x1 = strided(x0, coarse, fine, st["subsampling"][0])
            x1 = res2(x1, coarse, coarse, st["neighbors"][1])
            up = mnn.nearest_upsample(x1, st["upsampling"][0])
            loss = (x1**2).sum() + (up[:, :128] * x0).sum()
            params = [p for m in (simple, res, strided, res2) for p in m.parameters()]
            return (x0, x1, up), torch.autograd.grad(loss, params)

    (x0, x1, up), grads_t = forward("torch")
    assert x0.shape == (fine.shape[0], 128) and x1.shape == (coarse.shape[0], 256) and up.shape == (fine.shape[0], 256)
    outs_w, grads_w = forward("warp")
    for a, b in zip(outs_w, (x0, x1, up)):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    for a, b in zip(grads_w, grads_t):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)


def test_strided_block_shortcut_is_max_pool():
    st = two_stage()
    fine, coarse = st["points"]
    block = mnn.ResnetBottleneckBlock(64, 128, st["radius"][0], st["sigma"][0], strided=True).double()
    x = torch.randn((fine.shape[0], 64), dtype=torch.float64)
    idx = st["subsampling"][0]
    out = block(x, coarse, fine, idx)
    conv = block.conv(block.unary1(x), coarse, fine, idx)
    gn = block.norm_conv.norm  # the norm's LeakyReLU is fused: apply both by hand with torch's GroupNorm
    main = block.unary2(torch.nn.functional.leaky_relu(
        torch.nn.functional.group_norm(conv.T[None], gn.num_groups, gn.weight, gn.bias, gn.eps)[0].T, 0.1))
    expected = torch.nn.functional.leaky_relu(main + block.shortcut(ops.max_pool(x, idx)), 0.1)
    torch.testing.assert_close(out, expected)
    assert isinstance(mnn.ResnetBottleneckBlock(32, 128, 0.1, 0.1).unary1, torch.nn.Identity)  # in == out / 4
    with pytest.raises(ValueError, match="divisible by 4"):
        mnn.ResnetBottleneckBlock(32, 130, 0.1, 0.1)


def test_group_norm_stats_env_rejects_unknown_values():
    """A mistyped MIRETR_FAST_GROUP_NORM fails at import with a clear message instead of silently falling back."""
    env = dict(os.environ, MIRETR_FAST_GROUP_NORM="chanels")
    res = subprocess.run([sys.executable, "-c", "import miretr_fast.reference.group_norm"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    assert "MIRETR_FAST_GROUP_NORM='chanels'" in res.stderr
