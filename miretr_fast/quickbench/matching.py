"""mutual_topk: k = 3 on P log assignments of (S+1) x (S+1) (the register pipeline's is 256 x 257 x 257)."""
import torch

from miretr_fast import ops
from . import Case


def _make(p: int, s: int):
    def make(device: str, backend: str):
        g = torch.Generator().manual_seed(p + s)
        la = torch.log_softmax(4.0 * torch.randn(p, s + 1, s + 1, generator=g), dim=2).to(device)
        ones = torch.ones((p, s), dtype=torch.bool, device=device)
        return lambda: ops.mutual_topk(la, ones, ones, 3, 0.01, backend=backend)

    return make


CASES = [
    Case("mutual_topk", "P=64 129x129", _make(64, 128)),
    Case("mutual_topk", "P=256 257x257", _make(256, 256), quick=False),
]
