"""``kpconv`` on Warp: a fused aggregation kernel, a cuBLAS matmul, and a sort-based deterministic backward.

Inputs are validated by :func:`miretr_fast.ops.kpconv`. All buffers are torch tensors viewed by Warp without
copies, and all work runs on torch's current stream; there is no host synchronisation.

Forward: ``agg (M, K, C_in) = scale * sum_j h * f_j`` (kernel ``aggregate``), then
``out = agg.view(M, K * C_in) @ weights.view(K * C_in, C_out)``.

Memory choice: ``agg`` (M, K, C_in) is the one intermediate kept for the backward (it is needed for
``d weights = agg^T @ d out``; recomputing it would double the aggregation cost to save M * K * C_in values).
Influences are recomputed from coordinates in the backward, never stored.

Backward: ``d agg = d out @ weights^T`` (matmul), then ``d features`` by the kernel
``scatter_features_grad`` over a transposed neighbour list: the flat slots ``i * H + j`` stably sorted by
support index, with per-support offsets from ``searchsorted``. Each gradient element is summed by one thread
in a fixed order, so the result is deterministic (no float atomics).

``max_pool`` and ``nearest_upsample`` are pure gathers for which torch is already bandwidth-bound; this
backend runs the reference implementations for them.
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import kpconv as k
from miretr_fast.reference.kpconv import max_pool, nearest_upsample  # noqa: F401  (re-exported, see above)
from . import runtime


def _scalar(x: float, dtype: torch.dtype):
    return wp.float64(x) if dtype == torch.float64 else wp.float32(x)


def _blocks(channels: int) -> int:
    return (channels + k.CHANNEL_BLOCK - 1) // k.CHANNEL_BLOCK


def _neighbor_scale(neighbor_idx: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """(M,) 1 / max(1, number of valid neighbours whose feature row sums to > 0)."""
    m, s = neighbor_idx.shape[0], features.shape[0]
    positive = (features.detach().sum(dim=1) > 0).to(torch.uint8)
    scale = torch.empty(m, dtype=features.dtype, device=features.device)
    runtime.launch(
        k.neighbor_scale, m,
        [neighbor_idx, positive, s, scale],
        features.device,
    )
    return scale


def _aggregate(q_points, s_points, neighbor_idx, features, kernel_points, sigma, scale) -> torch.Tensor:
    m, c = q_points.shape[0], features.shape[1]
    kk = kernel_points.shape[0]
    vec = runtime.vec3_dtype(features.dtype)
    agg = torch.empty((m, kk, c), dtype=features.dtype, device=features.device)
    runtime.launch(
        k.aggregate, (m, kk, _blocks(c)),
        [runtime.typed(q_points, vec), runtime.typed(s_points, vec), neighbor_idx,
         features, runtime.typed(kernel_points, vec), _scalar(1.0 / sigma, features.dtype),
         scale, agg],
        features.device,
    )
    return agg


def _transpose_neighbors(neighbor_idx: torch.Tensor, num_supports: int):
    """Flat slots ``i * H + j`` grouped by support (stable, so in increasing slot order) and (S + 1) offsets."""
    flat = neighbor_idx.reshape(-1)
    keys, slots = torch.sort(flat, stable=True)
    bounds = torch.arange(num_supports + 1, dtype=torch.int64, device=flat.device)
    offsets = torch.searchsorted(keys, bounds)
    return offsets, slots


def _features_grad(q_points, s_points, neighbor_idx, kernel_points, sigma, scale, grad_agg) -> torch.Tensor:
    s, c = s_points.shape[0], grad_agg.shape[2]
    vec = runtime.vec3_dtype(grad_agg.dtype)
    grad = torch.empty((s, c), dtype=grad_agg.dtype, device=grad_agg.device)
    offsets, slots = _transpose_neighbors(neighbor_idx, s)
    runtime.launch(
        k.scatter_features_grad, (s, _blocks(c)),
        [runtime.typed(q_points, vec), runtime.typed(s_points, vec), offsets,
         slots, neighbor_idx.shape[1], runtime.typed(kernel_points, vec),
         _scalar(1.0 / sigma, grad_agg.dtype), scale, grad_agg,
         grad],
        grad_agg.device,
    )
    return grad


class KPConvFunction(torch.autograd.Function):
    """Autograd wrapper: gradients for ``features`` and ``weights``; none for coordinates or ``sigma``."""

    @staticmethod
    def forward(ctx, q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma: float):
        kk, c_in, c_out = weights.shape
        m = q_points.shape[0]
        scale = _neighbor_scale(neighbor_idx, features)
        agg = _aggregate(q_points, s_points, neighbor_idx, features.detach(), kernel_points, sigma, scale)
        out = agg.view(m, kk * c_in) @ weights.detach().reshape(kk * c_in, c_out)
        ctx.sigma = sigma
        ctx.save_for_backward(q_points, s_points, neighbor_idx, kernel_points, weights, scale, agg)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        q_points, s_points, neighbor_idx, kernel_points, weights, scale, agg = ctx.saved_tensors
        kk, c_in, c_out = weights.shape
        m = q_points.shape[0]
        grad_out = grad_out.contiguous()
        grad_features = grad_weights = None
        if ctx.needs_input_grad[5]:
            grad_weights = (agg.view(m, kk * c_in).t() @ grad_out).view(kk, c_in, c_out)
        if ctx.needs_input_grad[3]:
            grad_agg = (grad_out @ weights.reshape(kk * c_in, c_out).t()).view(m, kk, c_in)
            grad_features = _features_grad(q_points, s_points, neighbor_idx, kernel_points, ctx.sigma, scale,
                                           grad_agg)
        return None, None, None, grad_features, None, grad_weights, None


def kpconv(q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma: float):
    """Warp implementation of :func:`miretr_fast.ops.kpconv` (validated inputs)."""
    return KPConvFunction.apply(
        q_points.detach().contiguous(), s_points.detach().contiguous(), neighbor_idx.contiguous(),
        features.contiguous(), kernel_points.detach().contiguous(), weights.contiguous(), sigma,
    )
