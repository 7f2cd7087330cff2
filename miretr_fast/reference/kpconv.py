"""Reference KPConv, max-pool and nearest upsampling: pure torch, gradients by autograd.

This follows the authors' computation (released-code-notes, section 3) and is deliberately the memory-heavy
baseline: it gathers (M, H, 3) neighbour coordinates, (M, H, K, 3) differences to the kernel points and
(M, H, C_in) neighbour features, and autograd keeps them for the backward. Padding slots (index S) are
masked out explicitly instead of through a far-away shadow point, so they contribute nothing for any
coordinates.
"""
from __future__ import annotations

import torch

from .gather import gather_rows


def _pad_zero_row(features: torch.Tensor) -> torch.Tensor:
    """(S, C) -> (S + 1, C) with a zero row at index S (the padding index)."""
    return torch.cat([features, features.new_zeros((1, features.shape[1]))], dim=0)


def positive_rows(features: torch.Tensor) -> torch.Tensor:
    """(S,) bool: the feature row sums to > 0 (the authors' rule for counting neighbours)."""
    return features.detach().sum(dim=1) > 0


def neighbor_count(features: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
    """(M,) int64: per query, the valid neighbours (index < S) whose feature row sums to > 0, at least 1 (the
    authors' normaliser of the aggregate)."""
    positive = torch.cat([positive_rows(features), torch.zeros(1, dtype=torch.bool, device=features.device)])
    return positive[neighbor_idx].sum(dim=1).clamp(min=1)


def kpconv(q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma: float):
    """See :func:`miretr_fast.ops.kpconv`."""
    num_supports = s_points.shape[0]
    m, h = neighbor_idx.shape
    k, c_in, c_out = weights.shape
    if num_supports == 0 or m == 0 or h == 0:
        # nothing to aggregate; keep the output connected to the graph so backward gives zero gradients
        return (features.sum() * 0 + weights.sum() * 0).expand(m, c_out).contiguous()
    valid = neighbor_idx < num_supports  # (M, H)
    safe_idx = torch.where(valid, neighbor_idx, torch.zeros_like(neighbor_idx))
    neighbors = s_points[safe_idx] - q_points[:, None, :]  # (M, H, 3)
    diff = neighbors[:, :, None, :] - kernel_points[None, None, :, :]  # (M, H, K, 3)
    dist = torch.sqrt((diff * diff).sum(dim=-1))  # (M, H, K)
    influence = torch.clamp(1.0 - dist / sigma, min=0.0) * valid[:, :, None].to(features.dtype)
    neighbor_feats = gather_rows(_pad_zero_row(features), neighbor_idx)  # (M, H, C_in)
    agg = influence.transpose(1, 2) @ neighbor_feats  # (M, K, C_in)
    out = (agg.permute(1, 0, 2) @ weights).sum(dim=0)  # (K, M, C_out) -> (M, C_out)
    return out / neighbor_count(features, neighbor_idx).to(out.dtype)[:, None]


def max_pool(features: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
    """See :func:`miretr_fast.ops.max_pool`. Padding slots read a zero row, as the authors' shadow row."""
    m, h = neighbor_idx.shape
    if h == 0:
        return features.new_zeros((m, features.shape[1])) + features.sum() * 0
    return gather_rows(_pad_zero_row(features), neighbor_idx).max(dim=1).values


def nearest_upsample(features: torch.Tensor, upsampling_idx: torch.Tensor) -> torch.Tensor:
    """See :func:`miretr_fast.ops.nearest_upsample`. A padding index reads a zero row."""
    if upsampling_idx.shape[1] == 0:
        return features.new_zeros((upsampling_idx.shape[0], features.shape[1])) + features.sum() * 0
    return gather_rows(_pad_zero_row(features), upsampling_idx[:, 0])
