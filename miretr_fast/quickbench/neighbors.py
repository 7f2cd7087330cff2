import torch

from miretr_fast import ops
from . import Case


def _cloud(n: int, device: str):
    d = torch.randn((n, 3), generator=torch.Generator().manual_seed(0))
    pts = d / d.norm(dim=1, keepdim=True) * (n * 0.02**2 / 12.57) ** 0.5  # a shell at ~2 cm spacing
    return pts.to(device), torch.tensor([n // 2, n - n // 2], device=device)


def _radius(n: int, limit: int):
    def make(device: str, backend: str):
        pts, lengths = _cloud(n, device)
        return lambda: ops.radius_search(pts, pts, lengths, lengths, 0.05, limit, backend=backend)

    return make


def _knn(n: int, k: int):
    def make(device: str, backend: str):
        pts, lengths = _cloud(n, device)
        return lambda: ops.knn(pts, pts, k, lengths, lengths, backend=backend)

    return make


CASES = [
    Case("radius_search", "N=10,000 limit=32", _radius(10_000, 32)),
    Case("radius_search", "N=50,000 limit=32", _radius(50_000, 32), quick=False),
    Case("knn", "N=10,000 k=32", _knn(10_000, 32)),
]
