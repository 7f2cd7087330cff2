"""log_sinkhorn: torch reference vs Warp, B = 16/128/512 matrices of (S+1) x (S+1), S = 64/128/256, 100
iterations, forward and forward+backward, with peak memory. CPU runs only the small cases. ``warp`` is the
default: on CUDA the "auto" kernel selection (the staged kernels for lines up to 320, else shift-smem +
sliced), on the CPU the scaling form of ``bindings.sinkhorn_scaled``, beside ``warp-kernels`` (the Warp kernels
on the CPU, ``bindings.sinkhorn.CPU_SCALED = False``); on CUDA every family of ``bindings.sinkhorn.FAMILIES``
runs too, as backend ``warp-<family>``, for A/B (bench/sweep_sinkhorn.py prints them all as one table)."""
import contextlib

import pytest
import torch

from bench.harness import QUICK, device_params, measure, warp_kernels_on_cpu
from miretr_fast import ops
from miretr_fast.bindings import sinkhorn as bind

ITERS = 100
CASES = [(16, 64, True), (16, 128, True), (16, 256, True), (128, 64, False), (128, 128, False),
         (128, 256, False), (512, 64, False), (512, 128, False), (512, 256, False)]  # (B, S, runs on CPU)
if QUICK:
    CASES = [(16, 64, True), (128, 256, False)]


def inputs(b: int, s: int, device: str, grad: bool):
    """Matching scores <f_ref, f_src> / sqrt(256) of unit-norm-ish features (MIRETR's scale), ~10% padding."""
    g = torch.Generator().manual_seed(b * 1000 + s)
    scores = (torch.randn(b, s, s, generator=g) * 0.5).to(device)
    row_mask = (torch.rand(b, s, generator=g) > 0.1).to(device)
    col_mask = (torch.rand(b, s, generator=g) > 0.1).to(device)
    alpha = torch.tensor(1.0, device=device)
    if grad:
        scores.requires_grad_()
        alpha.requires_grad_()
    weight = torch.randn(b, s + 1, s + 1, generator=g).to(device) if grad else None
    return scores, alpha, row_mask, col_mask, weight


def _params():
    out = []
    for b, s, cpu_ok in CASES:
        for device in device_params(cpu_ok):
            extra = tuple(f"warp-{f}" for f in bind.FAMILIES) if device == "cuda" else ("warp-kernels",)
            for backend in ("torch", "warp") + extra:
                out.append(pytest.param(backend, b, s, device, id=f"{backend}-B{b}-S{s}-{device}"))
    return out


@contextlib.contextmanager
def kernel_family(backend: str):
    """``warp-<family>``: the warp backend with that kernel family (bindings.sinkhorn.FAMILY);
    ``warp-kernels``: the warp backend's kernels on the CPU instead of the scaling form."""
    old = bind.FAMILY
    if backend.startswith("warp-") and backend != "warp-kernels":
        bind.FAMILY = backend[len("warp-"):]
    try:
        with warp_kernels_on_cpu(backend == "warp-kernels"):
            yield "warp" if backend.startswith("warp") else backend
    finally:
        bind.FAMILY = old


@pytest.mark.parametrize("backend, b, s, device", _params())
def test_log_sinkhorn_forward(benchmark, backend, b, s, device):
    scores, alpha, rm, cm, _ = inputs(b, s, device, grad=False)

    with kernel_family(backend) as op_backend:
        def fn():
            with torch.no_grad():
                return ops.log_sinkhorn(scores, alpha, ITERS, rm, cm, backend=op_backend)

        measure(benchmark, fn, op="log_sinkhorn", case=f"fwd B={b} {s + 1}x{s + 1} it={ITERS}",
                backend=backend, device=device)


@pytest.mark.parametrize("backend, b, s, device", _params())
def test_log_sinkhorn_forward_backward(benchmark, backend, b, s, device):
    scores, alpha, rm, cm, weight = inputs(b, s, device, grad=True)
    valid = None

    with kernel_family(backend) as op_backend:
        def fn():
            nonlocal valid
            out = ops.log_sinkhorn(scores, alpha, ITERS, rm, cm, backend=op_backend)
            if valid is None:
                valid = out.detach() > -1e4
            return torch.autograd.grad((out * weight * valid).sum(), [scores, alpha])

        measure(benchmark, fn, op="log_sinkhorn", case=f"fwd+bwd B={b} {s + 1}x{s + 1} it={ITERS}",
                backend=backend, device=device)
