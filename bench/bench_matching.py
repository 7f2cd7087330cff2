"""mutual_topk: torch reference (two torch.topk) vs Warp (row / column top-k by insertion, then the mutual
test) on the register pipeline's shape: 256 candidates of 256 x 256 points, k = 3, with the GPU time per call.
The Warp kernels run as "warp-kernels" on every device; "warp" is the binding's default, the kernels on CUDA
(since run 23) and the reference on the CPU (``bindings.matching.KERNEL_DEVICES``)."""

import pytest
import torch

from bench.harness import device_params, measure, switches
from miretr_fast import ops


def log_assignment(p: int, n: int, device: str):
    """(p, n + 1, n + 1) log probabilities (row-normalised random scores) and all-valid slot masks."""
    g = torch.Generator().manual_seed(p + n)
    la = torch.log_softmax(4.0 * torch.randn(p, n + 1, n + 1, generator=g), dim=2)
    ones = torch.ones((p, n), dtype=torch.bool)
    return la.to(device), ones.to(device), ones.clone().to(device)


def _params():
    return [(b, p, n, d) for p, n in ((256, 256), (64, 128)) for d in device_params()
            for b in ("torch", "warp", "warp-kernels")]


@pytest.mark.parametrize("backend,p,n,device", _params())
def test_mutual_topk(benchmark, device, p, n, backend):
    la, rm, cm = log_assignment(p, n, device)
    base, kernels = backend.split("-")[0], backend == "warp-kernels"

    def call():
        with switches("miretr_fast.bindings.matching", {"KERNEL_DEVICES": {"cpu", "cuda"}} if kernels else {}):
            return ops.mutual_topk(la, rm, cm, 3, 0.01, backend=base)
    measure(benchmark, call, op="mutual_topk", case=f"P={p} A=B={n} k=3", backend=backend, device=device,
            device_time=True)
