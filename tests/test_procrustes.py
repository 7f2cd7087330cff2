"""weighted_procrustes: recovery, numpy float64 oracle, parity torch vs warp, degenerate input, gradients."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from miretr_fast import ops

BACKENDS = ["torch", "warp"]


def _segments(lengths, dtype=torch.float64, noise=0.0, seed=0, outlier_every=0):
    """Random candidates: src (P, 3), ref = R src + t (+ noise), weights (P,), lengths, true R (C,3,3), t (C,3)."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.as_tensor(lengths, dtype=torch.int64)
    c, n = lengths.numel(), int(lengths.sum())
    rot = torch.tensor(Rotation.random(c, random_state=seed).as_matrix(), dtype=torch.float64)
    trans = torch.randn(c, 3, generator=g, dtype=torch.float64) * 2
    src = torch.randn(n, 3, generator=g, dtype=torch.float64) + torch.randn(1, 3, generator=g, dtype=torch.float64)
    cid = torch.repeat_interleave(torch.arange(c), lengths)
    ref = (rot[cid] @ src[:, :, None])[:, :, 0] + trans[cid] + noise * torch.randn(n, 3, generator=g, dtype=torch.float64)
    if outlier_every:
        ref[::outlier_every] += torch.randn(ref[::outlier_every].shape, generator=g, dtype=torch.float64)
    w = torch.rand(n, generator=g, dtype=torch.float64) + 0.1
    return src.to(dtype), ref.to(dtype), w.to(dtype), lengths, rot, trans


def _numpy_procrustes(src, ref, w, lengths):
    """Independent float64 oracle: a Python loop of np.linalg.svd (Kabsch with weights)."""
    src, ref, w = (np.asarray(x.detach().double()) for x in (src, ref, w))
    out_r, out_t, start = [], [], 0
    for n in lengths.tolist():
        x, y, ww = src[start:start + n], ref[start:start + n], w[start:start + n]
        start += n
        if ww.sum() <= 0:
            out_r.append(np.eye(3))
            out_t.append(np.zeros(3))
            continue
        xm = (ww[:, None] * x).sum(0) / ww.sum()
        ym = (ww[:, None] * y).sum(0) / ww.sum()
        m = ((y - ym) * ww[:, None]).T @ (x - xm)
        u, _, vh = np.linalg.svd(m)
        d = np.sign(np.linalg.det(u @ vh))
        r = u @ np.diag([1.0, 1.0, d]) @ vh
        out_r.append(r)
        out_t.append(ym - r @ xm)
    return np.array(out_r).reshape(-1, 3, 3), np.array(out_t).reshape(-1, 3)


def _cost(r, t, src, ref, w, lengths):
    cid = torch.repeat_interleave(torch.arange(lengths.numel()), lengths)
    d = (r[cid].double() @ src.double()[:, :, None])[:, :, 0] + t[cid].double() - ref.double()
    return torch.zeros(lengths.numel(), dtype=torch.float64).index_add(0, cid, w.double() * (d * d).sum(-1))


def _assert_proper(r, tol):
    r = r.double()
    eye = torch.eye(3, dtype=torch.float64).expand_as(r)
    assert torch.isfinite(r).all()
    assert torch.allclose(r.transpose(1, 2) @ r, eye, atol=tol)
    assert torch.allclose(torch.det(r), torch.ones(r.shape[0], dtype=torch.float64), atol=tol)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_recovers_random_rotations_noiseless(backend, dtype, tol):
    lengths = torch.randint(3, 120, (64,), generator=torch.Generator().manual_seed(1))
    src, ref, w, lengths, rot, trans = _segments(lengths, dtype)
    r, t, valid = ops.weighted_procrustes(src, ref, w, lengths, return_valid=True, backend=backend)
    assert r.dtype == dtype and t.dtype == dtype and valid.dtype == torch.bool and valid.all()
    assert (r.double() - rot).abs().max() < tol
    assert (t.double() - trans).abs().max() < 10 * tol
    _assert_proper(r, 10 * tol)


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_numpy_float64_with_noise_and_outliers(backend):
    src, ref, w, lengths, _, _ = _segments(torch.randint(3, 90, (40,)), noise=0.05, seed=3, outlier_every=4)
    r_np, t_np = _numpy_procrustes(src, ref, w, lengths)
    r, t = ops.weighted_procrustes(src, ref, w, lengths, backend=backend)
    np.testing.assert_allclose(r.numpy(), r_np, atol=1e-10)
    np.testing.assert_allclose(t.numpy(), t_np, atol=1e-10)


