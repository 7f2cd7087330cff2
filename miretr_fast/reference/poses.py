"""Pure-torch pose kernels of candidate selection (the oracle for :mod:`miretr_fast.bindings.poses`).

All are vectorised over candidates; ``refine_poses`` loops over its iterations only.
"""
from __future__ import annotations

import torch

from .batching import cloud_ids
from .procrustes import weighted_procrustes


def transform_points(rot: torch.Tensor, trans: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(C, P, 3) = R_c @ p + t_c for shared points (P, 3) or per-pose points (C, P, 3). Differentiable."""
    if points.dim() == 2:
        return torch.einsum("cij,pj->cpi", rot, points) + trans[:, None, :]
    return torch.einsum("cij,cpj->cpi", rot, points) + trans[:, None, :]


def _residual_sq(rot, trans, src, ref):
    d = transform_points(rot, trans, src) - ref[None]
    return (d * d).sum(-1)


def count_inliers(rot, trans, src, ref, tau: float, return_mask: bool = False):
    """(C,) int64 number of correspondences with |R_c src + t_c - ref| < tau, and the (C, P) bool mask."""
    with torch.no_grad():
        mask = _residual_sq(rot, trans, src, ref) < tau * tau
        counts = mask.sum(1, dtype=torch.int64)
    return (counts, mask) if return_mask else counts


def _pose_distance(rot_a, trans_a, rot_b, trans_b, points, symmetric: bool, pairwise: bool):
    """ADD/ADD-S of pose a (outer) against pose b (inner); pairwise gives the (A, B) matrix."""
    pa = transform_points(rot_a, trans_a, points)  # (A, P, 3)
    pb = transform_points(rot_b, trans_b, points)  # (B, P, 3)
    p = points.shape[0]
    if not pairwise:
        if not symmetric:
            return (pa - pb).norm(dim=-1).mean(-1)
        return (pa[:, :, None, :] - pb[:, None, :, :]).pow(2).sum(-1).min(-1).values.sqrt().mean(-1)
    # rows of the matrix in chunks that keep the largest temporary near 2^24 elements
    per_row = pb.shape[0] * p * (p if symmetric else 1) * 3
    step = max(1, (1 << 24) // max(per_row, 1))
    rows = []
    for a0 in range(0, pa.shape[0], step):
        qa = pa[a0:a0 + step]
        if symmetric:
            d = (qa[:, None, :, None, :] - pb[None, :, None, :, :]).pow(2).sum(-1)  # (a, B, P, P)
            rows.append(d.min(-1).values.sqrt().mean(-1))
        else:
            rows.append((qa[:, None] - pb[None]).norm(dim=-1).mean(-1))
    return torch.cat(rows) if rows else pa.new_zeros((0, pb.shape[0]))


def pairwise_add(rot, trans, model_points, symmetric: bool = False):
    """(C, C): entry (a, b) = mean_p |T_a p - T_b p| (ADD) or mean_p min_q |T_a p - T_b q| (ADD-S)."""
    with torch.no_grad():
        return _pose_distance(rot, trans, rot, trans, model_points, symmetric, pairwise=True)


def add_metric(rot_est, trans_est, rot_gt, trans_gt, model_points, symmetric: bool = False):
    """(C,): ADD mean_p |T_gt p - T_est p| or ADD-S mean_p min_q |T_gt p - T_est q| per pose pair."""
    with torch.no_grad():
        return _pose_distance(rot_gt, trans_gt, rot_est, trans_est, model_points, symmetric, pairwise=False)


def refine_poses(rot, trans, src, ref, weights, lengths, tau: float, num_iters: int = 5, min_inliers: int = 3):
    """Refit each candidate ``num_iters`` times on its inliers (residual < tau under the current pose),
    weights w_i * [inlier]; a refit with fewer than ``min_inliers`` positive-weight inliers keeps the pose. Returns R, t and the (C,) int64
    inlier counts of the returned poses over each segment."""
    with torch.no_grad():
        cid = cloud_ids(lengths)
        tau_sq = tau * tau

        def inliers(r, t):
            d = (r[cid] @ src[:, :, None])[:, :, 0] + t[cid] - ref
            return (d * d).sum(-1) < tau_sq

        for _ in range(num_iters):
            w = weights * inliers(rot, trans).to(weights.dtype)
            r_new, t_new, valid = weighted_procrustes(src, ref, w, lengths)
            used = torch.zeros(lengths.numel(), dtype=torch.int64, device=src.device)
            used.index_add_(0, cid, (w > 0).to(torch.int64))
            valid = valid & (used >= min_inliers)
            rot = torch.where(valid[:, None, None], r_new, rot)
            trans = torch.where(valid[:, None], t_new, trans)
        counts = torch.zeros(lengths.numel(), dtype=torch.int64, device=src.device)
        counts.index_add_(0, cid, inliers(rot, trans).to(torch.int64))
        return rot.clone(), trans.clone(), counts
