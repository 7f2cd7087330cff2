"""Pose kernels: transform_points, count_inliers, pairwise_add / add_metric (ADD, ADD-S), refine_poses."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from miretr_fast import ops

BACKENDS = ["torch", "warp"]


def _poses(c, seed=0, dtype=torch.float64):
    rot = torch.tensor(Rotation.random(c, random_state=seed).as_matrix(), dtype=dtype)
    trans = torch.randn(c, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).to(dtype)
    return rot, trans


def _np_posed(rot, trans, pts):
    return np.einsum("cij,pj->cpi", rot.double().numpy(), pts.double().numpy()) + trans.double().numpy()[:, None]


def _residuals64(rot, trans, src, ref):
    """(C, P) float64 |R_c x_p + t_c - y_p| by torch on the tensors' device (an independent reference: on the
    GPU machine the CUDA tests' 1001 x 70001 residuals take milliseconds, where numpy's einsum took seconds
    per case and the test limit cut the run short)."""
    posed = torch.einsum("cij,pj->cpi", rot.double(), src.double()) + trans.double()[:, None]
    return (posed - ref.double()[None]).norm(dim=-1)


# ---------------------------------------------------------------- transform_points

@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_transform_points_shared_and_per_pose(backend, dtype, tol):
    rot, trans = _poses(5, 1, dtype)
    pts = torch.randn(37, 3, dtype=dtype)
    out = ops.transform_points(rot, trans, pts, backend=backend)
    assert out.shape == (5, 37, 3) and out.dtype == dtype
    np.testing.assert_allclose(out.double().numpy(), _np_posed(rot, trans, pts), atol=tol)
    per = torch.randn(5, 37, 3, dtype=dtype)
    out = ops.transform_points(rot, trans, per, backend=backend)
    want = np.einsum("cij,cpj->cpi", rot.double().numpy(), per.double().numpy()) + trans.double().numpy()[:, None]
    np.testing.assert_allclose(out.double().numpy(), want, atol=tol)


@pytest.mark.parametrize("shared", [True, False])
def test_transform_points_gradcheck_warp(shared):
    rot, trans = _poses(3, 2)
    pts = torch.randn(6, 3, dtype=torch.float64) if shared else torch.randn(3, 6, 3, dtype=torch.float64)
    args = [x.clone().requires_grad_() for x in (rot, trans, pts)]
    assert torch.autograd.gradcheck(lambda r, t, p: ops.transform_points(r, t, p, backend="warp"), args)


def test_transform_points_bad_input():
    rot, trans = _poses(2, 3)
    with pytest.raises(ValueError, match="t must have shape"):
        ops.transform_points(rot, trans[:1], torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="points must have shape"):
        ops.transform_points(rot, trans, torch.zeros(3, 4, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="points must have dtype"):
        ops.transform_points(rot, trans, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="R must have shape"):
        ops.transform_points(rot[:, :2], trans, torch.zeros(4, 3, dtype=torch.float64))


# ---------------------------------------------------------------- count_inliers

def _inlier_case(c=40, p=5000, dtype=torch.float32, seed=4):
    rot, trans = _poses(c, seed, torch.float64)
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(p, 3, generator=g, dtype=torch.float64)
    # every correspondence is an inlier of one of the poses, up to noise
    owner = torch.randint(0, c, (p,), generator=g)
    ref = (rot[owner] @ src[:, :, None])[:, :, 0] + trans[owner]
    ref += 0.05 * torch.randn(p, 3, generator=g, dtype=torch.float64)
    return rot.to(dtype), trans.to(dtype), src.to(dtype), ref.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_count_inliers_parity_and_numpy(dtype):
    tau = 0.1
    rot, trans, src, ref = _inlier_case(dtype=dtype)
    res = np.linalg.norm(_np_posed(rot, trans, src) - ref.double().numpy()[None], axis=-1)
    want = res < tau
    safe = np.abs(res - tau) > 1e-4  # away from the threshold both precisions must agree exactly
    outs = {}
    for b in BACKENDS:
        counts, mask = ops.count_inliers(rot, trans, src, ref, tau, return_mask=True, backend=b)
        assert counts.dtype == torch.int64 and mask.dtype == torch.bool and mask.shape == (40, 5000)
        assert torch.equal(counts, mask.sum(1))
        assert np.array_equal(mask.numpy()[safe], want[safe])
        assert torch.equal(ops.count_inliers(rot, trans, src, ref, tau, backend=b), counts)
        outs[b] = (counts, mask)
    assert torch.equal(outs["torch"][1], outs["warp"][1])
    assert outs["warp"][0].sum() > 1000  # the case really has inliers


def test_count_inliers_multiple_chunks_and_empty():
    # more correspondences than one block's chunk, and zero correspondences
    rot, trans, src, ref = _inlier_case(c=3, p=9000, seed=6)
    a = ops.count_inliers(rot, trans, src, ref, 0.2, backend="torch")
    b = ops.count_inliers(rot, trans, src, ref, 0.2, backend="warp")
    assert torch.equal(a, b) and a.sum() > 0
    empty = torch.zeros(0, 3)
    counts, mask = ops.count_inliers(rot, trans, empty, empty, 0.2, return_mask=True, backend="warp")
    assert counts.tolist() == [0, 0, 0] and mask.shape == (3, 0)


def test_count_inliers_bad_input():
    rot, trans, src, ref = _inlier_case(c=2, p=10)
    with pytest.raises(ValueError, match="tau must be"):
        ops.count_inliers(rot, trans, src, ref, 0.0)
    with pytest.raises(ValueError, match="ref must have shape"):
        ops.count_inliers(rot, trans, src, ref[:5], 0.1)
    with pytest.raises(TypeError, match="return_mask must be a bool"):
        ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=1)
    with pytest.raises(TypeError, match="src must have dtype"):
        ops.count_inliers(rot, trans, src.double(), ref.double(), 0.1)


# ---------------------------------------------------------------- ADD / ADD-S

def _np_add(ra, ta, rb, tb, pts, symmetric):
    pa, pb = _np_posed(ra, ta, pts), _np_posed(rb, tb, pts)
    if not symmetric:
        return np.linalg.norm(pa - pb, axis=-1).mean(-1)
    return np.array([cKDTree(b).query(a)[0].mean() for a, b in zip(pa, pb)])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("symmetric", [False, True])
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_pairwise_add_matches_numpy(backend, symmetric, dtype, tol):
    c = 9
    rot, trans = _poses(c, 7, dtype)
    pts = torch.randn(150, 3, generator=torch.Generator().manual_seed(11), dtype=torch.float64).to(dtype)
    out = ops.pairwise_add(rot, trans, pts, symmetric=symmetric, backend=backend)
    assert out.shape == (c, c) and out.dtype == dtype
    a_idx, b_idx = np.meshgrid(np.arange(c), np.arange(c), indexing="ij")
    want = _np_add(rot[a_idx.ravel()], trans[a_idx.ravel()], rot[b_idx.ravel()], trans[b_idx.ravel()], pts,
                   symmetric).reshape(c, c)
    np.testing.assert_allclose(out.double().numpy(), want, atol=tol, rtol=tol)
    assert out.diagonal().abs().max() <= tol
    if not symmetric:
        torch.testing.assert_close(out, out.T, atol=tol, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("symmetric", [False, True])
def test_add_metric_matches_numpy(backend, symmetric):
    r_gt, t_gt = _poses(12, 8)
    noise = torch.tensor(Rotation.from_rotvec(0.1 * np.random.default_rng(0).normal(size=(12, 3))).as_matrix())
    r_est, t_est = noise @ r_gt, t_gt + 0.05
    pts = torch.randn(200, 3, dtype=torch.float64)
    out = ops.add_metric(r_est, t_est, r_gt, t_gt, pts, symmetric=symmetric, backend=backend)
    want = _np_add(r_gt, t_gt, r_est, t_est, pts, symmetric)
    np.testing.assert_allclose(out.numpy(), want, atol=1e-12)
    assert (out > 0).all()


def test_add_s_is_zero_for_a_symmetry_of_the_model():
    # a cube's corners are mapped onto themselves by a 90 degree turn: ADD-S 0, ADD > 0
    corners = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)],
                           dtype=torch.float64)
    turn = torch.tensor(Rotation.from_rotvec([0.0, 0.0, np.pi / 2]).as_matrix())[None]
    eye, zero = torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64)
    for b in BACKENDS:
        assert float(ops.add_metric(turn, zero, eye, zero, corners, symmetric=True, backend=b)[0]) < 1e-7
        assert float(ops.add_metric(turn, zero, eye, zero, corners, backend=b)[0]) > 1.0


def test_add_bad_input():
    rot, trans = _poses(3, 9)
    pts = torch.randn(10, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="R must hold rotation"):
        ops.pairwise_add(rot * 2, trans, pts)
    with pytest.raises(ValueError, match="model_points must hold at least one"):
        ops.pairwise_add(rot, trans, pts[:0])
    with pytest.raises(TypeError, match="symmetric must be a bool"):
        ops.pairwise_add(rot, trans, pts, symmetric="yes")
    with pytest.raises(ValueError, match="R_gt must have shape"):
        ops.add_metric(rot, trans, rot[:2], trans[:2], pts)
    with pytest.raises(ValueError, match="R_est must hold rotation"):
        ops.add_metric(-rot, trans, rot, trans, pts)


# ---------------------------------------------------------------- refine_poses

def _refine_case(dtype=torch.float64, seed=10):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(30, 120, (24,), generator=g)
    lengths[3], lengths[4] = 0, 2  # an empty candidate and one too small to refit
    c, n = lengths.numel(), int(lengths.sum())
    rot, trans = _poses(c, seed)
    src = torch.randn(n, 3, generator=g, dtype=torch.float64)
    cid = torch.repeat_interleave(torch.arange(c), lengths)
    ref = (rot[cid] @ src[:, :, None])[:, :, 0] + trans[cid] + 0.01 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    ref[::3] += 3 * torch.randn(ref[::3].shape, generator=g, dtype=torch.float64)  # a third are outliers
    w = torch.rand(n, generator=g, dtype=torch.float64) + 0.05
    kick = torch.tensor(Rotation.from_rotvec(0.02 * torch.randn(c, 3, generator=g).numpy()).as_matrix())
    r0, t0 = kick @ rot, trans + 0.02 * torch.randn(c, 3, generator=g, dtype=torch.float64)
    return [x.to(dtype) for x in (r0, t0, src, ref, w)] + [lengths, rot, trans, cid]


def _np_refine(r, t, src, ref, w, lengths, tau, iters, min_inliers=3):
    """Independent float64 loop: per candidate, refit on inliers with np.linalg.svd."""
    r, t, src, ref, w = (x.double().numpy().copy() for x in (r, t, src, ref, w))
    counts, start = [], 0
    for c, n in enumerate(lengths.tolist()):
        x, y, ww = src[start:start + n], ref[start:start + n], w[start:start + n]
        start += n
        for _ in range(iters):
            inl = np.linalg.norm(x @ r[c].T + t[c] - y, axis=1) < tau
            wi = ww * inl
            if (wi > 0).sum() < min_inliers:
                continue
            xm, ym = (wi[:, None] * x).sum(0) / wi.sum(), (wi[:, None] * y).sum(0) / wi.sum()
            u, _, vh = np.linalg.svd(((y - ym) * wi[:, None]).T @ (x - xm))
            r[c] = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vh))]) @ vh
            t[c] = ym - r[c] @ xm
        counts.append(int((np.linalg.norm(x @ r[c].T + t[c] - y, axis=1) < tau).sum()))
    return r, t, np.array(counts)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_refine_poses_parity_and_numpy(dtype, tol):
    r0, t0, src, ref, w, lengths, rot, trans, _ = _refine_case(dtype)
    r_np, t_np, c_np = _np_refine(r0, t0, src, ref, w, lengths, 0.1, 5)
    for b in BACKENDS:
        r, t, counts = ops.refine_poses(r0, t0, src, ref, w, lengths, 0.1, num_iters=5, backend=b)
        assert counts.dtype == torch.int64 and r.dtype == dtype
        np.testing.assert_allclose(r.double().numpy(), r_np, atol=tol)
        np.testing.assert_allclose(t.double().numpy(), t_np, atol=10 * tol)
        assert counts.tolist() == c_np.tolist()
    # the refits find the true poses (except the two candidates that cannot be refit) and the inliers
    ok = torch.ones(lengths.numel(), dtype=torch.bool)
    ok[3:5] = False
    assert (r[ok].double() - rot[ok]).abs().max() < 1e-2
    assert torch.equal(r[3:5], r0[3:5]) and torch.equal(t[3:5], t0[3:5])
    assert (counts[ok] >= (lengths[ok] * 2) // 3 - 1).all()


def test_refine_zero_iterations_counts_initial_inliers():
    r0, t0, src, ref, w, lengths, _, _, cid = _refine_case()
    r, t, counts = ops.refine_poses(r0, t0, src, ref, w, lengths, 0.1, num_iters=0, backend="warp")
    assert torch.equal(r, r0) and torch.equal(t, t0)
    want = torch.zeros(lengths.numel(), dtype=torch.int64).index_add(
        0, cid, (((r0[cid] @ src[:, :, None])[:, :, 0] + t0[cid] - ref).norm(dim=1) < 0.1).long())
    assert torch.equal(counts, want)


def test_refine_padded_form_and_bad_input():
    r0, t0, src, ref, w, _, _, _, _ = _refine_case()
    n = 6 * 40
    pad = [x[:n].reshape(6, 40, *x.shape[1:]) for x in (src, ref, w)]
    a = ops.refine_poses(r0[:6], t0[:6], *pad, None, 0.1, backend="warp")
    b = ops.refine_poses(r0[:6], t0[:6], src[:n], ref[:n], w[:n], torch.full((6,), 40), 0.1, backend="torch")
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="one pose per candidate"):
        ops.refine_poses(r0[:5], t0[:5], *pad, None, 0.1)
    with pytest.raises(ValueError, match="num_iters must be >= 0"):
        ops.refine_poses(r0[:6], t0[:6], *pad, None, 0.1, num_iters=-1)
    with pytest.raises(ValueError, match="tau must be"):
        ops.refine_poses(r0[:6], t0[:6], *pad, None, -1.0)
    with pytest.raises(ValueError, match="weights must be non-negative"):
        ops.refine_poses(r0[:6], t0[:6], pad[0], pad[1], -pad[2], None, 0.1)


def _assert_pairwise_add_matches(rot, trans, pts, want):
    """The warp pairwise ADD under the current kernel switches against ``want`` (float64 inputs): equal to
    1e-12, exactly symmetric, zero diagonal, and its float32 run within float32 tolerance. Returns it."""
    got = ops.pairwise_add(rot, trans, pts, backend="warp")
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert torch.equal(got, got.T) and torch.equal(got.diagonal(), torch.zeros(rot.shape[0], dtype=got.dtype))
    got32 = ops.pairwise_add(rot.float(), trans.float(), pts.float(), backend="warp")
    torch.testing.assert_close(got32, want.float(), rtol=1e-5, atol=1e-6)
    return got


@pytest.mark.parametrize("num_poses", [1, 2, 3, 9, 70])
@pytest.mark.parametrize("num_points", [1, 37, 203])
def test_fused_add_matches_thread_per_pair(num_poses, num_points, monkeypatch):
    """The one-launch ADD (kernels.pairwise_add, a thread per 4 upper-triangle pairs on the CPU, where it is
    the default) against the thread-per-pair kernel: every (a, b), with a pair count that is not a multiple of 4 (1, 3, 36, 2415 pairs)
    and fewer pair groups than poses (2 and 3 poses: the zero diagonal still written), exactly symmetric."""
    from miretr_fast.bindings import poses as binding

    rot, trans = _poses(num_poses, 13)
    pts = torch.randn(num_points, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    monkeypatch.setattr(binding, "ADD_FUSED", False)
    want = ops.pairwise_add(rot, trans, pts, backend="warp")
    monkeypatch.setattr(binding, "ADD_FUSED", True)
    got = _assert_pairwise_add_matches(rot, trans, pts, want)
    if num_poses > 1:  # against the float64 definition, independent of both kernels
        posed = torch.einsum("cij,pj->cpi", rot, pts) + trans[:, None]
        ref = (posed[:, None] - posed[None]).norm(dim=-1).mean(-1)
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("full", [True, False])
@pytest.mark.parametrize("num_poses,num_points,target", [(1, 10, None), (2, 5, None), (9, 150, None), (33, 70, None),
                                                         (64, 1000, 1), (100, 2048, None), (70, 203, 3)])
def test_tiled_add_matches_float64(num_poses, num_points, target, full, monkeypatch):
    """The tiled ADD from posed points (kernels.add_tiled, float32): C not a multiple of the 32-pose tile (a
    partial last tile row), one or several point chunks (target 1: one chunk; else up to one per 32 points),
    the (C, C) or the upper-triangle partial sums, exactly symmetric with a zero diagonal, against the float64
    definition."""
    from miretr_fast.bindings import poses as binding

    rot, trans = _poses(num_poses, 14)
    pts = torch.randn(num_points, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    monkeypatch.setattr(binding, "ADD_TILED", True)
    monkeypatch.setattr(binding, "ADD_QUAD", False)  # the float32 default, which the tiled kernel yields to
    monkeypatch.setattr(binding, "ADD_TILED_FULL", full)
    if target is not None:
        monkeypatch.setattr(binding, "ADD_TILED_TARGET_BLOCKS", target)
    got = ops.pairwise_add(rot.float(), trans.float(), pts.float(), backend="warp")
    assert got.dtype == torch.float32 and got.shape == (num_poses, num_poses)
    assert torch.equal(got, got.T) and torch.equal(got.diagonal(), torch.zeros(num_poses))
    posed = torch.einsum("cij,pj->cpi", rot, pts) + trans[:, None]
    want = (posed[:, None] - posed[None]).norm(dim=-1).mean(-1)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("axis", [False, True])
@pytest.mark.parametrize("num_poses,num_points", [(1, 10), (2, 5), (3, 1), (9, 150), (70, 203), (100, 2048)])
def test_quad_add_matches_float64(num_poses, num_points, axis, monkeypatch):
    """The expanded-form ADD kernels (float32: kernels.pairwise_add.pose_add_quad4, the quadratic form, and
    kernels.add_axis.pose_add_axis4, the axis form) against the float64 definition: pair counts that are not a
    multiple of 4, fewer pair groups than poses (the zero diagonal still written), exactly symmetric; also
    near-identical poses (tiny ADD: the expanded form's rounding is relative to the pair's own scale; the axis
    kernel's quadratic fallback) and poses far from the origin; float64 input keeps the direct kernel. On the
    CPU a thread forms all four pairs' forms itself."""
    from miretr_fast.bindings import poses as binding

    monkeypatch.setattr(binding, "ADD_QUAD", True)
    monkeypatch.setattr(binding, "ADD_AXIS", axis)
    rot, trans = _poses(num_poses, 15)
    pts = torch.randn(num_points, 3, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    near = torch.tensor(Rotation.from_rotvec(1e-3 * np.random.default_rng(3).normal(size=(num_poses, 3)))
                        .as_matrix()) @ rot[:1]
    for r, t in ((rot, trans), (near, trans[:1] + 1e-3 * trans), (rot, trans + 50.0)):
        got = ops.pairwise_add(r.float(), t.float(), pts.float(), backend="warp")
        assert got.dtype == torch.float32 and got.shape == (num_poses, num_poses)
        assert torch.equal(got, got.T) and torch.equal(got.diagonal(), torch.zeros(num_poses))
        posed = torch.einsum("cij,pj->cpi", r.float().double(), pts.float().double()) + t.float().double()[:, None]
        want = (posed[:, None] - posed[None]).norm(dim=-1).mean(-1)
        torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-8)
    quad64 = ops.pairwise_add(rot, trans, pts, backend="warp")  # float64: the direct kernel
    monkeypatch.setattr(binding, "ADD_QUAD", False)
    assert torch.equal(quad64, ops.pairwise_add(rot, trans, pts, backend="warp"))


def test_add_axis_form_and_its_check():
    """kernels.add_axis.axis_form against the float64 squared distance |dr x + dt|^2 (float32 rotations), and
    its check: passed by random pairs and identical rotations, failed by rotations 1e-3 rad apart (where
    float32's non-orthonormality is a large part of M) and by matrices that are no rotations."""
    import warp as wp

    from miretr_fast.bindings import runtime
    from miretr_fast.kernels import add_axis

    runtime.ensure_init()

    @wp.kernel(module="unique")
    def forms(rot_a: wp.array(dtype=wp.mat33f), rot_b: wp.array(dtype=wp.mat33f), dt: wp.array(dtype=wp.vec3f),
              x: wp.array(dtype=wp.vec3f), ok: wp.array(dtype=wp.int32), sq: wp.array(dtype=wp.float32)):
        i = wp.tid()
        n, k, v2, c, good = add_axis.axis_form(rot_a[i] - rot_b[i], dt[i])
        ok[i] = wp.where(good, 1, 0)
        u = wp.dot(n, x[i])
        sq[i] = k * wp.dot(x[i], x[i]) - u * u + wp.dot(v2, x[i]) + c

    m = 64
    rot_a, _ = _poses(m, 1)
    far, _ = _poses(m, 2)
    near = torch.tensor(Rotation.from_rotvec(1e-3 * np.random.default_rng(4).normal(size=(m, 3))).as_matrix()) @ rot_a
    skew = rot_a * torch.tensor([1.0, 1.0, 1.001], dtype=torch.float64)  # no rotation
    dt = torch.randn(m, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    x = torch.randn(m, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    results = {}
    for name, rot_b in (("far", far), ("same", rot_a), ("near", near), ("skew", skew)):
        a32, b32 = rot_a.float(), rot_b.float()
        ok = torch.empty(m, dtype=torch.int32)
        sq = torch.empty(m, dtype=torch.float32)
        wp.launch(forms, m, [wp.from_torch(a32, dtype=wp.mat33f), wp.from_torch(b32, dtype=wp.mat33f),
                             wp.from_torch(dt.float(), dtype=wp.vec3f), wp.from_torch(x.float(), dtype=wp.vec3f),
                             wp.from_torch(ok), wp.from_torch(sq)], device="cpu")
        want = ((a32.double() - b32.double()) @ x.float().double()[:, :, None]).squeeze(-1) + dt.float().double()
        results[name] = passed = ok.bool()
        torch.testing.assert_close(sq.double()[passed], (want * want).sum(-1)[passed], rtol=2e-5, atol=1e-6)
    assert results["far"].all() and results["same"].all()
    assert results["near"].float().mean() < 0.5 and not results["skew"].any()


def test_tiled_add_layout(monkeypatch):
    from miretr_fast.bindings import poses as binding

    monkeypatch.setattr(binding, "ADD_TILED_TARGET_BLOCKS", 528)
    assert binding.add_tiled_layout(256, 2048) == (8, 137, 15)  # 36 tiles x 15 chunks (the last short)
    assert binding.add_tiled_layout(1000, 2048) == (32, 2048, 1)  # 528 tiles: one chunk
    assert binding.add_tiled_layout(3, 40) == (1, 20, 2)  # at least 32 points per chunk (2 chunks of 20)


# ---------------------------------------------------------------- CUDA

@pytest.mark.cuda
@pytest.mark.parametrize("fused_add,tiled_add,quad_add", [(False, False, False), (True, False, False),
                                                           (False, True, False), (False, False, True),
                                                           (False, False, "axis")])
def test_cuda_pose_kernels_match_reference(fused_add, tiled_add, quad_add, monkeypatch):
    from miretr_fast.bindings import poses as binding

    # kernels.add_axis only for "axis" (its quadratic-form fallback: the near-identical poses below)
    monkeypatch.setattr(binding, "ADD_AXIS", quad_add == "axis")
    quad_add = bool(quad_add)
    monkeypatch.setattr(binding, "ADD_FUSED", fused_add)
    monkeypatch.setattr(binding, "ADD_TILED", tiled_add)
    monkeypatch.setattr(binding, "ADD_QUAD", quad_add)
    rot, trans, src, ref = _inlier_case(c=300, p=20000, seed=12)
    a = ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="torch")
    b = ops.count_inliers(rot.cuda(), trans.cuda(), src.cuda(), ref.cuda(), 0.1, return_mask=True, backend="warp")
    safe = (_residuals64(rot, trans, src, ref) - 0.1).abs() > 1e-4
    assert torch.equal(a[1][safe], b[1].cpu()[safe])
    assert (a[0] - b[0].cpu()).abs().max() <= int((~safe).sum())
    out = ops.transform_points(rot.cuda(), trans.cuda(), src[:500].cuda(), backend="warp")
    torch.testing.assert_close(out.cpu(), ops.transform_points(rot, trans, src[:500], backend="torch"))
    # the torch references of ADD / ADD-S run on the GPU too (on the CPU the 257-pose ADD-S alone took ~100 s)
    rot, trans, pts = rot.cuda(), trans.cuda(), src[:300].cuda()
    for sym in (False, True):
        for c in (3, 64, 257):  # 257: a pair count not a multiple of 4, a partial last block
            want = ops.pairwise_add(rot[:c], trans[:c], pts, symmetric=sym, backend="torch")
            got = ops.pairwise_add(rot[:c], trans[:c], pts, symmetric=sym, backend="warp")
            torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
            if not sym:
                assert torch.equal(got, got.T) and not got.diagonal().any()
        want = ops.add_metric(rot, trans, rot.flip(0), trans.flip(0), pts, symmetric=sym, backend="torch")
        got = ops.add_metric(rot, trans, rot.flip(0), trans.flip(0), pts, symmetric=sym, backend="warp")
        torch.testing.assert_close(got, want, atol=2e-5, rtol=1e-5)
    # every other pose 1e-3 rad from the first: warps of near-identical pairs (small ADD, and for the axis form
    # its quadratic-form fallback) beside warps of distant ones, against the float64 definition
    near = torch.tensor(Rotation.from_rotvec(1e-3 * np.random.default_rng(8).normal(size=(40, 3))).as_matrix(),
                        dtype=torch.float32, device="cuda") @ rot[:1]
    mixed = torch.stack((near, rot[:40]), 1).reshape(80, 3, 3)
    shift = torch.cat((trans[:1] + 1e-3 * trans[:40], trans[:40]), 1).reshape(80, 3)
    got = ops.pairwise_add(mixed, shift, pts, backend="warp")
    posed = torch.einsum("cij,pj->cpi", mixed.double(), pts.double()) + shift.double()[:, None]
    want = (posed[:, None] - posed[None]).norm(dim=-1).mean(-1)
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-8)


@pytest.mark.cuda
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_cuda_refine_matches_numpy(dtype, tol):
    r0, t0, src, ref, w, lengths, _, _, _ = _refine_case(dtype, seed=14)
    r_np, t_np, c_np = _np_refine(r0, t0, src, ref, w, lengths, 0.1, 5)
    r, t, counts = ops.refine_poses(*(x.cuda() for x in (r0, t0, src, ref, w, lengths)), 0.1, backend="warp")
    np.testing.assert_allclose(r.cpu().double().numpy(), r_np, atol=tol)
    np.testing.assert_allclose(t.cpu().double().numpy(), t_np, atol=10 * tol)
    assert counts.cpu().tolist() == c_np.tolist()


@pytest.mark.parametrize("p", [1, 3, 4093, 4096])
def test_count_inliers_mask_packed_and_byte_paths(p):
    # P % 4 == 0: 32-bit packed mask stores; otherwise byte stores (and a partial last quad)
    rot, trans, src, ref = _inlier_case(c=7, p=p, seed=21)
    a = ops.count_inliers(rot, trans, src, ref, 0.3, return_mask=True, backend="torch")
    b = ops.count_inliers(rot, trans, src, ref, 0.3, return_mask=True, backend="warp")
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert torch.equal(ops.count_inliers(rot, trans, src, ref, 0.3, backend="warp"), a[0])


def _with_blocked(fn):
    """Runs ``fn`` with the 4-poses-per-thread counting kernel instead of the wide, streamed or MMA one."""
    from miretr_fast.bindings import poses as bpo

    old = bpo.WIDE, bpo.STREAMED, bpo.MMA
    bpo.WIDE, bpo.STREAMED, bpo.MMA = False, False, False
    try:
        return fn()
    finally:
        bpo.WIDE, bpo.STREAMED, bpo.MMA = old


@pytest.mark.parametrize("c,p", [(1, 5), (7, 4), (8, 1023), (9, 1020), (17, 1024), (20, 2051)])
def test_count_inliers_wide_matches_blocked(c, p):
    # poses: a partial last octet (1, 7, 9, 17, 20) or a full one (8); points: a partial last quad (5, 1023, 2051)
    # or none; on the CPU a thread walks at most 255 quads, so 1023+ points take several chunks (atomics)
    rot, trans, src, ref = _inlier_case(c=c, p=p, seed=30 + c)
    wide = ops.count_inliers(rot, trans, src, ref, 0.2, return_mask=True, backend="warp")
    blocked = _with_blocked(lambda: ops.count_inliers(rot, trans, src, ref, 0.2, return_mask=True, backend="warp"))
    reference = ops.count_inliers(rot, trans, src, ref, 0.2, return_mask=True, backend="torch")
    for got in (wide, blocked):
        assert torch.equal(got[0], reference[0]) and torch.equal(got[1], reference[1])
    assert torch.equal(wide[0], wide[1].sum(1))
    assert wide[0].sum() > 0


@pytest.mark.parametrize("quads", [255, 256])
def test_count_inliers_wide_byte_counters_at_their_limit(quads):
    # every point an inlier: each byte counter of a thread reaches 255 (one chunk) or the chunk splits in two
    rot, trans, src, ref = _inlier_case(c=9, p=4 * quads, seed=5)
    counts, mask = ops.count_inliers(rot, trans, src, ref, 1e6, return_mask=True, backend="warp")
    assert counts.tolist() == [4 * quads] * 9 and bool(mask.all())


def test_pose_ops_non_finite_raise_on_warp():
    rot, trans, src, ref = _inlier_case(c=3, p=40)
    bad = src.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="src contains NaN"):
        ops.count_inliers(rot, trans, bad, ref, 0.1, backend="warp")
    with pytest.raises(ValueError, match="t contains NaN"):
        ops.count_inliers(rot, trans * float("nan"), src, ref, 0.1, backend="warp")
    with pytest.raises(ValueError, match="model_points contains NaN"):
        ops.pairwise_add(rot, trans, bad, backend="warp")
    with pytest.raises(ValueError, match="points contains NaN"):
        ops.transform_points(rot, trans, bad, backend="warp")
    with pytest.raises(ValueError, match="R contains NaN"):
        ops.refine_poses(rot[:1] * float("nan"), trans[:1], src, ref, torch.ones(40), torch.tensor([40]), 0.1,
                         backend="warp")