def test_parity_torch_vs_warp_float32_near_identity():
    # near-identity poses in fp32: where a fixed-sweep Jacobi SVD is least accurate
    src, ref, w, lengths, _, _ = _segments([30, 256, 100, 57] * 8, torch.float32, noise=0.01, seed=5)
    cid = torch.repeat_interleave(torch.arange(lengths.numel()), lengths)
    ref = src + 1e-3 * torch.randn_like(src) + 0.01 * cid[:, None].float()
    out = [ops.weighted_procrustes(src, ref, w, lengths, backend=b) for b in BACKENDS]
    r_np, t_np = _numpy_procrustes(src, ref, w, lengths)
    for r, t in out:
        assert np.abs(r.double().numpy() - r_np).max() < 2e-6
        assert np.abs(t.double().numpy() - t_np).max() < 2e-6


@pytest.mark.parametrize("backend", BACKENDS)
def test_padded_form_equals_segments(backend):
    src, ref, w, lengths, _, _ = _segments([50] * 6, noise=0.02, seed=7)
    w = w.clone()
    w.view(6, 50)[:, 40:] = 0  # padding slots
    r1, t1 = ops.weighted_procrustes(src, ref, w, lengths, backend=backend)
    r2, t2 = ops.weighted_procrustes(src.view(6, 50, 3), ref.view(6, 50, 3), w.view(6, 50), backend=backend)
    torch.testing.assert_close(r1, r2, atol=1e-12, rtol=0)
    torch.testing.assert_close(t1, t2, atol=1e-12, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reflection_gives_proper_rotation(backend, dtype):
    # ref is a mirror image of src: the best proper rotation, never a reflection
    src, _, w, lengths, _, _ = _segments([40, 25, 80], seed=9)
    ref = src * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    r, t = ops.weighted_procrustes(src.to(dtype), ref.to(dtype), w.to(dtype), lengths, backend=backend)
    _assert_proper(r, 1e-5)
    r_np, t_np = _numpy_procrustes(src, ref, w, lengths)
    cost = _cost(r, t, src, ref, w, lengths)
    cost_np = _cost(torch.tensor(r_np), torch.tensor(t_np), src, ref, w, lengths)
    assert torch.allclose(cost, cost_np, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_inputs(backend, dtype):
    g = torch.Generator().manual_seed(11)
    line = torch.randn(1, 3, dtype=torch.float64) * torch.linspace(-1, 1, 10, dtype=torch.float64)[:, None]
    segs = [
        torch.randn(5, 3, generator=g, dtype=torch.float64),  # 0: all weights zero
        torch.randn(1, 3, generator=g, dtype=torch.float64),  # 1: a single point
        torch.randn(2, 3, generator=g, dtype=torch.float64),  # 2: two points
        line,  # 3: collinear
        torch.randn(1, 3, generator=g, dtype=torch.float64).repeat(4, 1),  # 4: one point repeated
        torch.zeros(0, 3, dtype=torch.float64),  # 5: empty segment
        torch.randn(30, 3, generator=g, dtype=torch.float64),  # 6: regular
    ]
    lengths = torch.tensor([len(s) for s in segs])
    src = torch.cat(segs)
    rot = torch.tensor(Rotation.random(1, random_state=2).as_matrix()[0])
    ref = src @ rot.T + torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    w = torch.rand(src.shape[0], generator=g, dtype=torch.float64) + 0.1
    w[:5] = 0
    r, t, valid = ops.weighted_procrustes(src.to(dtype), ref.to(dtype), w.to(dtype), lengths, return_valid=True,
                                          backend=backend)
    assert valid.tolist() == [False, True, True, True, True, False, True]
    eye = torch.eye(3, dtype=dtype)
    assert torch.equal(r[0], eye) and torch.equal(t[0], torch.zeros(3, dtype=dtype))
    assert torch.equal(r[5], eye) and torch.equal(t[5], torch.zeros(3, dtype=dtype))
    _assert_proper(r, 1e-5)
    assert torch.isfinite(t).all()
    # every valid fit is optimal: its residual is (numerically) zero, the data being exact
    cost = _cost(r, t, src, ref, w, lengths)
    assert cost[1:5].max() < (1e-8 if dtype == torch.float32 else 1e-20) * 1e6
    assert cost[6] < (1e-8 if dtype == torch.float32 else 1e-20) * 1e6
    assert (r[6].double() - rot).abs().max() < 1e-5


def test_float32_far_from_origin():
    # two-pass centred covariance: accurate even 1 km from the origin in fp32
    src, ref, w, lengths, rot, trans = _segments([64] * 16, seed=13)
    src, ref = src + 1000.0, ref + 1000.0
    r, _ = ops.weighted_procrustes(src.float(), ref.float(), w.float(), lengths, backend="warp")
    assert (r.double() - rot).abs().max() < 5e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_batch(backend):
    r, t, valid = ops.weighted_procrustes(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0),
                                          torch.zeros(0, dtype=torch.int64), return_valid=True, backend=backend)
    assert r.shape == (0, 3, 3) and t.shape == (0, 3) and valid.shape == (0,)


def _grad_inputs(seed=17, lengths=(7, 5, 9), dtype=torch.float64, noise=0.1):
    src, ref, w, lengths, _, _ = _segments(list(lengths), noise=noise, seed=seed)
    return [x.to(dtype).clone().requires_grad_() for x in (src, ref, w)], lengths


def test_gradcheck_warp_float64():
    (src, ref, w), lengths = _grad_inputs()
    zero = torch.zeros(4, dtype=torch.float64)  # an all-zero candidate rides along (a constant: gradcheck's
    # perturbations would make its weights negative)

    def f(s, r, ww):
        s2 = torch.cat([s, s[:4]])
        r2 = torch.cat([r, r[:4]])
        return ops.weighted_procrustes(s2, r2, torch.cat([ww, zero]), torch.cat([lengths, torch.tensor([4])]),
                                       backend="warp")

    assert torch.autograd.gradcheck(f, (src, ref, w), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-4), (torch.float64, 1e-9)])
