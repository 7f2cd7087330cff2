"""grid_subsample: torch reference vs Warp at 10k, 100k, 1M points, CPU and CUDA, with peak memory."""
import pytest
import torch

from bench.harness import DEVICES, QUICK, measure
from miretr_fast import ops

SIZES = [10_000, 100_000] if QUICK else [10_000, 100_000, 1_000_000]


def scene(n: int, device: str):
    """Two clouds of n/2 points in a 1 m cube, 2 cm voxels (a typical stage-0 scene + model pair)."""
    g = torch.Generator().manual_seed(n)
    pts = torch.rand((n, 3), generator=g).to(device)
    lengths = torch.tensor([n // 2, n - n // 2], device=device)
    return pts, lengths


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_grid_subsample(benchmark, backend, n, device):
    pts, lengths = scene(n, device)
    measure(benchmark, lambda: ops.grid_subsample(pts, lengths, 0.02, backend=backend),
            op="grid_subsample", case=f"N={n:,}", backend=backend, device=device)
