"""Reference ``mutual_topk`` (pure torch): ``torch.topk`` along the rows and the columns of the match
probabilities (the pipeline's computation as run 19 timed it on CUDA: the Warp backend runs this there too,
``bindings.matching.KERNEL_DEVICES``)."""
from __future__ import annotations

import torch


def mutual_topk(log_assignment: torch.Tensor, ref_masks: torch.Tensor, src_masks: torch.Tensor, k: int,
                threshold: float) -> torch.Tensor:
    """See :func:`miretr_fast.ops.mutual_topk` (validated inputs)."""
    p, a1, b1 = log_assignment.shape
    a, b = a1 - 1, b1 - 1
    valid = ref_masks[:, :, None] & src_masks[:, None, :]
    if a == 0 or b == 0:
        return valid
    s = torch.where(valid, log_assignment[:, :a, :b].exp(), torch.zeros((), device=log_assignment.device))
    row = torch.zeros_like(valid).scatter_(2, s.topk(min(k, b), dim=2).indices, True)
    col = torch.zeros_like(valid).scatter_(1, s.topk(min(k, a), dim=1).indices, True)
    return row & col & (s > threshold) & valid
