"""The torch helpers of the model and the reference ops: gather_rows and uniform_keys."""
from __future__ import annotations

import pytest
import torch

from miretr_fast.reference.gather import gather_rows
from miretr_fast.reference.random_keys import uniform_keys

@pytest.mark.parametrize("table_shape", [(7, 5), (7, 2, 3)])
def test_gather_rows_matches_indexing_values_and_gradients(table_shape):
    g = torch.Generator().manual_seed(0)
    table = torch.randn(*table_shape, generator=g, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, table_shape[0], (4, 6), generator=g)
    index[:, -2:] = table_shape[0] - 1  # many duplicates of one row, as padding slots make
    weights = torch.randn(4, 6, *table_shape[1:], generator=g, dtype=torch.float64)
    got = gather_rows(table, index)
    want = table[index]
    assert got.shape == want.shape and torch.equal(got, want)
    (grad_got,) = torch.autograd.grad((got * weights).sum(), table)
    (grad_want,) = torch.autograd.grad((want * weights).sum(), table)
    torch.testing.assert_close(grad_got, grad_want, rtol=1e-12, atol=1e-12)


def test_gather_rows_empty_index():
    table = torch.randn(3, 4)
    assert gather_rows(table, torch.zeros((0, 5), dtype=torch.int64)).shape == (0, 5, 4)


def test_uniform_keys_reproducible_uniform_and_advancing():
    a = uniform_keys((64, 500), torch.Generator().manual_seed(3), "cpu")
    b = uniform_keys((64, 500), torch.Generator().manual_seed(3), "cpu")
    assert a.dtype == torch.float32 and a.shape == (64, 500) and torch.equal(a, b)
    assert float(a.min()) >= 0.0 and float(a.max()) < 1.0
    hist = torch.histc(a, 10, 0.0, 1.0) / a.numel()
    assert float((hist - 0.1).abs().max()) < 0.01  # 32k keys: a bin is within 1 % of a tenth
    flat = a.flatten()
    assert abs(float(torch.corrcoef(torch.stack([flat[:-1], flat[1:]]))[0, 1])) < 0.02  # neighbours unrelated
    g = torch.Generator().manual_seed(3)
    first, second = uniform_keys((10,), g, "cpu"), uniform_keys((10,), g, "cpu")
    assert not torch.equal(first, second)  # the generator advanced
    assert not torch.equal(uniform_keys((10,), torch.Generator().manual_seed(4), "cpu"), first)


@pytest.mark.cuda
def test_uniform_keys_same_on_cuda():
    a = uniform_keys((33, 77), torch.Generator().manual_seed(9), "cpu")
    b = uniform_keys((33, 77), torch.Generator().manual_seed(9), "cuda")
    assert b.device.type == "cuda" and torch.equal(a, b.cpu())
