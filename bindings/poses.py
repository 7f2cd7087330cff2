"""Pose kernels on Warp (inputs validated by :mod:`miretr_fast.ops.poses`); one launch per op, no host sync.

``transform_points`` is differentiable (its backward is two batched matmuls in torch); the other ops return
integer counts, masks or metrics and carry no gradient.
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import poses as k
from . import runtime
from .batching import offsets as segment_offsets
from .procrustes import lanes_for, mat33_array, scalar_array, vec3_array

# Threads per block on CUDA for the strided per-block loops, and correspondences per inlier-counting block.
INLIER_LANES = 256
INLIER_CHUNK = 4096
DISTANCE_LANES = 64
REFINE_LANES = 32


m3, v3, a = mat33_array, vec3_array, scalar_array


def _scalar(x: float, dtype: torch.dtype):
    return wp.float64(x) if dtype == torch.float64 else wp.float32(x)


class TransformPointsFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, rot, trans, points):
        c = rot.shape[0]
        p = points.shape[-2]
        out = torch.empty((c, p, 3), dtype=points.dtype, device=points.device)
        runtime.launch(
            k.transform_points, (c, p),
            [m3(rot), v3(trans), v3(points.reshape(-1, 3)), int(points.dim() == 2), p, v3(out.view(-1, 3))],
            points.device,
        )
        ctx.save_for_backward(rot, points)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        rot, points = ctx.saved_tensors
        g_rot = g_trans = g_points = None
        if ctx.needs_input_grad[0]:
            spec = "cpi,pj->cij" if points.dim() == 2 else "cpi,cpj->cij"
            g_rot = torch.einsum(spec, grad_out, points)
        if ctx.needs_input_grad[1]:
            g_trans = grad_out.sum(1)
        if ctx.needs_input_grad[2]:
            g_points = torch.einsum("cpi,cij->pj" if points.dim() == 2 else "cpi,cij->cpj", grad_out, rot)
        return g_rot, g_trans, g_points


def transform_points(rot, trans, points):
    """(C, P, 3) = R_c @ p + t_c; ``points`` (P, 3) shared or (C, P, 3)."""
    return TransformPointsFunction.apply(rot.contiguous(), trans.contiguous(), points.contiguous())


def count_inliers(rot, trans, src, ref, tau: float, return_mask: bool = False):
    """(C,) int64 inlier counts (residual^2 < tau^2) over shared correspondences, optionally the (C, P) mask."""
    device, c, p = src.device, rot.shape[0], src.shape[0]
    counts = torch.zeros(c, dtype=torch.int64, device=device)
    mask = torch.empty((c, p) if return_mask else (1,), dtype=torch.bool, device=device)
    lanes = lanes_for(device, INLIER_LANES)
    chunks = max(1, -(-p // INLIER_CHUNK))
    if p > 0:
        runtime.launch(
            k.count_inliers, (c * chunks, lanes),
            [m3(rot.detach()), v3(trans.detach()), v3(src.detach()), v3(ref.detach()),
             _scalar(tau * tau, src.dtype), p, INLIER_CHUNK, chunks, int(return_mask),
             a(mask.view(-1)), a(counts)],
            device, block_dim=lanes,
        )
    return (counts, mask) if return_mask else counts


def _distance(rot_a, trans_a, rot_b, trans_b, points, symmetric: bool, pairwise: bool):
    c = rot_a.shape[0]
    n = c * c if pairwise else c
    out = torch.empty(n, dtype=points.dtype, device=points.device)
    lanes = lanes_for(points.device, DISTANCE_LANES)
    runtime.launch(
        k.pose_distance, (n, lanes),
        [m3(rot_a.detach()), v3(trans_a.detach()), m3(rot_b.detach()), v3(trans_b.detach()),
         v3(points.detach()), int(pairwise), c, int(symmetric), a(out)],
        points.device, block_dim=lanes,
    )
    return out.view(c, c) if pairwise else out


def pairwise_add(rot, trans, model_points, symmetric: bool = False):
    """(C, C) ADD (or ADD-S) matrix; entry (a, b) poses the outer points by a, the inner ones by b."""
    return _distance(rot, trans, rot, trans, model_points, symmetric, pairwise=True)


def add_metric(rot_est, trans_est, rot_gt, trans_gt, model_points, symmetric: bool = False):
    """(C,) ADD / ADD-S between paired poses (ADD-S: mean over the GT-posed points of the nearest est-posed)."""
    return _distance(rot_gt, trans_gt, rot_est, trans_est, model_points, symmetric, pairwise=False)


def refine_poses(rot, trans, src, ref, weights, lengths, tau: float, num_iters: int = 5, min_inliers: int = 3):
    """All ``num_iters`` inlier refits of every candidate in one launch; returns R, t, (C,) int64 counts."""
    device, c = src.device, lengths.numel()
    rot_out = torch.empty((c, 3, 3), dtype=src.dtype, device=device)
    trans_out = torch.empty((c, 3), dtype=src.dtype, device=device)
    counts = torch.zeros(c, dtype=torch.int64, device=device)
    lanes = lanes_for(device, REFINE_LANES)
    runtime.launch(
        k.refine_poses, (c, lanes),
        [m3(rot.detach()), v3(trans.detach()), v3(src.detach()), v3(ref.detach()),
         a(weights.detach()), a(segment_offsets(lengths)),
         _scalar(tau * tau, src.dtype), num_iters, min_inliers, m3(rot_out), v3(trans_out), a(counts)],
        device, block_dim=lanes,
    )
    return rot_out, trans_out, counts
