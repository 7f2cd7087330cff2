"""ops.mutual_topk: a float64 numpy brute force, torch vs warp parity (CPU, CUDA when present), ties, bad input."""
import math

import numpy as np
import pytest
import torch

from miretr_fast import ops

BACKENDS = ["torch", "warp"]


@pytest.fixture(autouse=True)
def warp_runs_the_kernels(monkeypatch):
    """backend="warp" runs the Warp kernels on every device (by default on CUDA only, the CPU taking the
    reference: bindings.matching.KERNEL_DEVICES)."""
    from miretr_fast.bindings import matching

    monkeypatch.setattr(matching, "KERNEL_DEVICES", {"cpu", "cuda"})


def brute_force(la: np.ndarray, rm: np.ndarray, cm: np.ndarray, k: int, threshold: float) -> np.ndarray:
    """(P, A, B) bool by definition: ranks among the valid entries of the row / column (distinct values)."""
    p, a1, b1 = la.shape
    a, b = a1 - 1, b1 - 1
    out = np.zeros((p, a, b), dtype=bool)
    for i in range(p):
        for r in range(a):
            for c in range(b):
                if not (rm[i, r] and cm[i, c]) or not math.exp(la[i, r, c]) > threshold:
                    continue
                v = la[i, r, c]
                row_rank = sum(1 for cc in range(b) if cm[i, cc] and la[i, r, cc] > v)
                col_rank = sum(1 for rr in range(a) if rm[i, rr] and la[i, rr, c] > v)
                out[i, r, c] = row_rank < k and col_rank < k
    return out


def random_case(p, a, b, seed, dtype=torch.float32, valid=0.8):
    g = torch.Generator().manual_seed(seed)
    n = p * (a + 1) * (b + 1)
    # distinct values (a shuffled range, scaled): one right answer, no ties
    la = (torch.randperm(n, generator=g).to(torch.float64) / n * 12.0 - 10.0).reshape(p, a + 1, b + 1).to(dtype)
    rm = torch.rand((p, a), generator=g) < valid
    cm = torch.rand((p, b), generator=g) < valid
    return la, rm, cm


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("p,a,b,k,threshold", [(3, 9, 7, 3, 0.05), (2, 12, 12, 1, 0.0), (4, 6, 11, 5, 0.01),
                                               (1, 4, 3, 10, -1.0), (2, 1, 8, 3, 0.001)])
def test_matches_the_brute_force(backend, p, a, b, k, threshold):
    la, rm, cm = random_case(p, a, b, seed=p * 100 + a + k)
    want = brute_force(la.double().numpy(), rm.numpy(), cm.numpy(), k, threshold)
    got = ops.mutual_topk(la, rm, cm, k, threshold, backend=backend)
    assert got.dtype == torch.bool and got.shape == (p, a, b)
    assert np.array_equal(got.numpy(), want)
    assert want.any() or threshold > 0  # the case selects something


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", [1, 3])
def test_backends_agree_at_candidate_scale(dtype, k):
    la, rm, cm = random_case(16, 64, 48, seed=7 + k, dtype=dtype)
    la[:, :-1, :-1] = la[:, :-1, :-1] * 0.5  # keep a spread of probabilities around the threshold
    ref = ops.mutual_topk(la, rm, cm, k, 0.01, backend="torch")
    got = ops.mutual_topk(la, rm, cm, k, 0.01, backend="warp")
    assert torch.equal(got, ref) and int(ref.sum()) > 0


def test_threshold_is_on_the_match_probability():
    la = torch.full((1, 3, 3), -50.0)
    la[0, 0, 0], la[0, 1, 1] = math.log(0.5), math.log(0.04)
    ones = torch.ones((1, 2), dtype=torch.bool)
    for backend in BACKENDS:
        got = ops.mutual_topk(la, ones, ones, 1, 0.05, backend=backend)
        assert got[0].nonzero().tolist() == [[0, 0]]
        assert ops.mutual_topk(la, ones, ones, 1, 0.03, backend=backend)[0].nonzero().tolist() == [[0, 0], [1, 1]]


