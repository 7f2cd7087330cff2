"""geodesic_distances: torch reference vs Warp, 2k and 20k superpoints, k = 32, with peak memory."""
import pytest
import torch
from scipy.spatial import cKDTree

from bench.harness import device_params, measure
from miretr_fast import ops

K = 32


def scene(n: int, device: str):
    """n superpoints on 20 spherical shells (instances) in a 1 m box; kNN (self first) within the scene."""
    g = torch.Generator().manual_seed(n)
    centers = torch.rand(20, 3, generator=g)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    pts = centers[torch.arange(n) % 20] + 0.08 * dirs
    _, idx = cKDTree(pts.numpy()).query(pts.numpy(), K)
    spacing = 0.16 / (n / 20) ** 0.5  # ~ neighbour spacing on a shell
    return pts.to(device), torch.tensor([n], device=device), torch.from_numpy(idx).long().to(device), 3 * spacing


@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("n", [2_000, 20_000])
@pytest.mark.parametrize("device", device_params())
def test_geodesic_distances(benchmark, device, n, backend):
    if device == "cpu" and n > 2_000:
        pytest.skip("too large for a CPU benchmark")
    pts, lengths, nbr, max_edge = scene(n, device)
    measure(benchmark, lambda: ops.geodesic_distances(pts, lengths, nbr, max_edge, 32, backend=backend),
            op="geodesic_distances", case=f"N={n:,} k={K}", backend=backend, device=device)
