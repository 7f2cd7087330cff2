"""Stacked-batch helpers for the reference ops."""
from __future__ import annotations

import torch


def cloud_ids(lengths: torch.Tensor) -> torch.Tensor:
    """(sum(lengths),) int64: the cloud index of every stacked point."""
    return torch.repeat_interleave(torch.arange(lengths.numel(), device=lengths.device), lengths)


def offsets(lengths: torch.Tensor) -> torch.Tensor:
    """(B + 1,) int64 exclusive prefix sum of ``lengths``."""
    out = torch.zeros(lengths.numel() + 1, dtype=torch.int64, device=lengths.device)
    torch.cumsum(lengths, 0, out=out[1:])
    return out
