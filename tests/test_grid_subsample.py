"""grid_subsample: parity torch vs warp, an independent float64 numpy oracle, gradients, bad input."""
import math

import numpy as np
import pytest
import torch

from miretr_fast import ops
from helpers import random_stacked_points

BACKENDS = ["torch", "warp"]


def numpy_grid_subsample(points: np.ndarray, lengths, v: float):
    """Independent oracle: a dict per cloud from voxel tuple to the member points, sorted (z, y, x)."""
    out, out_lengths, start = [], [], 0
    for n in lengths:
        cloud = points[start:start + n].astype(np.float64)
        start += n
        if n == 0:
            out_lengths.append(0)
            continue
        origin = np.floor(cloud.min(0) / v) * v
        idx = np.floor((cloud - origin) / v).astype(np.int64)
        voxels: dict[tuple, list] = {}
        for p, key in zip(cloud, map(tuple, idx)):
            voxels.setdefault(key, []).append(p)
        keys = sorted(voxels, key=lambda k: (k[2], k[1], k[0]))
        out.extend(np.mean(voxels[k], axis=0) for k in keys)
        out_lengths.append(len(keys))
    return np.array(out).reshape(-1, 3), np.array(out_lengths)


CASES = [
    ("uniform", [500, 300], 1.0, 0.0, 0.1),
    ("empty cloud in the middle", [200, 0, 150], 1.0, 0.0, 0.2),
    ("single points", [1, 1, 1], 1.0, 0.0, 0.05),
    ("far from origin", [400], 1.0, 1.0e5, 0.05),
    ("negative coordinates", [300, 300], 2.0, -7.3, 0.3),
    ("all in one voxel", [256], 1e-3, 0.5, 1.0),
    ("voxel smaller than spacing", [100], 1.0, 0.0, 1e-4),
    ("key space beyond 62 bits", [60, 60], 10.0, 0.0, 1e-8),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name,lengths,scale,offset,voxel", CASES, ids=[c[0] for c in CASES])
def test_matches_numpy_oracle_float64(backend, name, lengths, scale, offset, voxel):
    pts, lens = random_stacked_points(lengths, scale, offset, dtype=torch.float64)
    out, out_lengths = ops.grid_subsample(pts, lens, voxel, backend=backend)
    ref, ref_lengths = numpy_grid_subsample(pts.numpy(), lengths, voxel)
    assert out.dtype == torch.float64 and out_lengths.dtype == torch.int64
    np.testing.assert_array_equal(out_lengths.numpy(), ref_lengths)
    np.testing.assert_allclose(out.numpy(), ref, rtol=1e-12, atol=1e-12 * max(1.0, abs(offset)))


@pytest.mark.parametrize("seed", range(6))
def test_parity_torch_vs_warp_float32_random(seed):
    g = torch.Generator().manual_seed(seed)
    b = int(torch.randint(1, 5, (1,), generator=g))
    lengths = torch.randint(0, 3000, (b,), generator=g)
    scale = float(10 ** torch.empty(1).uniform_(-1, 2, generator=g))
    pts, lens = random_stacked_points(lengths.tolist(), scale, -scale / 3, generator=g)
    voxel = scale / float(torch.randint(3, 60, (1,), generator=g))
    a, la = ops.grid_subsample(pts, lens, voxel, backend="torch")
    w, lw = ops.grid_subsample(pts, lens, voxel, backend="warp")
    assert torch.equal(la, lw)
    torch.testing.assert_close(w, a, rtol=1e-6, atol=1e-6 * scale)


def test_duplicates_and_clustered_points_agree():
    base = torch.rand(50, 3)
    pts = torch.cat([base.repeat(40, 1), torch.rand(300, 3) * 1e-4])  # heavy duplicates + one tight cluster
    lens = torch.tensor([2000, 300])
    a = ops.grid_subsample(pts, lens, 0.01, backend="torch")
    w = ops.grid_subsample(pts, lens, 0.01, backend="warp")
    assert torch.equal(a[1], w[1])
    torch.testing.assert_close(w[0], a[0], rtol=1e-6, atol=1e-7)
    assert int(w[1][1]) == 1  # the whole 0.1 mm cluster is one voxel


@pytest.mark.parametrize("backend", BACKENDS)
def test_output_is_sorted_x_fastest_then_y_then_z(backend):
    pts, lens = random_stacked_points([2000], 1.0, 0.0)
    v = 0.1
    out, _ = ops.grid_subsample(pts, lens, v, backend=backend)
    origin = torch.floor(pts.double().min(0).values / v) * v
    idx = torch.floor((out.double() - origin) / v).long()  # barycenters stay inside their voxel
    key = idx[:, 0] + 100 * (idx[:, 1] + 100 * idx[:, 2])
    assert bool((key[1:] > key[:-1]).all())


@pytest.mark.parametrize("backend", BACKENDS)
def test_deterministic_across_calls(backend):
    pts, lens = random_stacked_points([3000, 1000], 1.0, 0.0)
    a = ops.grid_subsample(pts, lens, 0.05, backend=backend)
    b = ops.grid_subsample(pts, lens, 0.05, backend=backend)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_batch_and_all_empty_clouds(backend):
    out, lens = ops.grid_subsample(torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64), 0.1, backend=backend)
    assert out.shape == (0, 3) and lens.shape == (0,)
    out, lens = ops.grid_subsample(torch.zeros(0, 3), torch.tensor([0, 0]), 0.1, backend=backend)
    assert out.shape == (0, 3) and lens.tolist() == [0, 0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_lengths_as_list_and_int32(backend):
    pts, _ = random_stacked_points([10, 20])
    a = ops.grid_subsample(pts, [10, 20], 0.2, backend=backend)
    b = ops.grid_subsample(pts, torch.tensor([10, 20], dtype=torch.int32), 0.2, backend=backend)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_gradcheck_float64_warp():
    pts, lens = random_stacked_points([40, 25], 1.0, 0.0, dtype=torch.float64)
    pts.requires_grad_(True)
    fn = lambda p: ops.grid_subsample(p, lens, 0.3, backend="warp")[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (pts,), eps=1e-6, atol=1e-8)


def _outputs_and_grads(pts, lens, voxel_size, weight_fn):
    """Per backend (BACKENDS order): (out, out_lengths) and the gradient of sum(out * weight_fn(arange))."""
    outs, grads = [], []
    for backend in BACKENDS:
        p = pts.clone().requires_grad_(True)
        out, out_lengths = ops.grid_subsample(p, lens, voxel_size, backend=backend)
        weight = weight_fn(torch.arange(out.numel(), dtype=out.dtype).reshape(out.shape))
        (out * weight).sum().backward()
        outs.append((out.detach(), out_lengths))
        grads.append(p.grad)
    return outs, grads


def test_warp_gradient_matches_reference_autograd_float32():
    pts, lens = random_stacked_points([700, 300], 1.0, 0.0)
    _, grads = _outputs_and_grads(pts, lens, 0.1, torch.sin)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-6, atol=1e-7)



