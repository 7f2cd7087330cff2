"""The warp backend's max_pool kernels (bindings.max_pool, forced onto the CPU): forward vs a numpy oracle,
gradients vs the torch reference's autograd, ties, padding, empty shapes, determinism, the CPU default, and on
CUDA the kernels vs the reference at bin-like shapes (also inside a CUDA graph)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from miretr_fast import ops
from miretr_fast.bindings import max_pool as binding
from miretr_fast.reference.kpconv import max_pool as reference


@pytest.fixture
def kernels(monkeypatch):
    """Run the Warp kernels on CPU tensors (the default there is the reference)."""
    monkeypatch.setattr(binding, "KERNELS", True)


def oracle(f: torch.Tensor, idx: torch.Tensor) -> np.ndarray:
    """(M, C) float64: per query and channel the max over its slots, a padding slot (index S) reading 0."""
    f = f.detach().double().numpy()
    s, c = f.shape
    out = np.zeros((idx.shape[0], c))
    for m, row in enumerate(idx.numpy()):
        if len(row):
            out[m] = np.max([f[i] if i < s else np.zeros(c) for i in row], axis=0)
    return out


def random_case(m=40, h=7, s=30, c=6, dtype=torch.float64, seed=0):
    """Features with negative values; indices with padding slots, duplicates and two rows of only padding."""
    g = torch.Generator().manual_seed(seed)
    f = torch.randn((s, c), generator=g, dtype=dtype) - 0.5
    idx = torch.randint(0, s + 1, (m, h), generator=g)
    idx[1] = s
    idx[m // 2] = s
    idx[0] = torch.arange(h) % s  # no padding: the max may be negative
    return f, idx


def pool(f, idx):
    return ops.max_pool(f, idx, backend="warp")


def grads(fn, f, idx, grad_out):
    x = f.clone().requires_grad_(True)
    out = fn(x, idx)
    (gx,) = torch.autograd.grad(out, x, grad_out)
    return out, gx


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_matches_numpy(kernels, dtype):
    f, idx = random_case(dtype=dtype)
    out = pool(f, idx)
    assert out.dtype == dtype and out.shape == (40, 6)
    np.testing.assert_array_equal(out.double().numpy(), oracle(f, idx))  # a max is exact
    assert torch.all(out[1] == 0) and torch.all(out[20] == 0)
    assert bool((out[0] < 0).any())
    with torch.no_grad():  # no argmax kept: same values
        torch.testing.assert_close(pool(f, idx), out, rtol=0, atol=0)


@pytest.mark.parametrize("m,h,s", [(0, 5, 8), (6, 0, 8), (6, 4, 0), (0, 0, 0)])
def test_empty_shapes(kernels, m, h, s):
    f = torch.randn((s, 3), dtype=torch.float64).requires_grad_(True)
    idx = torch.full((m, h), s, dtype=torch.int64) if s == 0 else torch.randint(0, s + 1, (m, h))
    out = pool(f, idx)
    assert out.shape == (m, 3)
    assert torch.all(out == 0)
    (g,) = torch.autograd.grad(out, f, torch.ones_like(out))
    assert g.shape == (s, 3) and torch.all(g == 0)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-6)])
def test_gradients_match_reference(kernels, dtype, tol):
    f, idx = random_case(m=60, h=9, s=25, c=5, dtype=dtype, seed=3)  # many duplicate slots per row
    grad_out = torch.randn((60, 5), dtype=dtype)
    out, g = grads(pool, f, idx, grad_out)
    ref_out, ref_g = grads(reference, f, idx, grad_out)
    assert type(out.grad_fn).__name__ == "MaxPoolFunctionBackward"
    torch.testing.assert_close(out, ref_out, rtol=0, atol=0)
    torch.testing.assert_close(g, ref_g, rtol=tol, atol=tol)


def test_gradcheck(kernels):
    f, idx = random_case(m=8, h=4, s=6, c=3, seed=5)
    x = f.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: pool(t, idx), (x,))


def test_ties_go_to_the_first_slot(kernels):
    f = torch.tensor([[1.0, -2.0], [1.0, -2.0], [0.5, 0.0]], dtype=torch.float64)
    # query 0: supports 1 and 0 tie -> support 1 (first slot); query 1: 0 before 1 -> support 0;
    # query 2: support 2's zero (channel 1) ties the padding's zero and comes first -> support 2;
    # query 3: the padding's zero comes first -> no gradient in channel 1
    idx = torch.tensor([[1, 0, 1], [0, 1, 3], [2, 3, 0], [3, 2, 2]])
    grad_out = torch.tensor([[1.0, 10.0], [100.0, 1000.0], [1e4, 1e5], [1e6, 1e7]], dtype=torch.float64)
    out, g = grads(pool, f, idx, grad_out)
    torch.testing.assert_close(out, torch.tensor([[1.0, -2.0], [1.0, 0.0], [1.0, 0.0], [0.5, 0.0]],
                                                 dtype=torch.float64))
    expected = torch.tensor([[100.0 + 1e4, 0.0], [1.0, 10.0], [1e6, 1e5]], dtype=torch.float64)
    torch.testing.assert_close(g, expected, rtol=0, atol=0)
    # each output's gradient lands on exactly one entry (none for a padding argmax)
    assert g.sum() == grad_out.sum() - 1000.0 - 1e7


def test_padding_argmax_gives_no_gradient(kernels):
    f = -torch.rand((5, 4), dtype=torch.float64) - 0.1  # all negative: any padding slot wins
    idx = torch.tensor([[0, 1, 5], [5, 2, 3], [4, 4, 4]])
    out, g = grads(pool, f, idx, torch.ones((3, 4), dtype=torch.float64))
    assert torch.all(out[:2] == 0)
    expected = torch.zeros_like(f)
    expected[4] = 1.0  # query 2 names support 4 three times: counted once
    torch.testing.assert_close(g, expected, rtol=0, atol=0)


def test_repeat_calls_are_bitwise_identical(kernels):
    f, idx = random_case(m=200, h=12, s=50, c=8, dtype=torch.float32, seed=7)
    grad_out = torch.randn((200, 8))
    first = grads(pool, f, idx, grad_out)[1]
    for _ in range(2):
        assert torch.equal(grads(pool, f, idx, grad_out)[1], first)


def test_default_takes_the_reference_on_the_cpu(monkeypatch):
    f, idx = random_case()
    x = f.clone().requires_grad_(True)
    monkeypatch.setattr(binding, "KERNELS", None)
    assert type(pool(x, idx).grad_fn).__name__ == "MaxBackward0"
    monkeypatch.setattr(binding, "KERNELS", False)
    assert type(pool(x, idx).grad_fn).__name__ == "MaxBackward0"
    monkeypatch.setattr(binding, "KERNELS", True)
    assert type(pool(x, idx).grad_fn).__name__ == "MaxPoolFunctionBackward"


def bin_like_case(device):
    """M = 6000 queries of H = 40 slots (mostly padding past slot 30) into S = 24000 supports of C = 128
    (float32); the features are distinct and nonzero (randn would tie at some maxima, where torch's CUDA max
    may pick either)."""
    g = torch.Generator().manual_seed(11)
    m, h, s, c = 6000, 40, 24000, 128
    f = ((torch.randperm(s * c, generator=g).double() + 0.5) / 1e6 - 1.0).float().view(s, c)
    idx = torch.randint(0, s, (m, h), generator=g)
    idx[:, 30:] = torch.where(torch.rand((m, 10), generator=g) < 0.9, s, idx[:, 30:])
    idx[:50] = s
    grad_out = torch.randn((m, c), generator=g)
    return f.to(device), idx.to(device), grad_out.to(device)


@pytest.mark.cuda
def test_cuda_matches_reference_at_bin_shapes():
    f, idx, grad_out = bin_like_case("cuda")
    out, g = grads(pool, f, idx, grad_out)  # KERNELS = None: the kernels on CUDA
    assert type(out.grad_fn).__name__ == "MaxPoolFunctionBackward"
    ref_out, ref_g = grads(reference, f, idx, grad_out)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=0)
    torch.testing.assert_close(g, ref_g, rtol=1e-5, atol=1e-5)
    assert torch.equal(grads(pool, f, idx, grad_out)[1], g)


@pytest.mark.cuda
def test_cuda_graph_capture():
    """Forward and backward record into one CUDA graph (no host synchronisation) and replay to the eager
    result."""
    f, idx, grad_out = bin_like_case("cuda")
    x = f.clone().requires_grad_(True)
    eager = grads(pool, f, idx, grad_out)
    ops.prepare_graph_capture(x.device)
    graph = torch.cuda.CUDAGraph()
    with ops.trusted_inputs():
        torch.cuda.synchronize()
        with torch.cuda.graph(graph):
            out = pool(x, idx)
            (gx,) = torch.autograd.grad(out, x, grad_out)
    graph.replay()
    torch.cuda.synchronize()
    assert torch.equal(out, eager[0]) and torch.equal(gx, eager[1])
