"""Superpoint matching (paper section 4.1 "Superpoint matching"; released-code-notes section 5).

Features are L2-normalised; the score of a pair is ``exp(-|f_i - f_j|^2)``, which for unit vectors equals
``exp(2 f_i . f_j - 2)``: it is computed from one (N, M) matrix product, never from an (N, M, C) broadcast
of feature differences. The top ``num_correspondences`` pairs over all N x M pairs are kept (global top-k,
no dual normalisation, no mutual check: the authors' ``CoarseMatching``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def superpoint_scores(ref_feats: torch.Tensor, src_feats: torch.Tensor) -> torch.Tensor:
    """(N, C), (M, C) -> (N, M) ``exp(-|f_i - f_j|^2)`` of the L2-normalised features, in [exp(-4), 1]."""
    ref = F.normalize(ref_feats, p=2, dim=1)
    src = F.normalize(src_feats, p=2, dim=1)
    sq = (2.0 - 2.0 * (ref @ src.t())).clamp_min(0.0)
    return torch.exp(-sq)


@torch.no_grad()
def superpoint_matching(ref_feats: torch.Tensor, src_feats: torch.Tensor, num_correspondences: int,
                        ref_masks: torch.Tensor | None = None, src_masks: torch.Tensor | None = None,
                        per_ref: int | None = None):
    """Top-``num_correspondences`` superpoint pairs by feature similarity.

    Args:
        ref_feats (N, C), src_feats (M, C): superpoint features (normalised here).
        num_correspondences: N_c (128 in the paper); fewer are returned when fewer valid pairs exist.
        ref_masks (N,), src_masks (M,): optional bool, False = superpoint excluded (e.g. an empty patch).
        per_ref: None (the authors', and the model's): the global top-N_c over all N x M pairs. ``k``: each
            scene superpoint first keeps its k best model superpoints and the top N_c of those N k pairs are
            taken, so no scene superpoint anchors more than k pairs. On scenes of many copies of a small model
            (8-100 model superpoints) the global top-N_c spends every pair on the 2-5 copies whose features
            happen to score a little higher (all copies within ~0.02) and never proposes the others
            (tools/diagnose_recall.py); the registration pipeline uses k = 1.

    Returns:
        ``(ref_idx (P,) int64, src_idx (P,) int64, scores (P,))``, best first.
    """
    if per_ref is not None and int(per_ref) < 1:
        raise ValueError(f"per_ref must be >= 1 or None, got {per_ref}")
    scores = superpoint_scores(ref_feats, src_feats)
    if ref_masks is not None:
        scores = scores.masked_fill(~ref_masks[:, None], -1.0)
    if src_masks is not None:
        scores = scores.masked_fill(~src_masks[None, :], -1.0)
    n, m = scores.shape
    if per_ref is None:
        pool, src_of = scores.flatten(), None
        width = m
    else:
        width = min(int(per_ref), m)
        pool, src_of = scores.topk(width, dim=1)  # (N, k) each scene superpoint's best model superpoints
        pool, src_of = pool.flatten(), src_of.flatten()
    top, flat = pool.topk(min(int(num_correspondences), pool.numel()))
    kept = int((top >= 0).sum())  # topk is sorted: the kept scores are a prefix (one host read)
    top, flat = top[:kept], flat[:kept]
    src_idx = flat % m if src_of is None else src_of[flat]
    return flat // max(width, 1), src_idx, top