@pytest.mark.parametrize("regime", ["dense", "sorted"])
def test_cpu_paths_bit_identical_to_reference_with_gradients(regime, monkeypatch):
    """The Warp CPU op accumulates a small key space densely and sorts a large one: force each regime on the
    same clouds (empty cloud and duplicates included) and require the reference's exact output and gradient."""
    from miretr_fast.bindings import grid_subsample as binding

    called = []
    original = binding.k.cpu_dense_accumulate if regime == "dense" else binding.k.cpu_voxel_runs
    monkeypatch.setattr(binding, "_DENSE_CELLS_PER_POINT", 10**9 if regime == "dense" else 0)
    real_launch = binding.runtime.launch

    def spy(kernel, *args, **kwargs):
        called.append(kernel)
        return real_launch(kernel, *args, **kwargs)

    monkeypatch.setattr(binding.runtime, "launch", spy)
    pts, lens = random_stacked_points([900, 0, 400, 1], 2.0, -0.7, generator=torch.Generator().manual_seed(3))
    pts = torch.cat([pts[:300], pts[:300], pts[600:]])  # 300 exact duplicates in the first cloud
    lens = torch.tensor([900, 0, 400, 1])
    outs, grads = _outputs_and_grads(pts, lens, 0.11, torch.cos)
    assert original in called
    assert torch.equal(outs[1][1], outs[0][1])
    assert torch.equal(outs[1][0], outs[0][0])  # same float64 sums in the same order: bit-identical
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-6, atol=1e-7)