def _with_legacy(fn):
    from miretr_fast.bindings import poses as bpo

    old = bpo.LEGACY
    bpo.LEGACY = True
    try:
        return fn()
    finally:
        bpo.LEGACY = old


@pytest.mark.cuda
@pytest.mark.parametrize("p", [4096, 32640, 70001])
def test_cuda_count_inliers_wide_matches_blocked_and_legacy(p, monkeypatch):
    # 4096: packed mask words, one chunk (plain count stores); 32640: 255 quads per thread, the byte counters'
    # limit; 70001: byte stores, several chunks (atomics); 1001 poses: partial last groups of 4 and 8
    rot, trans, src, ref = (x.cuda() for x in _inlier_case(c=1001, p=p, seed=25))
    from miretr_fast.bindings import poses as bpo

    with monkeypatch.context() as m:
        m.setattr(bpo, "WIDE_MIN_POSES_CUDA", 0)  # the wide kernel at any pose count
        new = ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp")
        everything = ops.count_inliers(rot[:9], trans[:9], src, ref, 1e6, backend="warp")
    blocked = _with_blocked(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp"))
    old = _with_legacy(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp"))
    for other in (blocked, old):
        assert torch.equal(new[0], other[0]) and torch.equal(new[1], other[1])
    assert everything.tolist() == [p] * 9
    assert torch.equal(new[0], new[1].sum(1))
    assert torch.equal(ops.count_inliers(rot, trans, src, ref, 0.1, backend="warp"), new[0])
    bad = src.clone()
    bad[-1, 0] = float("inf")
    with pytest.raises(ValueError, match="src contains NaN"):
        ops.count_inliers(rot, trans, bad, ref, 0.1, backend="warp")


# the streamed counting kernels (kernels.inliers_streamed.STREAMED_KERNELS, kernels.inliers_staged) by the
# bindings' switches: (STREAM_QUADS, STREAM_READ_AHEAD, STREAM_MAX_REGISTERS, STAGED_TALLY)
STREAMED_VARIANTS = {"2": (2, True, None, True), "1": (1, True, None, True), "1-direct": (1, False, None, True),
                     "1-r48": (1, False, 48, True), "1-pingpong": (1, "pingpong", None, True),
                     "1-staged": (1, "staged", None, True), "1-staged-redux": (1, "staged", None, False)}


def _streamed(fn, monkeypatch, target_threads=None, variant="2"):
    """Runs ``fn`` with the streamed counting kernel ``variant`` (``bindings.poses.STREAMED``), optionally
    with fewer target threads so that each group of threads walks several poses."""
    from miretr_fast.bindings import poses as bpo

    with monkeypatch.context() as m:
        m.setattr(bpo, "STREAMED", True)
        for name, value in zip(("STREAM_QUADS", "STREAM_READ_AHEAD", "STREAM_MAX_REGISTERS", "STAGED_TALLY"),
                               STREAMED_VARIANTS[variant]):
            m.setattr(bpo, name, value)
        if target_threads is not None:
            m.setattr(bpo, "STREAM_TARGET_THREADS", target_threads)
        return fn()


def _assert_counts_match(got, want, rot, trans, src, ref, tau):
    """Masks equal away from the threshold (the kernels fold -tau^2 into the norm's FMA chain), counts
    equal to the mask sums and to the reference's up to the entries near the threshold."""
    safe = ((_residuals64(rot, trans, src, ref) - tau).abs() > 1e-4).to(got[1].device)
    assert torch.equal(got[1][safe], want[1].to(got[1].device)[safe])
    assert torch.equal(got[0], got[1].sum(1))
    assert (got[0].cpu() - want[0].cpu()).abs().max() <= int((~safe).sum())


@pytest.mark.parametrize("variant", list(STREAMED_VARIANTS))
@pytest.mark.parametrize("c,p,target", [(1, 5, None), (7, 4, None), (9, 1023, None), (20, 2051, 64),
                                        (33, 1024, 64), (300, 4096, None), (5, 3, 1), (6, 8, 8)])
def test_count_inliers_streamed_matches_reference(c, p, target, variant, monkeypatch):
    # partial last quads (5, 1023, 2051, 3: byte stores), packed words (4, 1024, 4096); with a small thread
    # target each group walks several poses (up to STREAM_MAX_POSES) and the last group is partial
    rot, trans, src, ref = _inlier_case(c=c, p=p, seed=40 + c)
    want = ops.count_inliers(rot, trans, src, ref, 0.2, return_mask=True, backend="torch")
    got = _streamed(lambda: ops.count_inliers(rot, trans, src, ref, 0.2, return_mask=True, backend="warp"),
                    monkeypatch, target, variant)
    _assert_counts_match(got, want, rot, trans, src, ref, 0.2)
    counts = _streamed(lambda: ops.count_inliers(rot, trans, src, ref, 0.2, backend="warp"), monkeypatch, target,
                       variant)
    assert torch.equal(counts, got[0]) and counts.sum() > 0
    everything = _streamed(lambda: ops.count_inliers(rot, trans, src, ref, 1e6, backend="warp"), monkeypatch,
                           variant=variant)
    assert everything.tolist() == [p] * c


def test_count_inliers_streamed_layout_and_bad_input(monkeypatch):
    from miretr_fast.bindings import poses as bpo
    from miretr_fast.kernels import inliers_staged as kst

    monkeypatch.setattr(bpo, "STREAM_TARGET_THREADS", 1 << 20)
    monkeypatch.setattr(bpo, "STREAM_MAX_POSES", 64)
    for quads, per_group, poses in ((2, 512, 49), (1, 1024, 64)):  # 64: capped (98)
        monkeypatch.setattr(bpo, "STREAM_QUADS", quads)
        assert bpo.stream_layout(100_000, 4096, torch.device("cuda")) == (per_group, poses, 32)
        assert bpo.stream_layout(3, 5, torch.device("cuda"))[:1] == (32,)  # one or two quads, a whole warp
    assert bpo.stream_layout(3, 5, torch.device("cpu")) == (2, 1, 1)  # one quad per thread: 2 quads, 2 threads
    rot, trans, src, ref = _inlier_case(c=3, p=40)
    with monkeypatch.context() as m:  # a switch combination no kernel is built for
        m.setattr(bpo, "STREAM_QUADS", 2)
        m.setattr(bpo, "STREAM_READ_AHEAD", False)
        with pytest.raises(ValueError, match="no streamed counting kernel"):
            bpo._count_streamed(rot, trans, src, ref, 0.1, False, False)
    with monkeypatch.context() as m:  # more warps per block than the staged kernel's shared memory holds
        m.setattr(bpo, "STAGED_LANES", 256)
        with pytest.raises(ValueError, match="at most 128 threads"):
            bpo._streamed_kernel("staged", True, torch.device("cuda"))
        assert bpo._streamed_kernel("staged", False, torch.device("cpu"))[2]  # the CPU: one thread per block
    assert bpo._streamed_kernel("staged", True, torch.device("cuda"))[0] is kst.STAGED_KERNELS[(True, True)]
    with monkeypatch.context() as m:  # the warp reduction per pose (runs 22-28) instead of the tally
        m.setattr(bpo, "STAGED_TALLY", False)
        assert bpo._streamed_kernel("staged", False, torch.device("cuda"))[0] is kst.STAGED_KERNELS[(False, False)]
    bad = src.clone()
    bad[37, 2] = float("nan")  # in the last quad
    for variant in STREAMED_VARIANTS:
        with pytest.raises(ValueError, match="src contains NaN"):
            _streamed(lambda: ops.count_inliers(rot, trans, bad, ref, 0.1, backend="warp"), monkeypatch, None, variant)
        with pytest.raises(ValueError, match="ref contains NaN"):
            _streamed(lambda: ops.count_inliers(rot, trans, src, ref * float("inf"), 0.1, backend="warp"), monkeypatch,
                      None, variant)
        with pytest.raises(ValueError, match="R contains NaN"):
            _streamed(lambda: ops.count_inliers(rot * float("nan"), trans, src, ref, 0.1, backend="warp"), monkeypatch,
                      None, variant)
        with pytest.raises(ValueError, match="t contains NaN"):
            _streamed(lambda: ops.count_inliers(rot, trans * float("inf"), src, ref, 0.1, backend="warp"), monkeypatch,
                      None, variant)


@pytest.mark.parametrize("variant", list(STREAMED_VARIANTS))
def test_count_inliers_streamed_checks_every_pose_of_a_group(variant, monkeypatch):
    # 3 correspondences (one thread per group on the CPU) and a thread target of 1: each group walks 6 poses,
    # so the thread checks the poses after its own too
    rot, trans, src, ref = _inlier_case(c=12, p=3, seed=5)
    for name, r, t in (("R", rot.clone(), trans), ("t", rot, trans.clone())):
        (r if name == "R" else t)[10, 0] = float("nan")
        with pytest.raises(ValueError, match=f"{name} contains NaN"):
            _streamed(lambda: ops.count_inliers(r, t, src, ref, 0.1, backend="warp"), monkeypatch, 1, variant)


@pytest.mark.cuda
@pytest.mark.parametrize("p", [4096, 4100, 32640, 70001])
@pytest.mark.parametrize("target,variant", [(None, "2"), (4096, "2"), (None, "1"), (4096, "1"), (None, "1-direct"),
                                            (4096, "1-direct"), (None, "1-r48"), (None, "1-staged"),
                                            (4096, "1-staged"), (None, "1-staged-redux"), (4096, "1-staged-redux")])
def test_cuda_count_inliers_streamed_matches_blocked(p, target, variant, monkeypatch):
    # 1001 poses: one pose per group (default target) or 64 per group with a partial last one (target 4096);
    # 4100 points: packed words, 1025 quads, so a group's last warp has lanes past the last quad; 70001 points:
    # byte stores and a partial last quad; warps of 32 lanes sum the counts
    rot, trans, src, ref = (x.cuda() for x in _inlier_case(c=1001, p=p, seed=26))
    blocked = _with_blocked(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp"))
    got = _streamed(lambda: ops.count_inliers(rot, trans, src, ref, 0.1, return_mask=True, backend="warp"),
                    monkeypatch, target, variant)
    _assert_counts_match(got, blocked, rot, trans, src, ref, 0.1)
    assert int(got[0].sum()) > 1000
    everything = _streamed(lambda: ops.count_inliers(rot[:9], trans[:9], src, ref, 1e6, backend="warp"),
                           monkeypatch, target, variant)
    assert everything.tolist() == [p] * 9
    bad = src.clone()
    bad[-1, 0] = float("inf")
    with pytest.raises(ValueError, match="src contains NaN"):
        _streamed(lambda: ops.count_inliers(rot, trans, bad, ref, 0.1, backend="warp"), monkeypatch, target,
                  variant)


@pytest.mark.parametrize("num_points", [37, 203])
@pytest.mark.parametrize("symmetric", [False, True])
def test_add_kernels_match_the_legacy_block_kernel(symmetric, num_points, monkeypatch):
    """The thread-per-pair ADD / ADD-S kernels and the split ADD kernel of CUDA against the previous
    block-per-pair kernel (poses.LEGACY), on a point count that is not a multiple of the 4- and 16-point
    blocking (37 points: less than one 64-point group of the split kernel; 203: three full groups and a tail)."""
    from miretr_fast.bindings import poses as binding

    rot, trans = _poses(6, 3)
    pts = torch.randn(num_points, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    new = ops.pairwise_add(rot, trans, pts, symmetric=symmetric, backend="warp")
    monkeypatch.setattr(binding, "ADD_FUSED", False)  # the split kernels, CUDA's path of ADD so far
    monkeypatch.setattr(binding, "SPLIT_ADD_ON_CPU", True)  # the CUDA path of ADD (points split over threads)
    split = ops.pairwise_add(rot, trans, pts, symmetric=symmetric, backend="warp")
    monkeypatch.setattr(binding, "LEGACY", True)
    old = ops.pairwise_add(rot, trans, pts, symmetric=symmetric, backend="warp")
    torch.testing.assert_close(new, old, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(split, old, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("num_poses", [1, 2, 3, 70])
def test_split_add_upper_triangle(num_poses, monkeypatch):
    """The CUDA ADD path sums the upper-triangle pairs only and mirrors them: every (a, b) of 1, 2, 3 and 70
    poses (triangle index inversion over many rows) against the thread-per-pair kernel, exactly symmetric,
    zero diagonal."""
    from miretr_fast.bindings import poses as binding

    rot, trans = _poses(num_poses, 11)
    pts = torch.randn(150, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    monkeypatch.setattr(binding, "ADD_FUSED", False)  # the thread-per-pair kernel, then the split ones
    want = ops.pairwise_add(rot, trans, pts, backend="warp")
    monkeypatch.setattr(binding, "SPLIT_ADD_ON_CPU", True)
    got = _assert_pairwise_add_matches(rot, trans, pts, want)
    # the thread-per-pair split kernel (one pair per thread instead of 4) gives the same matrix
    monkeypatch.setattr(binding, "ADD_PAIRS_PER_THREAD", 1)
    one = ops.pairwise_add(rot, trans, pts, backend="warp")
    torch.testing.assert_close(one, got, rtol=1e-12, atol=1e-12)
    assert torch.equal(one, one.T)