def test_warp_grads_match_reference_autograd(dtype, tol):
    (src, ref, w), lengths = _grad_inputs(seed=19, lengths=(30, 80, 45, 256), dtype=dtype)
    g = torch.Generator().manual_seed(1)
    gr = torch.randn(4, 3, 3, generator=g, dtype=torch.float64).to(dtype)
    gt = torch.randn(4, 3, generator=g, dtype=torch.float64).to(dtype)
    grads = []
    for b in BACKENDS:
        r, t = ops.weighted_procrustes(src, ref, w, lengths, backend=b)
        grads.append(torch.autograd.grad((r * gr).sum() + (t * gt).sum(), (src, ref, w)))
    for a, b in zip(*grads):
        assert torch.isfinite(b).all()
        assert (a - b).abs().max() <= tol * max(1.0, float(a.abs().max()))


def test_backward_stable_with_equal_singular_values():
    # an isotropic point set (cube corners) has M with three equal singular values: torch.linalg.svd's
    # backward divides by s_i^2 - s_j^2 and is not finite there; the polar-factor backward is
    corners = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)],
                           dtype=torch.float64)
    rot = torch.tensor(Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix())
    src = corners.clone().requires_grad_()
    ref = (corners @ rot.T).requires_grad_()
    w = torch.ones(8, dtype=torch.float64, requires_grad=True)
    lengths = torch.tensor([8])
    r, t = ops.weighted_procrustes(src, ref, w, lengths, backend="warp")
    grads = torch.autograd.grad(r.sum() + t.sum(), (src, ref, w))
    assert all(torch.isfinite(g).all() for g in grads)
    assert torch.autograd.gradcheck(lambda a, b, c: ops.weighted_procrustes(a, b, c, lengths, backend="warp"),
                                    (src, ref, w), eps=1e-6, atol=1e-6)


