import torch

from miretr_fast import ops
from . import Case


def _make(n: int):
    def make(device: str, backend: str):
        pts = torch.rand((n, 3), generator=torch.Generator().manual_seed(0)).to(device)
        lengths = torch.tensor([n // 2, n - n // 2], device=device)
        return lambda: ops.grid_subsample(pts, lengths, 0.02, backend=backend)

    return make


CASES = [
    Case("grid_subsample", "N=10,000 v=2cm", _make(10_000)),
    Case("grid_subsample", "N=100,000 v=2cm", _make(100_000)),
    Case("grid_subsample", "N=1,000,000 v=2cm", _make(1_000_000), quick=False),
]
