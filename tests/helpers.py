"""Small helpers shared by the tests (import as ``from helpers import ...``)."""
from __future__ import annotations

import torch


def random_stacked_points(lengths, scale=1.0, offset=0.0, dtype=torch.float32, device="cpu", generator=None):
    """(sum(lengths), 3) uniform points in [offset, offset + scale)^3 and the lengths tensor."""
    lengths = torch.as_tensor(lengths, dtype=torch.int64)
    n = int(lengths.sum())
    pts = torch.rand((n, 3), generator=generator, dtype=torch.float64) * scale + offset
    return pts.to(dtype=dtype, device=device), lengths.to(device)
