"""Quick benchmarks of masked_local_attention (forward+backward) and geodesic_distances."""
import torch

from miretr_fast import ops
from . import Case

H, D = 4, 64


def _knn(points: torch.Tensor, k: int, chunk: int = 2048) -> torch.Tensor:
    """(N, k) kNN indices (self first) by chunked brute force; input set-up only, not timed."""
    rows = []
    for s in range(0, points.shape[0], chunk):
        d = torch.cdist(points[s:s + chunk], points)
        rows.append(d.topk(k, dim=1, largest=False).indices)
    return torch.cat(rows)


def _attention(n: int, kk: int):
    def make(device: str, backend: str):
        g = torch.Generator().manual_seed(0)
        q, k, v = (torch.randn(n, H, D, generator=g).to(device).requires_grad_() for _ in range(3))
        rel = torch.randn(n, kk, H, D, generator=g).to(device).requires_grad_()
        nbr = torch.randint(0, n, (n, kk), generator=g).to(device)
        mask = (torch.rand(n, kk, generator=g) > 0.3).to(device)

        def run():
            for t in (q, k, v, rel):
                t.grad = None
            ops.masked_local_attention(q, k, v, nbr, rel, None, mask, backend=backend).sum().backward()

        return run

    return make


def _geodesic(n: int, k: int = 32):
    def make(device: str, backend: str):
        g = torch.Generator().manual_seed(0)
        centers = torch.rand(20, 3, generator=g)
        pts = centers[torch.arange(n) % 20] + 0.08 * torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
        pts = pts.to(device)
        nbr = _knn(pts, k)
        lengths = torch.tensor([n], device=device)
        max_edge = 0.48 / (n / 20) ** 0.5
        return lambda: ops.geodesic_distances(pts, lengths, nbr, max_edge, 32, backend=backend)

    return make


CASES = [
    Case("masked_local_attention", "N=2,000 K=32 fwd+bwd", _attention(2_000, 32)),
    Case("masked_local_attention", "N=20,000 K=32 fwd+bwd", _attention(20_000, 32), quick=False),
    Case("geodesic_distances", "N=2,000 k=32", _geodesic(2_000)),
    Case("geodesic_distances", "N=20,000 k=32", _geodesic(20_000), quick=False),
]
