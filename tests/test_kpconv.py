"""ops.kpconv / max_pool / nearest_upsample: numpy oracle, torch vs Warp parity, gradients, padding, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from miretr_fast import ops
from miretr_fast.bindings import kpconv as binding
from miretr_fast.bindings import kpconv_blas


@pytest.fixture(params=["kernels", "blas"])
def cpu_path(request, monkeypatch):
    """Both CPU paths of the warp backend's kpconv: the Warp kernels, and the chunked BLAS form of
    bindings.kpconv_blas (the default for CPU tensors)."""
    monkeypatch.setattr(binding, "CPU_BLAS", request.param == "blas")
    return request.param


@pytest.fixture
def kernels_on_cpu(monkeypatch):
    """Tests of the Warp kernels themselves (their chunking, buffer reuse) run them on the CPU."""
    monkeypatch.setattr(binding, "CPU_BLAS", False)


def radius_neighbors(q: torch.Tensor, s: torch.Tensor, radius: float, limit: int) -> torch.Tensor:
    """Brute-force (M, limit) int64 neighbours with d^2 < r^2, closest first (ties by index), padded with S."""
    n_s = s.shape[0]
    d2 = ((q[:, None, :] - s[None, :, :]) ** 2).sum(-1)
    d2 = torch.where(d2 < radius**2, d2, torch.full_like(d2, float("inf")))
    vals, order = torch.sort(d2, dim=1, stable=True)
    idx = torch.where(torch.isinf(vals), torch.full_like(order, n_s), order)[:, :limit]
    if idx.shape[1] < limit:
        idx = torch.cat([idx, torch.full((q.shape[0], limit - idx.shape[1]), n_s)], dim=1)
    return idx


def kpconv_numpy(q, s, idx, f, kp, w, sigma):
    """Independent float64 loop over queries and neighbours."""
    q, s, f, kp, w = (np.asarray(a.detach(), dtype=np.float64) for a in (q, s, f, kp, w))
    idx = np.asarray(idx)
    n_s = s.shape[0]
    positive = f.sum(axis=1) > 0
    out = np.zeros((q.shape[0], w.shape[2]))
    for i in range(q.shape[0]):
        count = 0
        for t in idx[i]:
            if t == n_s:
                continue
            count += int(positive[t])
            h = np.maximum(0.0, 1.0 - np.linalg.norm(s[t] - q[i] - kp, axis=1) / sigma)  # (K,)
            out[i] += np.einsum("k,c,kco->o", h, f[t], w)
        out[i] /= max(count, 1)
    return out


def make_case(m=40, s=50, h=12, k=15, c_in=6, c_out=5, dtype=torch.float32, seed=0, radius=0.35, offset=0.0):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand((m, 3), generator=g, dtype=torch.float64) + offset).to(dtype)
    sp = (torch.rand((s, 3), generator=g, dtype=torch.float64) + offset).to(dtype)
    idx = radius_neighbors(q, sp, radius, h)
    f = torch.randn((s, c_in), generator=g, dtype=torch.float64).to(dtype)
    kp = (torch.randn((k, 3), generator=g, dtype=torch.float64) * 0.15).to(dtype)
    w = torch.randn((k, c_in, c_out), generator=g, dtype=torch.float64).to(dtype)
    return q, sp, idx, f, kp, w, 0.3


def run(backend, q, sp, idx, f, kp, w, sigma, grad_seed=1):
    f = f.clone().requires_grad_(True)
    w = w.clone().requires_grad_(True)
    out = ops.kpconv(q, sp, idx, f, kp, w, sigma, backend=backend)
    # drawn in float64 whatever out's dtype, so float32 and float64 runs see the same upstream gradient
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(grad_seed), dtype=torch.float64)
    g = g.to(dtype=out.dtype, device=out.device)
    gf, gw = torch.autograd.grad(out, (f, w), g) if out.numel() else (torch.zeros_like(f), torch.zeros_like(w))
    return out.detach(), gf, gw


def assert_rel_close(actual, expected, rel=1e-5):
    expected = expected.to(actual.dtype).to(actual.device)
    scale = float(expected.abs().max()) if expected.numel() else 1.0
    torch.testing.assert_close(actual, expected, rtol=rel, atol=rel * max(scale, 1e-12))


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("c_in", [1, 6])
def test_matches_numpy_oracle(backend, c_in):
    case = make_case(m=12, s=20, h=8, c_in=c_in, dtype=torch.float64, seed=c_in)
    case[3][::3] *= -1  # mix of positive and non-positive feature rows: exercises the counting rule
    out = ops.kpconv(*case, backend=backend)
    expected = torch.from_numpy(kpconv_numpy(*case))
    assert float(expected.abs().max()) > 0.1  # the case is not trivial
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("c_in,c_out", [(1, 8), (6, 5), (32, 32)])
def test_parity_forward_and_gradients_float32(c_in, c_out):
    case = make_case(m=60, s=70, h=16, c_in=c_in, c_out=c_out, seed=c_in)
    ref = run("torch", *case)
    got = run("warp", *case)
    for a, b in zip(got, ref):
        assert float(b.abs().max()) > 0
        assert_rel_close(a, b)


@pytest.mark.usefixtures("cpu_path")
def test_parity_far_from_origin_and_random_indices():
    """Coordinates near 1e3 and arbitrary (repeated, unsorted, partly padded) neighbour slots."""
    q, sp, _, f, kp, w, sigma = make_case(m=30, s=25, h=10, offset=1000.0, seed=5)
    idx = torch.randint(0, sp.shape[0] + 1, (q.shape[0], 10), generator=torch.Generator().manual_seed(3))
    sp = q[torch.randint(0, 30, (25,), generator=torch.Generator().manual_seed(4))] + 0.05 * torch.randn(25, 3)
    ref = run("torch", q, sp, idx, f, kp, w, sigma)
    got = run("warp", q, sp, idx, f, kp, w, sigma)
    assert float(ref[0].abs().max()) > 0
    for a, b in zip(got, ref):
        assert_rel_close(a, b)  # needs (s - q) - k in the kernel: s - (q + k) loses ~1e-4 at 1e3


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_gradcheck_float64(backend):
    q, sp, idx, f, kp, w, sigma = make_case(m=8, s=10, h=6, k=4, c_in=5, c_out=3, dtype=torch.float64, seed=2)
    f.requires_grad_(True)
    w.requires_grad_(True)
    fn = lambda f_, w_: ops.kpconv(q, sp, idx, f_, kp, w_, sigma, backend=backend)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (f, w), eps=1e-6, atol=1e-8)


@pytest.mark.usefixtures("cpu_path")
def test_padding_contributes_nothing_and_empty_neighborhoods():
    q, sp, idx, f, kp, w, sigma = make_case(m=10, s=15, h=6, seed=7)
    n_s = sp.shape[0]
    idx[3] = n_s  # a query whose neighbours are all padding
    idx[4, 2:] = n_s
    for backend in ("torch", "warp"):
        out, gf, gw = run(backend, q, sp, idx, f, kp, w, sigma)
        assert torch.all(out[3] == 0)
        # moving a padded slot's would-be support far away changes nothing
        idx2 = idx.clone()
        idx2[4, 2:] = n_s
        out_far = ops.kpconv(q, sp, idx2, f, kp, w, sigma, backend=backend)
        torch.testing.assert_close(out_far, out)
        # supports that no query references get no gradient
        used = torch.zeros(n_s, dtype=torch.bool)
        used[idx[idx < n_s]] = True
        assert torch.all(gf[~used] == 0)


@pytest.mark.usefixtures("cpu_path")
def test_count_rule_uses_positive_row_sums():
    """All neighbours with non-positive row sums -> divide by 1, i.e. the plain sum."""
    q, sp, idx, f, kp, w, sigma = make_case(m=6, s=12, h=5, dtype=torch.float64, seed=8)
    f = -f.abs()
    plain = torch.from_numpy(kpconv_numpy(q, sp, idx, f, kp, w, sigma))
    f_pos = f.clone()
    for backend in ("torch", "warp"):
        torch.testing.assert_close(ops.kpconv(q, sp, idx, f, kp, w, sigma, backend=backend), plain)
    f_pos[:, 0] += 100.0  # now every row sums to > 0: divide by the number of valid neighbours
    counts = (idx < sp.shape[0]).sum(1).clamp(min=1).to(torch.float64)
    for backend in ("torch", "warp"):
        out = ops.kpconv(q, sp, idx, f_pos, kp, w, sigma, backend=backend)
        unnormalised = torch.from_numpy(kpconv_numpy(q, sp, idx, f_pos, kp, w, sigma)) * counts[:, None]
        torch.testing.assert_close(out * counts[:, None], unnormalised)


@pytest.mark.usefixtures("cpu_path")
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_empty_shapes(backend):
    q, sp, idx, f, kp, w, sigma = make_case(m=5, s=6, h=4, seed=9)
    out = ops.kpconv(q[:0], sp, idx[:0], f, kp, w, sigma, backend=backend)
    assert out.shape == (0, w.shape[2])
    out = ops.kpconv(q, sp, idx[:, :0], f, kp, w, sigma, backend=backend)
    assert out.shape == (5, w.shape[2]) and torch.all(out == 0)
    no_s = torch.zeros((5, 3), dtype=torch.int64)
    out = ops.kpconv(q, sp[:0], no_s, f[:0], kp, w, sigma, backend=backend)
    assert out.shape == (5, w.shape[2]) and torch.all(out == 0)


@pytest.mark.usefixtures("cpu_path")
def test_warp_backward_is_deterministic():
    case = make_case(m=50, s=20, h=16, c_in=7, seed=10)  # many queries per support
    a = run("warp", *case)
    b = run("warp", *case)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def chunk_case(dtype, seed):
    """60 queries with random indices (padding included), an all-padding query and a support named several
    times by one query: the case the chunking tests cut into pieces."""
    q, sp, _, f, kp, w, sigma = make_case(m=60, s=25, h=10, c_in=6, c_out=5, dtype=dtype, seed=seed)
    idx = torch.randint(0, sp.shape[0] + 1, (60, 10), generator=torch.Generator().manual_seed(seed + 1))
    idx[5] = sp.shape[0]  # an all-padding query
    idx[6, :4] = 3  # a support named several times by one query
    return q, sp, idx, f, kp, w, sigma


@pytest.mark.usefixtures("kernels_on_cpu")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_warp_chunked_matches_unchunked_and_is_deterministic(monkeypatch, dtype):
    """Tiny chunks (1 query; 7 queries, the last chunk short) agree with one chunk and with the reference."""
    case = chunk_case(dtype, 14)
    q, sp, idx, f, kp, w, sigma = case
    ref = run("torch", *case)
    monkeypatch.setattr(binding, "CHUNK_BYTES", 1 << 40)
    assert binding._chunk_rows(60, 15, 6, dtype) == 60
    whole = run("warp", *case)
    row_bytes = 15 * 6 * torch.empty((), dtype=dtype).element_size()
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for chunk_bytes, rows in ((1, 1), (7 * row_bytes, 7)):
        monkeypatch.setattr(binding, "CHUNK_BYTES", chunk_bytes)
        assert binding._chunk_rows(60, 15, 6, dtype) == rows
        got = run("warp", *case)
        again = run("warp", *case)
        for a, b, r, x in zip(got, whole, ref, again):
            assert float(r.abs().max()) > 0
            assert_rel_close(a, b, rel=tol)
            assert_rel_close(a, r, rel=max(tol, 1e-10))
            assert torch.equal(a, x)
        # one gradient at a time takes the other branches of the backward
        fr, wr = f.clone().requires_grad_(True), w.clone().requires_grad_(True)
        (gf,) = torch.autograd.grad(ops.kpconv(q, sp, idx, fr, kp, w, sigma, backend="warp").sum(), fr)
        (gw,) = torch.autograd.grad(ops.kpconv(q, sp, idx, f, kp, wr, sigma, backend="warp").sum(), wr)
        (gf_ref,) = torch.autograd.grad(ops.kpconv(q, sp, idx, fr, kp, w, sigma, backend="torch").sum(), fr)
        (gw_ref,) = torch.autograd.grad(ops.kpconv(q, sp, idx, f, kp, wr, sigma, backend="torch").sum(), wr)
        assert_rel_close(gf, gf_ref, rel=max(tol, 1e-10))
        assert_rel_close(gw, gw_ref, rel=max(tol, 1e-10))


@pytest.mark.usefixtures("kernels_on_cpu")
@pytest.mark.parametrize("chunk_bytes", [1, 1 << 40])
def test_warp_second_backward_through_one_graph(monkeypatch, chunk_bytes):
    """The backward reuses the forward's buffer (last chunk's aggregate) once; a second backward recomputes."""
    monkeypatch.setattr(binding, "CHUNK_BYTES", chunk_bytes)
    q, sp, idx, f, kp, w, sigma = make_case(m=30, s=25, h=10, seed=16)
    f.requires_grad_(True)
    w.requires_grad_(True)
    out = ops.kpconv(q, sp, idx, f, kp, w, sigma, backend="warp")
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(17), dtype=torch.float64).float()
    first = torch.autograd.grad(out, (f, w), g, retain_graph=True)
    second = torch.autograd.grad(out, (f, w), g)
    ref = run("torch", q, sp, idx, f.detach(), kp, w.detach(), sigma, grad_seed=17)  # same upstream gradient
    for a, b, r in zip(first, second, ref[1:]):
        assert torch.equal(a, b)
        assert_rel_close(a, r)


@pytest.mark.parametrize("blas", [False, True], ids=["kernels", "blas"])
def test_gradcheck_float64_one_query_chunks(monkeypatch, blas):
    """Both CPU paths, one query per chunk."""
    monkeypatch.setattr(binding, "CPU_BLAS", blas)
    monkeypatch.setattr(kpconv_blas if blas else binding, "CHUNK_BYTES", 1)
    q, sp, idx, f, kp, w, sigma = make_case(m=8, s=10, h=6, k=4, c_in=5, c_out=3, dtype=torch.float64, seed=2)
    f.requires_grad_(True)
    w.requires_grad_(True)
    fn = lambda f_, w_: ops.kpconv(q, sp, idx, f_, kp, w_, sigma, backend="warp")  # noqa: E731
    assert torch.autograd.gradcheck(fn, (f, w), eps=1e-6, atol=1e-8)


@pytest.mark.usefixtures("cpu_path")
def test_no_gradient_to_coordinates():
    q, sp, idx, f, kp, w, sigma = make_case(m=5, s=6, h=4, seed=11)
    q.requires_grad_(True)
    f.requires_grad_(True)
    out = ops.kpconv(q, sp, idx, f, kp, w, sigma, backend="warp")
    out.sum().backward()
    assert q.grad is None and f.grad is not None


def test_bad_input():
    q, sp, idx, f, kp, w, sigma = make_case(m=5, s=6, h=4, seed=12)
    with pytest.raises(ValueError, match="q_points"):
        ops.kpconv(q[:, :2], sp, idx, f, kp, w, sigma)
    with pytest.raises(TypeError, match="s_points"):
        ops.kpconv(q, sp.double(), idx, f, kp, w, sigma)
    with pytest.raises(TypeError, match="q_points"):
        ops.kpconv(q.long(), sp, idx, f, kp, w, sigma)
    with pytest.raises(ValueError, match="features"):
        ops.kpconv(q, sp, idx, f[:-1], kp, w, sigma)
    with pytest.raises(ValueError, match="weights"):
        ops.kpconv(q, sp, idx, f, kp, w[:, :-1], sigma)
    with pytest.raises(ValueError, match="weights"):
        ops.kpconv(q, sp, idx, f, kp[:-1], w, sigma)
    with pytest.raises(ValueError, match="neighbor_idx"):
        ops.kpconv(q, sp, idx + 1, f, kp, w, sigma)
    with pytest.raises(ValueError, match="neighbor_idx"):
        ops.kpconv(q, sp, idx - 1, f, kp, w, sigma)
    with pytest.raises(ValueError, match="neighbor_idx"):
        ops.kpconv(q, sp, idx[:-1], f, kp, w, sigma)
    with pytest.raises(TypeError, match="neighbor_idx"):
        ops.kpconv(q, sp, idx.float(), f, kp, w, sigma)
    with pytest.raises(ValueError, match="sigma"):
        ops.kpconv(q, sp, idx, f, kp, w, 0.0)
    with pytest.raises(ValueError, match="sigma"):
        ops.kpconv(q, sp, idx, f, kp, w, float("nan"))
    bad = q.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="q_points"):
        ops.kpconv(bad, sp, idx, f, kp, w, sigma)
    with pytest.raises(TypeError, match="features"):
        ops.kpconv(q, sp, idx, f.numpy(), kp, w, sigma)
    with pytest.raises(ValueError, match="backend"):
        ops.kpconv(q, sp, idx, f, kp, w, sigma, backend="numpy")


def max_pool_numpy(f, idx):
    f = np.vstack([np.asarray(f, dtype=np.float64), np.zeros((1, f.shape[1]))])
    return np.stack([f[row].max(axis=0) for row in np.asarray(idx)])


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_max_pool_and_upsample(backend):
    g = torch.Generator().manual_seed(13)
    f = torch.randn((9, 4), generator=g, dtype=torch.float64) - 1.0
    idx = torch.randint(0, 10, (7, 5), generator=g)
    idx[0] = torch.tensor([0, 1, 2, 3, 4])  # no padding: max may be negative
    idx[1] = 9  # only padding: zeros
    out = ops.max_pool(f, idx, backend=backend)
    torch.testing.assert_close(out, torch.from_numpy(max_pool_numpy(f, idx)))
    assert torch.all(out[1] == 0)
    assert bool((out[0] < 0).any())
    up = ops.nearest_upsample(f, idx, backend=backend)
    expected = torch.cat([f, f.new_zeros(1, 4)])[idx[:, 0]]
    torch.testing.assert_close(up, expected)
    fr = f.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: ops.max_pool(x, idx, backend=backend), (fr,))
    assert torch.autograd.gradcheck(lambda x: ops.nearest_upsample(x, idx, backend=backend), (fr,))
    with pytest.raises(ValueError, match="upsampling_idx"):
        ops.nearest_upsample(f, idx[:, :0], backend=backend)
    with pytest.raises(ValueError, match="neighbor_idx"):
        ops.max_pool(f, idx + 1, backend=backend)


def test_chunk_budget_follows_the_device(monkeypatch):
    monkeypatch.setattr(binding, "CHUNK_BYTES", 15 * 6 * 4 * 7)  # 7 float32 rows of K = 15, C = 6
    monkeypatch.setattr(binding, "CUDA_CHUNK_BYTES", 15 * 6 * 4 * 20)
    assert binding._chunk_rows(60, 15, 6, torch.float32) == 7
    assert binding._chunk_rows(60, 15, 6, torch.float32, torch.device("cpu")) == 7
    assert binding._chunk_rows(60, 15, 6, torch.float32, torch.device("cuda")) == 20


@pytest.mark.cuda
@pytest.mark.parametrize("cuda_chunk_bytes", [None, 15 * 32 * 4 * 37])  # default; ~37 rows per chunk
@pytest.mark.parametrize("c_in,c_out", [(1, 64), (32, 32), (130, 17)])
def test_cuda_parity(c_in, c_out, cuda_chunk_bytes, monkeypatch):
    if cuda_chunk_bytes is not None:
        monkeypatch.setattr(binding, "CUDA_CHUNK_BYTES", cuda_chunk_bytes)
    case = make_case(m=300, s=400, h=30, c_in=c_in, c_out=c_out, radius=0.25, seed=c_in)
    ref = run("torch", *[t.double() if torch.is_tensor(t) and t.is_floating_point() else t for t in case])
    cuda_case = [t.cuda() if torch.is_tensor(t) else t for t in case]
    got = run("warp", *cuda_case)
    for a, b in zip(got, ref):
        assert a.is_cuda
        assert float(b.abs().max()) > 0
        assert_rel_close(a.cpu(), b.float())
    again = run("warp", *cuda_case)
    for x, y in zip(got, again):
        assert torch.equal(x, y)  # deterministic on CUDA too (no float atomics)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_blas_chunks_agree_with_one_chunk_and_the_reference(monkeypatch, dtype):
    """The BLAS CPU path in chunks of 1 and 7 queries (the last one short) gives the one-chunk result to
    rounding, the reference's values and gradients, and the same bits on a repeat."""
    monkeypatch.setattr(binding, "CPU_BLAS", True)
    case = chunk_case(dtype, 18)
    q, sp, idx, f, kp, w, sigma = case
    ref = run("torch", *case)
    monkeypatch.setattr(kpconv_blas, "CHUNK_BYTES", 1 << 40)
    whole = run("warp", *case)
    itemsize = torch.empty((), dtype=dtype).element_size()
    per_query = 10 * 15 * itemsize  # the H x K influences, the largest per-query temporary here
    assert kpconv_blas._rows_per_chunk(60, 10, 15, 6, itemsize) == 60
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for chunk_bytes, rows in ((1, 1), (7 * per_query, 7)):
        monkeypatch.setattr(kpconv_blas, "CHUNK_BYTES", chunk_bytes)
        assert kpconv_blas._rows_per_chunk(60, 10, 15, 6, itemsize) == rows
        got, again = run("warp", *case), run("warp", *case)
        for a, b, r, x in zip(got, whole, ref, again):
            assert float(r.abs().max()) > 0
            assert_rel_close(a, b, rel=tol)
            assert_rel_close(a, r, rel=max(tol, 1e-10))
            assert torch.equal(a, x)
    fr = f.clone().requires_grad_(True)
    (gf,) = torch.autograd.grad(ops.kpconv(q, sp, idx, fr, kp, w, sigma, backend="warp").sum(), fr)
    (gf_ref,) = torch.autograd.grad(ops.kpconv(q, sp, idx, fr, kp, w, sigma, backend="torch").sum(), fr)
    assert_rel_close(gf, gf_ref, rel=max(tol, 1e-10))


def test_warp_double_backward_raises(cpu_path):
    """Both CPU paths' backwards are not themselves differentiable: asking for a second derivative must
    raise, not silently drop the second-order term."""
    q, sp, idx, f, kp, w, sigma = make_case()
    f.requires_grad_(True)
    (gf,) = torch.autograd.grad(ops.kpconv(q, sp, idx, f, kp, w, sigma, backend="warp").square().sum(), f,
                                create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gf.sum().backward()