BAD_INPUTS = [
    (lambda: ("not a tensor", torch.tensor([1]), 0.1), TypeError, "points must be a torch.Tensor"),
    (lambda: (torch.zeros(4, 3, dtype=torch.int64), torch.tensor([4]), 0.1), TypeError, "float32 or float64"),
    (lambda: (torch.zeros(4, 2), torch.tensor([4]), 0.1), ValueError, r"shape \(\*, 3\)"),
    (lambda: (torch.zeros(4), torch.tensor([4]), 0.1), ValueError, "shape"),
    (lambda: (torch.tensor([[0.0, math.nan, 0.0]]), torch.tensor([1]), 0.1), ValueError, "NaN or inf"),
    (lambda: (torch.tensor([[0.0, math.inf, 0.0]]), torch.tensor([1]), 0.1), ValueError, "NaN or inf"),
    (lambda: (torch.zeros(4, 3), torch.tensor([3]), 0.1), ValueError, "sum to 4"),
    (lambda: (torch.zeros(4, 3), torch.tensor([5, -1]), 0.1), ValueError, "non-negative"),
    (lambda: (torch.zeros(4, 3), torch.tensor([4.0]), 0.1), TypeError, "integer"),
    (lambda: (torch.zeros(4, 3), torch.tensor([[4]]), 0.1), ValueError, "1-D"),
    (lambda: (torch.zeros(4, 3), torch.tensor([4]), 0.0), ValueError, "voxel_size"),
    (lambda: (torch.zeros(4, 3), torch.tensor([4]), -1.0), ValueError, "voxel_size"),
    (lambda: (torch.zeros(4, 3), torch.tensor([4]), math.nan), ValueError, "voxel_size"),
    (lambda: (torch.zeros(4, 3), torch.tensor([4]), "0.1"), TypeError, "voxel_size"),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("make,exc,match", BAD_INPUTS)
def test_bad_input_raises_clear_errors(backend, make, exc, match):
    with pytest.raises(exc, match=match):
        ops.grid_subsample(*make(), backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_voxel_too_small_for_extent_is_a_value_error(backend):
    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0e6, 0.0, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="too small"):
        ops.grid_subsample(pts, torch.tensor([2]), 1e-14, backend=backend)


@pytest.mark.cuda
@pytest.mark.parametrize("seed", range(4))
def test_cuda_parity_warp_vs_reference(seed):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(0, 200_000, (3,), generator=g)
    pts, lens = random_stacked_points(lengths.tolist(), 5.0, -1.0, generator=g)
    ref = ops.grid_subsample(pts, lens, 0.02, backend="torch")
    ref_cuda = ops.grid_subsample(pts.cuda(), lens.cuda(), 0.02, backend="torch")
    out = ops.grid_subsample(pts.cuda(), lens.cuda(), 0.02, backend="warp")
    assert out[0].device.type == "cuda" and out[1].device.type == "cuda"
    assert torch.equal(out[1].cpu(), ref[1]) and torch.equal(ref_cuda[1].cpu(), ref[1])
    torch.testing.assert_close(out[0].cpu(), ref[0], rtol=1e-6, atol=1e-6)


@pytest.mark.cuda
def test_cuda_adversarial_and_gradients():
    pts = torch.cat([torch.rand(100, 3).repeat(50, 1), torch.rand(1000, 3) * 1e3 + 1e5]).double()
    lens = torch.tensor([5000, 1000])
    for v in (0.01, 1e-9):  # packed keys and the multi-pass fallback
        ref = ops.grid_subsample(pts, lens, v, backend="torch")
        p = pts.cuda().requires_grad_(True)
        out = ops.grid_subsample(p, lens.cuda(), v, backend="warp")
        assert torch.equal(out[1].cpu(), ref[1])
        torch.testing.assert_close(out[0].detach().cpu(), ref[0], rtol=1e-12, atol=1e-9)
    out[0].sum().backward()
    q = pts.clone().requires_grad_(True)
    ops.grid_subsample(q, lens, 1e-9, backend="torch")[0].sum().backward()
    torch.testing.assert_close(p.grad.cpu(), q.grad)


def test_warp_double_backward_raises():
    """The Warp backward is not itself differentiable: a second derivative raises instead of being zero."""
    pts, lens = random_stacked_points([70, 30], 1.0, 0.0)
    p = pts.clone().requires_grad_(True)
    out, _ = ops.grid_subsample(p, lens, 0.1, backend="warp")
    (gp,) = torch.autograd.grad(out.square().sum(), p, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gp.sum().backward()