def test_zero_weight_candidate_has_zero_grad():
    src, ref, w, lengths, _, _ = _segments([6, 6], noise=0.1, seed=23)
    w = w.clone()
    w[:6] = 0
    src.requires_grad_()
    w.requires_grad_()
    r, t = ops.weighted_procrustes(src, ref, w, lengths, backend="warp")
    gs, gw = torch.autograd.grad(r.sum() + t.sum(), (src, w))
    assert torch.equal(gs[:6], torch.zeros(6, 3, dtype=torch.float64))
    assert torch.equal(gw[:6], torch.zeros(6, dtype=torch.float64))
    assert gs[6:].abs().sum() > 0


@pytest.mark.parametrize(
    "args,err,match",
    [
        ((torch.zeros(4, 3), torch.zeros(4, 3), -torch.ones(4), [4]), ValueError, "non-negative"),
        ((torch.zeros(4, 3), torch.zeros(5, 3), torch.ones(4), [4]), ValueError, "ref must have shape"),
        ((torch.zeros(4, 3), torch.zeros(4, 3), torch.ones(3), [4]), ValueError, "weights must have shape"),
        ((torch.zeros(4, 3), torch.zeros(4, 3), torch.ones(4), [3]), ValueError, "lengths must sum"),
        ((torch.zeros(4, 3), torch.zeros(4, 3), torch.ones(4), [5, -1]), ValueError, "non-negative"),
        ((torch.zeros(4, 3), torch.zeros(4, 3, dtype=torch.float64), torch.ones(4), [4]), TypeError, "ref must have dtype"),
        ((torch.zeros(4, 3, dtype=torch.int64), torch.zeros(4, 3), torch.ones(4), [4]), TypeError, "src must be float"),
        ((torch.full((4, 3), float("nan")), torch.zeros(4, 3), torch.ones(4), [4]), ValueError, "src contains NaN"),
        ((torch.zeros(4, 3), torch.zeros(4, 3), torch.ones(4), None), ValueError, "src must have shape"),
        ((torch.zeros(2, 4, 3), torch.zeros(2, 4, 3), torch.ones(2, 3), None), ValueError, "weights must have shape"),
        (([[0.0] * 3], torch.zeros(1, 3), torch.ones(1), [1]), TypeError, "src must be a torch.Tensor"),
    ],
)
def test_bad_input(args, err, match):
    with pytest.raises(err, match=match):
        ops.weighted_procrustes(*args, backend="warp")


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend"):
        ops.weighted_procrustes(torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(3), [3], backend="numpy")


@pytest.mark.cuda
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.float64, 1e-10)])
def test_cuda_parity_with_reference(dtype, tol):
    lengths = torch.randint(30, 257, (2000,), generator=torch.Generator().manual_seed(29))
    src, ref, w, lengths, _, _ = _segments(lengths, noise=0.02, seed=29, outlier_every=5)
    r_cpu, t_cpu, v_cpu = ops.weighted_procrustes(src, ref, w, lengths, return_valid=True, backend="torch")
    dev = [x.to(dtype).cuda() for x in (src, ref, w)]
    r, t, v = ops.weighted_procrustes(*dev, lengths.cuda(), return_valid=True, backend="warp")
    assert r.is_cuda and r.dtype == dtype
    assert (r.cpu().double() - r_cpu).abs().max() < tol
    assert (t.cpu().double() - t_cpu).abs().max() < 10 * tol
    assert torch.equal(v.cpu(), v_cpu)


