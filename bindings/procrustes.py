"""``weighted_procrustes`` on Warp: one block per candidate, ``wp.svd3``, an analytic polar-factor backward.

Inputs are validated (and the padded form flattened to segments) by :func:`miretr_fast.ops.weighted_procrustes`.
No host synchronisation: the segment offsets are a torch cumsum on the device.
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import procrustes as k
from . import runtime
from .batching import offsets as segment_offsets

# Lanes per candidate on CUDA (one warp: segments are 30-256 correspondences); CPU blocks are 1 wide.
CUDA_LANES = 32
# Relative singular-value floor of the backward: skew components with s_i + s_j <= EPS * s_0 are dropped.
BACKWARD_EPS = {torch.float32: 1e-6, torch.float64: 1e-12}


def lanes_for(device: torch.device, cuda_lanes: int = CUDA_LANES) -> int:
    """Threads per candidate block: ``cuda_lanes`` on CUDA, 1 on CPU (Warp CPU tiles are one thread wide)."""
    return cuda_lanes if device.type == "cuda" else 1


def mat33_array(t: torch.Tensor):
    """Kernel argument: an (N, 3, 3) float32/float64 tensor viewed as Warp mat33 (zero copy, via runtime.launch)."""
    return runtime.typed(t, wp.mat33d if t.dtype == torch.float64 else wp.mat33f)


def vec3_array(t: torch.Tensor):
    """Kernel argument: an (N, 3) float32/float64 tensor viewed as Warp vec3 (zero copy, via runtime.launch)."""
    return runtime.typed(t, runtime.vec3_dtype(t.dtype))


def scalar_array(t: torch.Tensor) -> torch.Tensor:
    """Kernel argument: a tensor with its own scalar dtype (runtime.launch views it without copying)."""
    return t


m3, v3, a = mat33_array, vec3_array, scalar_array


class WeightedProcrustesFunction(torch.autograd.Function):
    """Forward and backward on Warp; saves the SVD factors and centroids for the backward."""

    @staticmethod
    def forward(ctx, src, ref, weights, lengths):
        device, dtype, c = src.device, src.dtype, lengths.numel()
        offsets = segment_offsets(lengths)
        rot = torch.empty((c, 3, 3), dtype=dtype, device=device)
        trans = torch.empty((c, 3), dtype=dtype, device=device)
        valid = torch.empty(c, dtype=torch.bool, device=device)
        u = torch.empty_like(rot)
        v = torch.empty_like(rot)
        s = torch.empty_like(trans)
        xm = torch.empty_like(trans)
        ym = torch.empty_like(trans)
        wsum = torch.empty(c, dtype=dtype, device=device)
        lanes = lanes_for(device)
        runtime.launch(
            k.procrustes_forward, (c, lanes),
            [v3(src), v3(ref), a(weights), a(offsets), m3(rot), v3(trans), a(valid), m3(u), v3(s), m3(v), v3(xm),
             v3(ym), a(wsum)],
            device, block_dim=lanes,
        )
        ctx.save_for_backward(src, ref, weights, offsets, rot, u, s, v, xm, ym, wsum)
        ctx.mark_non_differentiable(valid)
        return rot, trans, valid

    @staticmethod
    def backward(ctx, grad_rot, grad_trans, _grad_valid):
        src, ref, weights, offsets, rot, u, s, v, xm, ym, wsum = ctx.saved_tensors
        c = rot.shape[0]
        grad_rot = torch.zeros_like(rot) if grad_rot is None else grad_rot.contiguous()
        grad_trans = torch.zeros_like(xm) if grad_trans is None else grad_trans.contiguous()
        g_src = torch.empty_like(src)
        g_ref = torch.empty_like(ref)
        g_w = torch.empty_like(weights)
        eps = (wp.float64 if src.dtype == torch.float64 else wp.float32)(BACKWARD_EPS[src.dtype])
        lanes = lanes_for(src.device, 64)
        runtime.launch(
            k.procrustes_backward, (c, lanes),
            [v3(src), v3(ref), a(weights), a(offsets), m3(rot), m3(u), v3(s), m3(v), v3(xm), v3(ym), a(wsum),
             m3(grad_rot), v3(grad_trans), eps, v3(g_src), v3(g_ref), a(g_w)],
            src.device, block_dim=lanes,
        )
        return g_src, g_ref, g_w, None


def weighted_procrustes(src: torch.Tensor, ref: torch.Tensor, weights: torch.Tensor, lengths: torch.Tensor):
    """Warp implementation of :func:`miretr_fast.ops.weighted_procrustes` on segments (validated inputs).

    src, ref: (P, 3); weights: (P,); lengths: (C,) int64 summing to P. Returns R (C, 3, 3), t (C, 3), valid (C,).
    """
    if lengths.numel() == 0:
        return src.new_zeros((0, 3, 3)), src.new_zeros((0, 3)), torch.zeros(0, dtype=torch.bool, device=src.device)
    return WeightedProcrustesFunction.apply(src.contiguous(), ref.contiguous(), weights.contiguous(), lengths)
