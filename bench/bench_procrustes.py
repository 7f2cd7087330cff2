"""weighted_procrustes: 1k / 10k / 100k candidates of 30-256 correspondences, torch reference (batched
torch.linalg.svd) vs Warp, with a numpy loop (np.linalg.svd per candidate) as a peer at 1k; forward and
forward + backward."""
import contextlib

import numpy as np
import pytest
import torch

from bench.harness import DEVICES, QUICK, device_params, measure
from miretr_fast import ops

SIZES = [1_000, 10_000] if QUICK else [1_000, 10_000, 100_000]
HBM_BYTES_PER_S = 3.35e12  # H100 SXM HBM3
FP32_FLOPS_PER_S = 67e12  # H100 SXM fp32 (non-tensor)


def roofline_ms(nbytes: float, flops: float) -> float:
    """max(bytes / HBM bandwidth, flops / fp32 peak), in ms."""
    return max(nbytes / HBM_BYTES_PER_S, flops / FP32_FLOPS_PER_S) * 1e3


@contextlib.contextmanager
def legacy(on: bool):
    """Run the Warp bindings' previous kernels (backend label "warp-legacy") inside the block."""
    from miretr_fast.bindings import poses as bpo, procrustes as bpr  # noqa: PLC0415

    old = (bpr.LEGACY, bpo.LEGACY)
    bpr.LEGACY = bpo.LEGACY = on
    try:
        yield
    finally:
        bpr.LEGACY, bpo.LEGACY = old


def backend_call(backend: str, fn):
    """``fn(backend_name)`` wrapped so "warp-legacy" runs the legacy Warp kernels."""
    if backend == "warp-legacy":
        def call():
            with legacy(True):
                return fn("warp")
        return call
    return lambda: fn(backend)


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
            legacy_b = ["warp-legacy"] if dev == "cuda" else []
            for b in ["torch", "warp"] + legacy_b + (["numpy"] if c == 1_000 and dev == "cpu" else []):
                out.append((b, c, dev))
    return out


def _extra(src, c: int):
    moved = src.shape[0] * 28  # src, ref (12 B each) and weights (4 B) read once; outputs are negligible
    # ~40 flops per correspondence (shifted one-pass 4x4 moments), ~2,000 per candidate SVD + polish
    flops = src.shape[0] * 40 + c * 2000
    return {"bandwidth_bound_ms": moved / HBM_BYTES_PER_S * 1e3, "roofline_bound_ms": roofline_ms(moved, flops)}



@pytest.mark.parametrize("backend,c,device", _params())
def test_weighted_procrustes(benchmark, backend, c, device):
    src, ref, w, lengths = candidates(c, device)
    if backend == "numpy":
        fn = lambda: numpy_loop(src, ref, w, lengths)  # noqa: E731
    else:
        fn = backend_call(backend, lambda b: ops.weighted_procrustes(src, ref, w, lengths, backend=b))
    measure(benchmark, fn, op="weighted_procrustes", case=f"C={c:,}", backend=backend, device=device,
            **_extra(src, c))


@pytest.mark.parametrize("backend,c,device", [x for x in _params() if x[0] in ("torch", "warp")])
def test_weighted_procrustes_trusted(benchmark, backend, c, device):
    """Both backends inside ``ops.trusted_inputs()``, as the pipeline calls the op: no value checks, so no
    device-to-host read (the checked op above reads once on warp, four times on torch)."""
    src, ref, w, lengths = candidates(c, device)

    def fn():
        with ops.trusted_inputs():
            return ops.weighted_procrustes(src, ref, w, lengths, backend=backend)

    measure(benchmark, fn, op="weighted_procrustes (trusted inputs)", case=f"C={c:,}", backend=backend,
            device=device, **_extra(src, c))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("c", SIZES[:2])
@pytest.mark.parametrize("backend", ["torch", "warp", "warp-legacy"])
def test_weighted_procrustes_backward(benchmark, backend, c, device):
    if backend == "warp-legacy" and device != "cuda":
        pytest.skip("legacy kernels are compared on CUDA only")
    src, ref, w, lengths = candidates(c, device)
    src.requires_grad_()
    ref.requires_grad_()
    w.requires_grad_()

    def run(b):
        r, t = ops.weighted_procrustes(src, ref, w, lengths, backend=b)
        torch.autograd.grad(r.sum() + t.sum(), (src, ref, w))

    fn = backend_call(backend, run)
    measure(benchmark, fn, op="weighted_procrustes fwd+bwd", case=f"C={c:,}", backend=backend, device=device)