@pytest.mark.cuda
def test_cuda_grads_match_cpu():
    (src, ref, w), lengths = _grad_inputs(seed=31, lengths=(30, 256, 64, 100))
    g = torch.Generator().manual_seed(2)
    gr, gt = torch.randn(4, 3, 3, generator=g, dtype=torch.float64), torch.randn(4, 3, generator=g, dtype=torch.float64)
    r, t = ops.weighted_procrustes(src, ref, w, lengths, backend="torch")
    want = torch.autograd.grad((r * gr).sum() + (t * gt).sum(), (src, ref, w))
    dev = [x.detach().cuda().requires_grad_() for x in (src, ref, w)]
    r, t = ops.weighted_procrustes(*dev, lengths.cuda(), backend="warp")
    got = torch.autograd.grad((r * gr.cuda()).sum() + (t * gt.cuda()).sum(), dev)
    for a, b in zip(want, got):
        assert (a - b.cpu()).abs().max() < 1e-9 * max(1.0, float(a.abs().max()))


@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("scale,weight", [(1e-3, 1.0), (5e-3, 1e-3), (2e-2, 5e-2)])
def test_float32_tiny_covariances_give_rotations(backend, scale, weight):
    """mm- to cm-sized, noisy correspondences with small weights: covariance entries ~1e-9..1e-6. wp.svd3 has
    absolute thresholds, so the Warp kernel normalises the covariance first; R must stay a rotation."""
    g = torch.Generator().manual_seed(3)
    src = torch.randn((200, 10, 3), generator=g) * scale
    ref = src + torch.randn((200, 10, 3), generator=g) * scale * 0.5
    w = torch.rand((200, 10), generator=g) * weight
    r, _ = ops.weighted_procrustes(src, ref, w, backend=backend)
    eye = torch.eye(3).expand_as(r)
    assert float((r.transpose(1, 2) @ r - eye).abs().max()) < 5e-6
    assert bool((torch.linalg.det(r) > 0.999).all())


@pytest.mark.parametrize(
    "lengths,match",
    [(torch.tensor([10, 10, 5]), "lengths must sum to 30"), (torch.tensor([40, -10]), "non-negative"),
     (torch.tensor([10, 25, -5]), "non-negative")],
)
def test_bad_lengths_tensor_checked_in_kernel(lengths, match):
    # the warp path checks lengths on the device (no host copy of (C,) lengths); bad lengths must raise,
    # never read out of bounds
    s, w = torch.randn(30, 3), torch.rand(30)
    with pytest.raises(ValueError, match=match):
        ops.weighted_procrustes(s, s, w, lengths, backend="warp")


def test_non_finite_weights_and_ref_raise_on_warp():
    s, w, lengths = torch.randn(30, 3), torch.rand(30), torch.tensor([30])
    with pytest.raises(ValueError, match="weights contains NaN"):
        ops.weighted_procrustes(s, s, w * float("inf"), lengths, backend="warp")
    bad = s.clone()
    bad[7, 2] = float("nan")
    with pytest.raises(ValueError, match="ref contains NaN"):
        ops.weighted_procrustes(s, bad, w, lengths, backend="warp")


def _legacy_vs_new(device, dtype, padded):
    from miretr_fast.bindings import procrustes as bp

    if padded:
        src, ref, w, lengths, _, _ = _segments([64] * 300, noise=0.02, seed=37)
        args = (src.view(300, 64, 3), ref.view(300, 64, 3), w.view(300, 64), None)
    else:
        lengths = torch.randint(3, 257, (1000,), generator=torch.Generator().manual_seed(3))
        lengths[::97] = 0  # empty candidates (invalid); 1-2 points would leave the rotation undetermined
        src, ref, w, lengths, _, _ = _segments(lengths, noise=0.02, seed=37)
        args = (src, ref, w, lengths)
    args = [x.to(device=device, dtype=dtype if x.is_floating_point() else None) if x is not None else None
            for x in args]
    new = ops.weighted_procrustes(*args, return_valid=True, backend="warp")
    old_flag = bp.LEGACY
    bp.LEGACY = True
    try:
        old = ops.weighted_procrustes(*args, return_valid=True, backend="warp")
    finally:
        bp.LEGACY = old_flag
    return new, old


