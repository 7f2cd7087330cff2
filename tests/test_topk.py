"""miretr_fast.reference.topk: the sort-based top-k equals torch.topk (values; indices where values differ)."""
import pytest
import torch

from miretr_fast.reference import topk as tk


def _distinct(shape, seed):
    """Distinct float32 values (a shuffled range, exact below 2^24) in random order."""
    n = torch.Size(shape).numel()
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed)).float().sub(n / 2).reshape(shape)


@pytest.mark.parametrize("shape,k,dim", [((150_000,), 256, 0), ((256, 2048), 128, 1), ((64, 300), 300, 1),
                                         ((40, 17), 5, 0), ((8, 0), 0, 1)])
def test_sorted_topk_matches_torch_topk(shape, k, dim):
    x = _distinct(shape, k)
    values, indices = tk.sorted_topk(x, k, dim)
    ref_values, ref_indices = torch.topk(x, k, dim=dim)
    assert torch.equal(values, ref_values)
    assert torch.equal(indices, ref_indices)  # distinct values: one right answer
    assert indices.dtype == torch.int64


def test_sorted_topk_ties_take_the_lower_index_first():
    x = torch.tensor([[1.0, 3.0, 3.0, -1.0, 3.0, -1.0]])
    values, indices = tk.sorted_topk(x, 4, 1)
    assert values.tolist() == [[3.0, 3.0, 3.0, 1.0]]
    assert indices.tolist() == [[1, 2, 4, 0]]
    values, indices = tk.sorted_topk(x, 6, 1)
    assert indices.tolist() == [[1, 2, 4, 0, 3, 5]]


def test_topk_keeps_torch_topk_on_cpu(monkeypatch):
    calls = []
    monkeypatch.setattr(tk, "sorted_topk", lambda *a: calls.append(a))
    x = torch.randn(10, 20)
    values, _ = tk.topk(x, 3, 1)
    assert not calls and torch.equal(values, torch.topk(x, 3, dim=1).values)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("shape,k,dim", [((150_000,), 256, 0), ((256, 2048), 128, 1), ((256, 1024), 256, 1)])
def test_topk_on_cuda_matches_torch_topk(shape, k, dim):
    x = _distinct(shape, k).cuda()
    values, indices = tk.topk(x, k, dim)
    ref_values, ref_indices = torch.topk(x, k, dim=dim)
    assert torch.equal(values, ref_values)
    assert torch.equal(indices, ref_indices)
