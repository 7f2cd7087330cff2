"""Reference masked local attention: gather keys/values per neighbour, then a dense softmax over K slots."""
from __future__ import annotations

import math

import torch

from .gather import gather_rows


def keep_slots(neighbor_idx: torch.Tensor, num_keys: int, mask: torch.Tensor | None) -> torch.Tensor:
    """(N, K) bool: slots that take part in the softmax (valid, kept by the mask, with the all-masked
    fallback to every valid neighbour)."""
    valid = neighbor_idx < num_keys
    if mask is None:
        return valid
    keep = valid & mask
    fallback = ~keep.any(dim=1, keepdim=True)
    return torch.where(fallback, valid, keep)


def masked_local_attention(q, k, v, neighbor_idx, rel=None, bias=None, mask=None, return_weights=False):
    """See :func:`miretr_fast.ops.masked_local_attention`."""
    n, h, d = q.shape
    m = k.shape[0]
    keep = keep_slots(neighbor_idx, m, mask)  # (N, K)
    idx = neighbor_idx.clamp(max=max(m - 1, 0))
    if m == 0:
        k_g = q.new_zeros((n, neighbor_idx.shape[1], h, d))
        v_g = k_g
    else:
        k_g = gather_rows(k, idx)  # (N, K, H, D)
        v_g = gather_rows(v, idx)
    if rel is not None:
        k_g = k_g + rel
    scores = torch.einsum("nhd,nkhd->nhk", q, k_g) / math.sqrt(d)
    if bias is not None:
        scores = scores + bias.permute(0, 2, 1)
    has_any = keep.any(dim=1)  # (N,)
    # rows with no valid neighbour get a harmless all-kept softmax, zeroed afterwards (finite gradients)
    slot_on = (keep | ~has_any[:, None])[:, None, :]
    scores = scores.masked_fill(~slot_on, float("-inf"))
    weights = torch.softmax(scores, dim=-1) * has_any[:, None, None].to(q.dtype)
    out = torch.einsum("nhk,nkhd->nhd", weights, v_g)
    return (out, weights) if return_weights else out
