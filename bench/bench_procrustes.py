"""weighted_procrustes: 1k / 10k / 100k candidates of 30-256 correspondences, torch reference (batched
torch.linalg.svd) vs Warp, with a numpy loop (np.linalg.svd per candidate) as a peer at 1k; forward and
forward + backward."""
import numpy as np
import pytest
import torch

from bench.harness import DEVICES, QUICK, device_params, measure
from miretr_fast import ops

SIZES = [1_000, 10_000] if QUICK else [1_000, 10_000, 100_000]
HBM_BYTES_PER_S = 3.35e12  # H100 SXM HBM3


def candidates(c: int, device: str, dtype=torch.float32):
    """c candidates with 30-256 noisy correspondences each: src, ref (P, 3), weights (P,), lengths (c,)."""
    g = torch.Generator().manual_seed(c)
    lengths = torch.randint(30, 257, (c,), generator=g)
    n = int(lengths.sum())
    src = torch.randn(n, 3, generator=g)
    ref = src + 0.01 * torch.randn(n, 3, generator=g) + 0.5
    w = torch.rand(n, generator=g)
    return [x.to(device=device, dtype=dtype) for x in (src, ref, w)] + [lengths.to(device)]


def numpy_loop(src, ref, w, lengths):
    """The authors' style: one np.linalg.svd per candidate in a Python loop."""
    src, ref, w = (x.cpu().double().numpy() for x in (src, ref, w))
    start, out = 0, []
    for n in lengths.tolist():
        x, y, ww = src[start:start + n], ref[start:start + n], w[start:start + n]
        start += n
        xm, ym = ww @ x / ww.sum(), ww @ y / ww.sum()
        u, _, vh = np.linalg.svd(((y - ym) * ww[:, None]).T @ (x - xm))
        r = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vh))]) @ vh
        out.append((r, ym - r @ xm))
    return out


def _params():
    out = []
    for c in SIZES:
        for dev in device_params(cpu_ok=c <= 10_000):
            for b in ["torch", "warp"] + (["numpy"] if c == 1_000 and dev == "cpu" else []):
                out.append((b, c, dev))
    return out


def _extra(src):
    moved = src.shape[0] * 28  # src, ref (12 B each) and weights (4 B) read once; outputs are negligible
    return {"bandwidth_bound_ms": moved / HBM_BYTES_PER_S * 1e3}


@pytest.mark.parametrize("backend,c,device", _params())
def test_weighted_procrustes(benchmark, backend, c, device):
    src, ref, w, lengths = candidates(c, device)
    if backend == "numpy":
        fn = lambda: numpy_loop(src, ref, w, lengths)  # noqa: E731
    else:
        fn = lambda: ops.weighted_procrustes(src, ref, w, lengths, backend=backend)  # noqa: E731
    measure(benchmark, fn, op="weighted_procrustes", case=f"C={c:,}", backend=backend, device=device,
            **_extra(src))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("c", SIZES[:2])
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_weighted_procrustes_backward(benchmark, backend, c, device):
    src, ref, w, lengths = candidates(c, device)
    src.requires_grad_()
    ref.requires_grad_()
    w.requires_grad_()

    def fn():
        r, t = ops.weighted_procrustes(src, ref, w, lengths, backend=backend)
        torch.autograd.grad(r.sum() + t.sum(), (src, ref, w))

    measure(benchmark, fn, op="weighted_procrustes fwd+bwd", case=f"C={c:,}", backend=backend, device=device)
