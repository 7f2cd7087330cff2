"""masked_local_attention: torch reference vs Warp vs SDPA on gathered tensors; N = 2k/5k/20k superpoints,
K = 16/32, H = 4, D = 64, with and without rel + mask, forward and forward+backward, with peak memory."""
import math

import pytest
import torch
import torch.nn.functional as F

from bench.harness import QUICK, device_params, measure
from miretr_fast import ops
from miretr_fast.reference.attention import keep_slots

H, D = 4, 64
SIZES = [(2_000, True), (5_000, False), (20_000, False)]  # (N, runs on CPU)
if QUICK:
    SIZES = [(2_000, True), (20_000, False)]


def inputs(n: int, kk: int, geometric: bool, device: str, grad: bool):
    """A scene of n superpoints: random features, kNN-like neighbour lists (self first, ~3% padding)."""
    g = torch.Generator().manual_seed(n + kk)
    q, k, v = (torch.randn(n, H, D, generator=g) for _ in range(3))
    nbr = torch.randint(0, n, (n, kk), generator=g)
    nbr[:, 0] = torch.arange(n)
    nbr[torch.rand(n, kk, generator=g) < 0.03] = n
    rel = torch.randn(n, kk, H, D, generator=g) if geometric else None
    mask = (torch.rand(n, kk, generator=g) > 0.3) if geometric else None
    out = [q, k, v, nbr, rel, mask]
    out = [t.to(device) if t is not None else None for t in out]
    for t in out[:3] + [out[4]]:
        if t is not None and grad:
            t.requires_grad_()
    return out


def sdpa_attention(q, k, v, nbr, rel, mask):
    """The SDPA peer: gather keys/values (and add rel), then one-query attention per row with an attn_mask."""
    m = k.shape[0]
    keep = keep_slots(nbr, m, mask)
    keep = keep | ~keep.any(1, keepdim=True)
    idx = nbr.clamp(max=m - 1)
    kg, vg = k[idx], v[idx]  # (N, K, H, D)
    if rel is not None:
        kg = kg + rel
    out = F.scaled_dot_product_attention(q[:, :, None, :], kg.transpose(1, 2), vg.transpose(1, 2),
                                         attn_mask=keep[:, None, None, :], scale=1.0 / math.sqrt(q.shape[-1]))
    return out[:, :, 0, :]


def runner(backend, q, k, v, nbr, rel, mask, backward):
    leaves = [t for t in (q, k, v, rel) if t is not None and t.requires_grad]
    grad = torch.randn(q.shape, generator=torch.Generator().manual_seed(0)).to(q.device) if backward else None

    def run():
        if backend == "sdpa":
            out = sdpa_attention(q, k, v, nbr, rel, mask)
        else:
            out = ops.masked_local_attention(q, k, v, nbr, rel, None, mask, backend=backend)
        if backward:
            for t in leaves:
                t.grad = None
            out.backward(grad)
        return out

    return run


@pytest.mark.parametrize("backend", ["torch", "warp", "sdpa"])
@pytest.mark.parametrize("mode", ["forward", "forward+backward"])
@pytest.mark.parametrize("geometric", [False, True], ids=["plain", "rel+mask"])
@pytest.mark.parametrize("kk", [16, 32])
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"N={s[0]}")
@pytest.mark.parametrize("device", device_params())
def test_masked_local_attention(benchmark, device, size, kk, geometric, mode, backend):
    n, cpu_ok = size
    if device == "cpu" and not cpu_ok:
        pytest.skip("too large for a CPU benchmark")
    backward = mode != "forward"
    args = inputs(n, kk, geometric, device, backward)
    case = f"N={n:,} K={kk} {'rel+mask' if geometric else 'plain'} {mode}"
    measure(benchmark, runner(backend, *args, backward), op="masked_local_attention", case=case, backend=backend,
            device=device)
