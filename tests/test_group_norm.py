"""ops.group_norm: torch reference and Warp kernels against nn.functional.group_norm (float64), the fused
LeakyReLU, gradients (gradcheck of the Warp path), edge sizes and bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from miretr_fast import ops

BACKENDS = ["torch", "warp"]


@pytest.fixture
def warp_kernels(monkeypatch):
    """The Warp kernels on every device (on the CPU the binding takes the reference by default)."""
    from miretr_fast.bindings import group_norm as binding

    monkeypatch.setattr(binding, "KERNELS", True)
    return binding


def _want(x, w, b, g, eps, slope):
    y = torch.nn.functional.group_norm(x.T[None], g, w, b, eps)[0].T
    return y if slope is None else torch.nn.functional.leaky_relu(y, slope)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,c,g,slope", [(1000, 64, 32, None), (37, 128, 32, 0.1), (500, 96, 3, 0.2),
                                         (3000, 1024, 32, 0.1), (70, 8, 8, None), (2, 4, 1, 0.0)])
def test_group_norm_matches_functional(backend, n, c, g, slope, warp_kernels):
    gen = torch.Generator().manual_seed(n + c)
    x = torch.randn(n, c, generator=gen, dtype=torch.float64) * 3 + 5  # an offset: the shifted sums matter
    w, b = torch.randn(c, generator=gen, dtype=torch.float64), torch.randn(c, generator=gen, dtype=torch.float64)
    got = ops.group_norm(x, w, b, g, 1e-5, slope, backend=backend)
    assert got.shape == (n, c) and got.dtype == torch.float64 and got.is_contiguous()
    torch.testing.assert_close(got, _want(x, w, b, g, 1e-5, slope), rtol=1e-10, atol=1e-10)
    got32 = ops.group_norm(x.float(), w.float(), b.float(), g, 1e-5, slope, backend=backend)
    torch.testing.assert_close(got32.double(), _want(x, w, b, g, 1e-5, slope), rtol=1e-4, atol=2e-5)


def test_group_norm_statistics_chunks(warp_kernels, monkeypatch):
    # many chunks merged in order (a small per-thread budget), a partial last chunk, one row
    monkeypatch.setattr(warp_kernels, "ELEMENTS_PER_THREAD", 4)
    x = torch.randn(1003, 64, dtype=torch.float64) + 100.0
    stats = warp_kernels.statistics(x, 32, 1e-5)
    v = x.view(1003, 32, 2)
    torch.testing.assert_close(stats[:, 0], v.mean((0, 2)), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(stats[:, 1], (v.var((0, 2), unbiased=False) + 1e-5).rsqrt(), rtol=1e-9, atol=0)
    assert warp_kernels.chunk_rows(1003, 2) == 2  # 2 rows of 2 channels per chunk
    assert warp_kernels.chunk_rows(20_000, 2) == 5  # at most MAX_CHUNKS = 4096 chunks
    one = warp_kernels.statistics(torch.full((1, 4), 3.0, dtype=torch.float64), 2, 1e-5)
    assert one[:, 0].tolist() == [3.0, 3.0]


@pytest.mark.parametrize("slope", [None, 0.1])
def test_group_norm_gradcheck_warp(slope, warp_kernels):
    gen = torch.Generator().manual_seed(3)
    x = (torch.randn(9, 6, generator=gen, dtype=torch.float64) + 0.3).requires_grad_()
    w = torch.randn(6, generator=gen, dtype=torch.float64).requires_grad_()
    b = torch.randn(6, generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, w, b: ops.group_norm(x, w, b, 3, 1e-5, slope, backend="warp"),
                                    (x, w, b))
    y = ops.group_norm(x, w, b, 3, 1e-5, slope, backend="warp")
    want = ops.group_norm(x, w, b, 3, 1e-5, slope, backend="torch")
    g = torch.randn(9, 6, generator=gen, dtype=torch.float64)
    grads = torch.autograd.grad(y, (x, w, b), g)
    for got, ref in zip(grads, torch.autograd.grad(want, (x, w, b), g)):
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)
    with pytest.raises(RuntimeError, match="once_differentiable|twice"):
        gx, = torch.autograd.grad(ops.group_norm(x, w, b, 3, 1e-5, slope, backend="warp").square().sum(), x,
                                  create_graph=True)
        gx.sum().backward()


@pytest.mark.parametrize("backend", BACKENDS)
def test_group_norm_edge_sizes(backend, warp_kernels):
    w, b = torch.ones(4), torch.zeros(4)
    assert ops.group_norm(torch.zeros(0, 4), w, b, 2, backend=backend).shape == (0, 4)
    one = ops.group_norm(torch.randn(1, 4), w, b + 2.0, 4, backend=backend)  # one value per group: var 0
    torch.testing.assert_close(one, torch.full((1, 4), 2.0), rtol=0, atol=1e-4)  # torch: ~2e-5 off
    int_eps = ops.group_norm(torch.randn(5, 4, dtype=torch.float64), w.double(), b.double(), 2, 1, 0, backend=backend)
    assert int_eps.dtype == torch.float64


def test_group_norm_bad_input():
    x, w, b = torch.randn(5, 8), torch.ones(8), torch.zeros(8)
    with pytest.raises(ValueError, match="num_groups must be >= 1 and divide"):
        ops.group_norm(x, w, b, 3)
    with pytest.raises(ValueError, match="num_groups must be >= 1"):
        ops.group_norm(x, w, b, 0)
    with pytest.raises(TypeError, match="num_groups must be an int"):
        ops.group_norm(x, w, b, 2.0)
    with pytest.raises(ValueError, match="weight must have shape"):
        ops.group_norm(x, w[:4], b, 2)
    with pytest.raises(TypeError, match="bias must have dtype"):
        ops.group_norm(x, w, b.double(), 2)
    with pytest.raises(TypeError, match="x must be float32 or float64"):
        ops.group_norm(x.int(), w, b, 2)
    with pytest.raises(ValueError, match="x must have shape"):
        ops.group_norm(x[None], w, b, 2)
    with pytest.raises(ValueError, match="eps must be a finite number > 0"):
        ops.group_norm(x, w, b, 2, eps=0.0)
    with pytest.raises(ValueError, match="negative_slope must be finite"):
        ops.group_norm(x, w, b, 2, negative_slope=float("nan"))
    with pytest.raises(TypeError, match="negative_slope must be a real number"):
        ops.group_norm(x, w, b, 2, negative_slope="0.1")
    with pytest.raises(TypeError, match="x must be a torch.Tensor|x must be a tensor"):
        ops.group_norm(x.numpy(), w, b, 2)


@pytest.mark.cuda
@pytest.mark.parametrize("n,c", [(22_712, 64), (5000, 256), (600, 1024), (1, 32)])
def test_cuda_group_norm_matches_reference(n, c, warp_kernels):
    gen = torch.Generator().manual_seed(n)
    x = (torch.randn(n, c, generator=gen) * 2 + 1).cuda().requires_grad_()
    w, b = (torch.randn(c, generator=gen).cuda().requires_grad_() for _ in range(2))
    y = ops.group_norm(x, w, b, 32, 1e-5, 0.1, backend="warp")
    want = ops.group_norm(x, w, b, 32, 1e-5, 0.1, backend="torch")
    torch.testing.assert_close(y, want, rtol=1e-4, atol=1e-4)
    g = torch.randn(n, c, generator=gen).cuda()
    for got, ref in zip(torch.autograd.grad(y, (x, w, b), g), torch.autograd.grad(want, (x, w, b), g)):
        torch.testing.assert_close(got, ref, rtol=1e-3, atol=1e-3)


def _path_taken(x, w, b) -> str:
    """Which implementation the warp backend ran: the Warp kernels leave a GroupNormFunction node."""
    y = ops.group_norm(x, w, b, 2, 1e-5, 0.1, backend="warp")
    return "kernels" if y.grad_fn is not None and "GroupNormFunction" in type(y.grad_fn).__name__ else "reference"


@pytest.mark.parametrize("kernels", [False, None])
def test_group_norm_cpu_path_is_the_reference(kernels, monkeypatch):
    """The default (False) and the training-only mode (None) both take the reference on the CPU."""
    from miretr_fast.bindings import group_norm as binding

    assert binding.KERNELS is False
    monkeypatch.setattr(binding, "KERNELS", kernels)
    x, w, b = torch.randn(50, 4, requires_grad=True), torch.ones(4, requires_grad=True), torch.zeros(4)
    assert _path_taken(x, w, b) == "reference"
    monkeypatch.setattr(binding, "KERNELS", True)
    assert _path_taken(x, w, b) == "kernels"


@pytest.mark.cuda
def test_cuda_group_norm_training_mode_kernels_only_when_differentiated(monkeypatch):
    """KERNELS None: the Warp kernels when autograd will differentiate the call, the reference under no_grad
    or for inputs without grad; both give the same values."""
    from miretr_fast.bindings import group_norm as binding

    monkeypatch.setattr(binding, "KERNELS", None)
    x = torch.randn(3000, 64, device="cuda") * 2 + 1
    w, b = torch.randn(64, device="cuda"), torch.randn(64, device="cuda")
    wg = w.clone().requires_grad_()
    assert _path_taken(x, wg, b) == "kernels"
    assert _path_taken(x, w, b) == "reference"
    with torch.no_grad():
        y = ops.group_norm(x, wg, b, 2, 1e-5, 0.1, backend="warp")
    assert y.grad_fn is None
    torch.testing.assert_close(y, ops.group_norm(x, w, b, 2, 1e-5, 0.1, backend="torch"), rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------------------------------- row mask (valid)
@pytest.fixture(params=["torch", "warp-kernels"])
def masked_path(request, monkeypatch):
    """The two implementations of the masked call: the torch reference and the Warp kernels (forced on the CPU)."""
    from miretr_fast.bindings import group_norm as binding

    if request.param == "torch":
        return "torch"
    monkeypatch.setattr(binding, "MASKED_KERNELS", True)
    return "warp"


def _masked_case(n, c, seed, fraction=0.6):
    g = torch.Generator().manual_seed(seed)
    x = (torch.randn(n, c, generator=g, dtype=torch.float64) * 3 + 40).requires_grad_()  # an offset: shifts matter
    w = torch.randn(c, generator=g, dtype=torch.float64).requires_grad_()
    b = torch.randn(c, generator=g, dtype=torch.float64).requires_grad_()
    valid = torch.rand(n, generator=g) < fraction
    up = torch.randn(n, c, generator=g, dtype=torch.float64)
    return x, w, b, valid, up


@pytest.mark.parametrize("slope", [None, 0.1])
@pytest.mark.parametrize("n,c,groups", [(50, 16, 4), (1003, 64, 32), (300, 96, 3)])
def test_masked_group_norm_is_group_norm_of_the_valid_rows(masked_path, slope, n, c, groups):
    x, w, b, valid, up = _masked_case(n, c, n + c)
    got = ops.group_norm(x, w, b, groups, 1e-5, slope, valid=valid, backend=masked_path)
    assert got.shape == (n, c) and got.dtype == torch.float64 and got.is_contiguous()
    (got * up).sum().backward()  # the invalid rows' outputs (bias) carry gradient to bias only
    grads = [t.grad.clone() for t in (x, w, b)]
    for t in (x, w, b):
        t.grad = None
    want = ops.group_norm(x[valid], w, b, groups, 1e-5, slope, backend="torch")
    invalid_out = b.expand(int((~valid).sum()), c)
    if slope is not None:
        invalid_out = torch.nn.functional.leaky_relu(invalid_out, slope)
    ((want * up[valid]).sum() + (invalid_out * up[~valid]).sum()).backward()
    torch.testing.assert_close(got[valid], want, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got[~valid], invalid_out, rtol=0, atol=0)
    torch.testing.assert_close(grads[0][valid], x.grad[valid], rtol=1e-9, atol=1e-10)
    assert torch.equal(grads[0][~valid], torch.zeros_like(grads[0][~valid]))
    torch.testing.assert_close(grads[1], w.grad, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(grads[2], b.grad, rtol=1e-9, atol=1e-10)
    # independent float64 numpy statistics for the first group
    cg = c // groups
    xv = x.detach()[valid][:, :cg].numpy()
    ref = (xv - xv.mean()) / np.sqrt(xv.var() + 1e-5) * w.detach()[:cg].numpy() + b.detach()[:cg].numpy()
    if slope is not None:
        ref = np.where(ref >= 0, ref, slope * ref)
    np.testing.assert_allclose(got.detach()[valid][:, :cg].numpy(), ref, rtol=1e-10, atol=1e-12)


def test_masked_group_norm_ignores_what_invalid_rows_hold(masked_path):
    x = torch.randn(10, 8, dtype=torch.float64)
    valid = torch.arange(10) < 7
    w, b = torch.rand(8, dtype=torch.float64), torch.rand(8, dtype=torch.float64)
    poisoned = x.clone()
    poisoned[7:] = torch.tensor([float("nan"), float("inf"), -1e30, 0, 0, 0, 0, 0], dtype=torch.float64)
    poisoned[0, 0] = x[0, 0]
    a = ops.group_norm(x, w, b, 2, valid=valid, backend=masked_path)
    p = ops.group_norm(poisoned, w, b, 2, valid=valid, backend=masked_path)
    torch.testing.assert_close(a[:7], p[:7], rtol=1e-12, atol=1e-12)
    assert torch.equal(p[7:], b.expand(3, 8))
    # an invalid first row (the kernels' chunk shift must come from a valid one) and no valid row at all
    first_invalid = torch.arange(10) >= 3
    head_poisoned = x.clone()
    head_poisoned[:3] = float("nan")
    torch.testing.assert_close(ops.group_norm(head_poisoned, w, b, 2, valid=first_invalid, backend=masked_path)[3:],
                               ops.group_norm(x[3:], w, b, 2, backend="torch"), rtol=1e-10, atol=1e-10)
    none = ops.group_norm(poisoned, w, b, 2, 1e-5, 0.1, valid=torch.zeros(10, dtype=torch.bool), backend=masked_path)
    assert torch.equal(none, torch.nn.functional.leaky_relu(b, 0.1).expand(10, 8))


def test_masked_group_norm_kernels_chunks_and_float32(monkeypatch):
    """Many statistics chunks, some without a valid row, merged in order; float32 against float64."""
    from miretr_fast.bindings import group_norm as binding

    monkeypatch.setattr(binding, "MASKED_KERNELS", True)
    monkeypatch.setattr(binding, "ELEMENTS_PER_THREAD", 4)
    x, w, b, valid, up = _masked_case(1003, 64, 5)
    valid[100:300] = False  # whole chunks of 2 rows without a valid row
    stats = binding.statistics(x.detach(), 32, 1e-5, valid)
    v = x.detach()[valid].view(-1, 32, 2)
    torch.testing.assert_close(stats[:, 0], v.mean((0, 2)), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(stats[:, 1], (v.var((0, 2), unbiased=False) + 1e-5).rsqrt(), rtol=1e-9, atol=0)
    assert stats[:, 2].tolist() == [float(v.shape[0] * 2)] * 32
    want = ops.group_norm(x, w, b, 32, 1e-5, 0.1, valid=valid, backend="torch")
    got32 = ops.group_norm(x.detach().float(), w.detach().float(), b.detach().float(), 32, 1e-5, 0.1,
                           valid=valid, backend="warp")
    torch.testing.assert_close(got32.double(), want.detach(), rtol=1e-4, atol=1e-4)


def test_masked_group_norm_gradcheck_kernels(monkeypatch):
    from miretr_fast.bindings import group_norm as binding

    monkeypatch.setattr(binding, "MASKED_KERNELS", True)
    gen = torch.Generator().manual_seed(4)
    x = (torch.randn(12, 6, generator=gen, dtype=torch.float64) + 0.3).requires_grad_()
    w = torch.randn(6, generator=gen, dtype=torch.float64).requires_grad_()
    b = torch.randn(6, generator=gen, dtype=torch.float64).requires_grad_()
    valid = torch.tensor([1, 0, 1, 1, 0, 1, 1, 1, 0, 1, 1, 0], dtype=torch.bool)
    assert torch.autograd.gradcheck(
        lambda x, w, b: ops.group_norm(x, w, b, 3, 1e-5, 0.1, valid=valid, backend="warp"), (x, w, b))


def test_masked_group_norm_path_and_bad_mask(monkeypatch):
    """Masked calls take the kernels on CUDA only by default (MASKED_KERNELS None); a bad mask is refused."""
    from miretr_fast.bindings import group_norm as binding

    assert binding.MASKED_KERNELS is None
    x, w, b = torch.randn(6, 4, requires_grad=True), torch.ones(4, requires_grad=True), torch.zeros(4)
    valid = torch.ones(6, dtype=torch.bool)
    node = lambda: type(ops.group_norm(x, w, b, 2, valid=valid, backend="warp").grad_fn).__name__  # noqa: E731
    assert "GroupNormFunction" not in node()
    monkeypatch.setattr(binding, "MASKED_KERNELS", True)
    assert "GroupNormFunction" in node()
    with pytest.raises(TypeError, match="valid must be a bool tensor"):
        ops.group_norm(x, w, b, 2, valid=valid.float())
    with pytest.raises(ValueError, match=r"valid must have shape \(6,\)"):
        ops.group_norm(x, w, b, 2, valid=valid[:5])
    with pytest.raises(TypeError, match="valid must be a torch.Tensor"):
        ops.group_norm(x, w, b, 2, valid=[True] * 6)
    with pytest.raises(ValueError, match="divide"):
        ops.group_norm(x, w, b, 3, valid=valid)


@pytest.mark.cuda
@pytest.mark.parametrize("n,c,fraction", [(22_712, 64, 0.9), (5000, 256, 0.95), (700, 1024, 0.9), (64, 32, 0.0)])
def test_cuda_masked_group_norm_kernels_match_reference(n, c, fraction):
    """The default CUDA path of a masked call (the kernels) against the reference's masked form."""
    gen = torch.Generator().manual_seed(n)
    x = (torch.randn(n, c, generator=gen) * 2 + 1).cuda().requires_grad_()
    w, b = (torch.randn(c, generator=gen).cuda().requires_grad_() for _ in range(2))
    valid = (torch.rand(n, generator=gen) < fraction).cuda()
    y = ops.group_norm(x, w, b, 32, 1e-5, 0.1, valid=valid, backend="warp")
    assert "GroupNormFunction" in type(y.grad_fn).__name__
    want = ops.group_norm(x, w, b, 32, 1e-5, 0.1, valid=valid, backend="torch")
    torch.testing.assert_close(y, want, rtol=1e-4, atol=1e-4)
    g = torch.randn(n, c, generator=gen).cuda()
    for got, ref in zip(torch.autograd.grad(y, (x, w, b), g), torch.autograd.grad(want, (x, w, b), g)):
        torch.testing.assert_close(got, ref, rtol=1e-3, atol=1e-3 * max(1.0, float(ref.abs().max())))
