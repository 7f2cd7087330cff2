import torch

from miretr_fast import ops
from . import Case


def _candidates(c: int, device: str):
    g = torch.Generator().manual_seed(c)
    lengths = torch.randint(30, 257, (c,), generator=g)
    n = int(lengths.sum())
    src = torch.randn(n, 3, generator=g)
    ref = src + 0.01 * torch.randn(n, 3, generator=g) + 0.5
    return src.to(device), ref.to(device), torch.rand(n, generator=g).to(device), lengths.to(device)


def _procrustes(c: int):
    def make(device: str, backend: str):
        src, ref, w, lengths = _candidates(c, device)
        return lambda: ops.weighted_procrustes(src, ref, w, lengths, backend=backend)

    return make


def _refine(c: int):
    def make(device: str, backend: str):
        src, ref, w, lengths = _candidates(c, device)
        rot, t = ops.weighted_procrustes(src, ref, w, lengths, backend="torch")
        return lambda: ops.refine_poses(rot, t, src, ref, w, lengths, 0.05, 5, backend=backend)

    return make


def _inliers(c: int, p: int):
    def make(device: str, backend: str):
        rot, t = ops.weighted_procrustes(*_candidates(c, device), backend="torch")
        src = torch.randn(p, 3, generator=torch.Generator().manual_seed(1)).to(device)
        ref = src + 0.05
        return lambda: ops.count_inliers(rot, t, src, ref, 0.1, return_mask=True, backend=backend)

    return make


CASES = [
    Case("weighted_procrustes", "C=1,000 (30-256 pts)", _procrustes(1_000)),
    Case("weighted_procrustes", "C=10,000 (30-256 pts)", _procrustes(10_000)),
    Case("weighted_procrustes", "C=100,000 (30-256 pts)", _procrustes(100_000), quick=False),
    Case("count_inliers", "C=1,000 P=4,096 +mask", _inliers(1_000, 4096)),
    Case("refine_poses", "C=1,000 x5", _refine(1_000)),
    Case("refine_poses", "C=10,000 x5", _refine(10_000), quick=False),
]