@pytest.mark.parametrize("padded", [False, True])
def test_grouped_kernel_matches_legacy_cpu(padded):
    (r1, t1, v1), (r2, t2, v2) = _legacy_vs_new("cpu", torch.float64, padded)
    assert torch.equal(v1, v2)
    assert (r1 - r2).abs().max() < 1e-10 and (t1 - t2).abs().max() < 1e-9


@pytest.mark.cuda
@pytest.mark.parametrize("padded", [False, True])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.float64, 1e-10)])
def test_cuda_grouped_kernel_matches_legacy(padded, dtype, tol):
    # the grouped kernel (32 candidates per warp, one-pass shifted moments, per-lane SVD) vs the legacy one
    (r1, t1, v1), (r2, t2, v2) = _legacy_vs_new("cuda", dtype, padded)
    assert torch.equal(v1, v2)
    assert (r1 - r2).abs().max() < tol and (t1 - t2).abs().max() < 10 * tol
    _assert_proper(r1.cpu(), 1e-5)


@pytest.mark.cuda
def test_cuda_fused_validation_and_degenerate():
    s = torch.randn(300, 3, device="cuda")
    w = torch.rand(300, device="cuda")
    with pytest.raises(ValueError, match="lengths must sum"):
        ops.weighted_procrustes(s, s, w, torch.tensor([100, 100], device="cuda"), backend="warp")
    with pytest.raises(ValueError, match="non-negative"):
        ops.weighted_procrustes(s, s, w, torch.tensor([400, -100], device="cuda"), backend="warp")
    with pytest.raises(ValueError, match="weights must be non-negative"):
        ops.weighted_procrustes(s, s, -w, torch.tensor([300], device="cuda"), backend="warp")
    bad = s.clone()
    bad[5, 0] = float("inf")
    with pytest.raises(ValueError, match="src contains NaN"):
        ops.weighted_procrustes(bad, s, w, torch.tensor([300], device="cuda"), backend="warp")
    # 33 candidates (one more than a group), some empty or all-zero weight
    lengths = torch.tensor([0, 5, 0] + [9] * 30, device="cuda")
    w2 = w[: int(lengths.sum())].clone()
    w2[:5] = 0
    src = s[: int(lengths.sum())]
    r, t, v = ops.weighted_procrustes(src, src + 1, w2, lengths, return_valid=True, backend="warp")
    assert v.tolist() == [False, False, False] + [True] * 30
    assert torch.equal(r[:3].cpu(), torch.eye(3).expand(3, 3, 3)) and torch.equal(t[:3].cpu(), torch.zeros(3, 3))
    assert torch.isfinite(r).all() and torch.isfinite(t).all()


@pytest.mark.cuda
def test_cuda_grads_padded_form():
    (src, ref, w), _ = _grad_inputs(seed=41, lengths=(40, 40, 40, 40))
    pads = [x.detach().view(4, 40, *x.shape[1:]) for x in (src, ref, w)]
    cpu = [p.clone().requires_grad_() for p in pads]
    r, t = ops.weighted_procrustes(*cpu, backend="torch")
    want = torch.autograd.grad(r.sum() + t.sum(), cpu)
    dev = [p.cuda().requires_grad_() for p in pads]
    r, t = ops.weighted_procrustes(*dev, backend="warp")
    got = torch.autograd.grad(r.sum() + t.sum(), dev)
    for a, b in zip(want, got):
        assert (a - b.cpu()).abs().max() < 1e-9 * max(1.0, float(a.abs().max()))


def test_warp_double_backward_raises():
    """The Warp backward is not itself differentiable: a second derivative raises instead of being zero."""
    (src, ref, w), lengths = _grad_inputs()
    rot, trans = ops.weighted_procrustes(src, ref, w, lengths, backend="warp")
    (gs,) = torch.autograd.grad(rot.square().sum() + trans.square().sum(), src, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gs.sum().backward()
