"""Stacked-batch helpers for the bindings."""
from __future__ import annotations

import torch

from miretr_fast.kernels import batching as k
from . import runtime


def offsets(lengths: torch.Tensor) -> torch.Tensor:
    """(B + 1,) int64 exclusive prefix sum of ``lengths``."""
    out = torch.zeros(lengths.numel() + 1, dtype=torch.int64, device=lengths.device)
    torch.cumsum(lengths, 0, out=out[1:])
    return out


def cloud_ids(lengths: torch.Tensor, total: int) -> torch.Tensor:
    """(total,) int32: the cloud index of every stacked point."""
    out = torch.empty(total, dtype=torch.int32, device=lengths.device)
    runtime.launch(
        k.cloud_ids, total, [runtime.wp_array(offsets(lengths)), lengths.numel(), runtime.wp_array(out)], lengths.device
    )
    return out
