"""The whole preprocessing pyramid (4 stages) for a 30k-point scene + 10k-point model pair."""
import pytest
import torch

from bench.harness import DEVICES, measure
from miretr_fast import ops

VOXEL = 0.025
LIMITS = [38, 36, 36, 38]


def scene_and_model(device: str):
    """Surface-like clouds (noisy planes and a sphere shell) at ~VOXEL spacing: 30k scene + 10k model."""
    g = torch.Generator().manual_seed(0)
    side = (30_000 ** 0.5) * VOXEL
    xy = torch.rand((30_000, 2), generator=g) * side
    scene = torch.cat([xy, torch.rand((30_000, 1), generator=g) * VOXEL], 1)
    d = torch.randn((10_000, 3), generator=g)
    model = d / d.norm(dim=1, keepdim=True) * (10_000 * VOXEL**2 / 12.57) ** 0.5
    return torch.cat([scene, model]).to(device), torch.tensor([30_000, 10_000], device=device)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_pyramid(benchmark, backend, device):
    pts, lengths = scene_and_model(device)
    if backend == "torch" and device == "cpu":
        pytest.skip("CPU brute-force pyramid at 40k points takes too long for the bench run")
    fn = lambda: ops.precompute_pyramid(pts, lengths, 4, VOXEL, 2.5 * VOXEL, LIMITS, backend=backend)  # noqa: E731
    measure(benchmark, fn, op="precompute_pyramid", case="30k scene + 10k model, 4 stages", backend=backend,
            device=device)
