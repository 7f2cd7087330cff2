"""Reference ``mutual_topk`` (pure torch): ``torch.topk`` along the rows and the columns of the masked scores."""
from __future__ import annotations

import math

import torch


def log_threshold(threshold: float) -> float:
    """``log(threshold)``, ``-inf`` for a threshold <= 0 (every probability passes)."""
    return math.log(threshold) if threshold > 0 else -math.inf


def mutual_topk(log_assignment: torch.Tensor, ref_masks: torch.Tensor, src_masks: torch.Tensor, k: int,
                threshold: float) -> torch.Tensor:
    """See :func:`miretr_fast.ops.mutual_topk` (validated inputs)."""
    p, a1, b1 = log_assignment.shape
    a, b = a1 - 1, b1 - 1
    valid = ref_masks[:, :, None] & src_masks[:, None, :]
    if a == 0 or b == 0:
        return valid
    la = log_assignment[:, :a, :b]
    key = la.masked_fill(~valid, -torch.inf)
    row = torch.zeros_like(valid).scatter_(2, key.topk(min(k, b), dim=2).indices, True)
    col = torch.zeros_like(valid).scatter_(1, key.topk(min(k, a), dim=1).indices, True)
    return row & col & (la > log_threshold(threshold)) & valid
