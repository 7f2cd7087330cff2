"""ops.group_norm: torch reference and Warp kernels against nn.functional.group_norm (float64), the fused
LeakyReLU, gradients (gradcheck of the Warp path), edge sizes and bad input."""
from __future__ import annotations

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
    assert warp_kernels.chunk_rows(1003, 2) == 4  # 2 rows of 2 channels, but at most 256 chunks: 251 of 4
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