def test_warp_ranks_equal_values_by_lower_index():
    la = torch.zeros((1, 3, 5))  # every probability 1: all tied
    rm = torch.ones((1, 2), dtype=torch.bool)
    cm = torch.tensor([[False, True, True, True]])
    got = ops.mutual_topk(la, rm, cm, 2, 0.5, backend="warp")
    # rows keep columns 1, 2 (the first two valid); columns keep rows 0, 1
    assert got[0].nonzero().tolist() == [[0, 1], [0, 2], [1, 1], [1, 2]]


@pytest.mark.parametrize("backend", BACKENDS)
def test_masked_and_empty_inputs(backend):
    la, rm, cm = random_case(2, 5, 4, seed=3)
    none = torch.zeros_like(rm)
    assert not ops.mutual_topk(la, none, cm, backend=backend).any()
    assert ops.mutual_topk(la[:0], rm[:0], cm[:0], backend=backend).shape == (0, 5, 4)
    assert ops.mutual_topk(la[:, :1], rm[:, :0], cm, backend=backend).shape == (2, 0, 4)
    la[:, 2, :] = -math.inf  # a row of impossible matches
    assert not ops.mutual_topk(la, rm, cm, 3, 0.0, backend=backend)[:, 2].any()


def test_bad_input():
    la, rm, cm = random_case(2, 5, 4, seed=1)
    with pytest.raises(TypeError, match="float32 or float64"):
        ops.mutual_topk(la.long(), rm, cm)
    with pytest.raises(ValueError, match="ref_masks"):
        ops.mutual_topk(la, rm[:, :3], cm)
    with pytest.raises(TypeError, match="bool"):
        ops.mutual_topk(la, rm.int(), cm)
    with pytest.raises(ValueError, match="k must be >= 1"):
        ops.mutual_topk(la, rm, cm, k=0)
    with pytest.raises(ValueError, match="threshold must be finite"):
        ops.mutual_topk(la, rm, cm, threshold=math.nan)
    with pytest.raises(TypeError, match="threshold"):
        ops.mutual_topk(la, rm, cm, threshold="0.1")
    bad = la.clone()
    bad[0, 1, 1] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        ops.mutual_topk(bad, rm, cm)
    with pytest.raises(ValueError, match="shape"):
        ops.mutual_topk(la[0], rm, cm)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("k", [1, 3])
def test_cuda_parity(k):
    la, rm, cm = random_case(64, 256, 256, seed=11 + k)
    la, rm, cm = la.cuda(), rm.cuda(), cm.cuda()
    ref = ops.mutual_topk(la, rm, cm, k, 0.001, backend="torch")
    got = ops.mutual_topk(la, rm, cm, k, 0.001, backend="warp")
    cpu = ops.mutual_topk(la.cpu(), rm.cpu(), cm.cpu(), k, 0.001, backend="torch")  # (the GPU machine's Warp
    assert torch.equal(got, ref) and torch.equal(got.cpu(), cpu) and int(ref.sum()) > 0  # has no CPU compiler)


def test_the_default_warp_path_takes_the_reference_where_the_kernels_lose(monkeypatch):
    from miretr_fast.bindings import matching

    monkeypatch.setattr(matching, "KERNEL_DEVICES", {"cuda"})  # the default: CPU tensors take the reference
    calls = []
    monkeypatch.setattr(matching.kern, "line_topk", None)  # a kernel launch would fail
    monkeypatch.setattr(matching.reference, "mutual_topk", lambda *a: calls.append(a) or "reference")
    la, rm, cm = random_case(1, 3, 3, seed=2)
    assert ops.mutual_topk(la, rm, cm, backend="warp") == "reference" and len(calls) == 1
