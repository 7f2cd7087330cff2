"""``masked_local_attention`` on Warp: fused gather/score/softmax kernels with a recomputing backward.

Inputs are validated by :func:`miretr_fast.ops.masked_local_attention`. Saved for the backward: the inputs,
the output, the (N, K) keep flags and the (N, H) logsumexp; the (N, H, K) scores are recomputed. The gradient
into keys and values walks a key -> (query, slot) list built by one stable sort of the neighbour indices, so
it is deterministic (no float atomics). No host synchronisation.
"""
from __future__ import annotations

import math

import torch
from torch.autograd.function import once_differentiable
import warp as wp

from miretr_fast.kernels import attention as kern
from . import runtime


def _dummy(like: torch.Tensor, dims: int, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A rank-``dims`` stand-in on ``like``'s device (of ``like``'s dtype unless ``dtype``) for an absent
    optional input or output (:func:`runtime.placeholder`)."""
    return runtime.placeholder(like.device, dtype or like.dtype, (1,) * dims)


def _scalar(dtype: torch.dtype, x: float):
    """A Warp scalar of the float dtype ``dtype`` (kernel overloads are typed)."""
    return wp.float64(x) if dtype == torch.float64 else wp.float32(x)


def keep_flags(neighbor_idx: torch.Tensor, num_keys: int, mask: torch.Tensor | None) -> torch.Tensor:
    """(N, K) int32 keep flags (see :func:`miretr_fast.reference.attention.keep_slots`)."""
    n, kk = neighbor_idx.shape
    keep = torch.empty((n, kk), dtype=torch.int32, device=neighbor_idx.device)
    mask_t = mask.contiguous() if mask is not None else _dummy(keep, 2, torch.bool)
    runtime.launch(
        kern.row_keep, n,
        [neighbor_idx, mask_t, int(mask is not None), num_keys,
         keep],
        keep.device,
    )
    return keep


def key_slot_lists(neighbor_idx: torch.Tensor, num_keys: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(starts (M + 1,), slots (N*K,)) int64: the flat slots i*K + c listing key j are
    ``slots[starts[j]:starts[j + 1]]``, in increasing order (padding slots sort last and are not listed)."""
    flat = neighbor_idx.reshape(-1)
    slots = torch.sort(flat, stable=True).indices
    # scatter_add, not bincount: on CUDA bincount reads the input's maximum back to the host
    counts = torch.zeros(num_keys + 1, dtype=torch.int64, device=flat.device)
    counts.scatter_add_(0, flat, torch.ones_like(flat))
    counts = counts[:num_keys]
    starts = torch.zeros(num_keys + 1, dtype=torch.int64, device=flat.device)
    torch.cumsum(counts, 0, out=starts[1:])
    return starts, slots


class MaskedLocalAttentionFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q, k, v, neighbor_idx, rel, bias, mask, return_weights):
        n, h, d = q.shape
        m, kk = k.shape[0], neighbor_idx.shape[1]
        device, dtype = q.device, q.dtype
        scale = _scalar(dtype, 1.0 / math.sqrt(d))
        keep = keep_flags(neighbor_idx, m, mask)
        rel_t = rel if rel is not None else _dummy(q, 4)
        bias_t = bias if bias is not None else _dummy(q, 3)
        k_t = k if m > 0 else _dummy(q, 3)
        v_t = v if m > 0 else _dummy(q, 3)
        scores = torch.empty((n, h, kk), dtype=dtype, device=device)
        runtime.launch(
            kern.attention_scores, (n, kk, h),
            [q, k_t, rel_t, bias_t,
             neighbor_idx, keep, int(rel is not None), int(bias is not None),
             scale, scores],
            device,
        )
        lse = torch.empty((n, h), dtype=dtype, device=device)
        runtime.launch(kern.row_softmax, (n, h), [scores, keep,
                                                  lse], device)
        weights = scores  # normalised in place
        out = torch.empty((n, h, d), dtype=dtype, device=device)
        runtime.launch(
            kern.weighted_sum, (n, h, d),
            [weights, v_t, neighbor_idx, keep,
             out],
            device,
        )
        ctx.save_for_backward(q, k, v, neighbor_idx, rel, bias, keep, lse, out, weights if return_weights else None)
        ctx.return_weights = return_weights
        if return_weights:
            return out, weights
        return out

    @staticmethod
    @once_differentiable  # the backward launches Warp kernels: no graph for a second derivative
    def backward(ctx, grad_out, grad_weights=None):
        q, k, v, neighbor_idx, rel, bias, keep, lse, out, weights = ctx.saved_tensors
        n, h, d = q.shape
        m, kk = k.shape[0], neighbor_idx.shape[1]
        device, dtype = q.device, q.dtype
        scale = _scalar(dtype, 1.0 / math.sqrt(d))
        need = ctx.needs_input_grad
        grad_out = grad_out.contiguous() if grad_out is not None else torch.zeros_like(out)
        has_gw = ctx.return_weights and grad_weights is not None
        delta = (grad_out * out).sum(-1)  # (N, H): sum_c P_c dP_c = dout . out
        if has_gw:
            grad_weights = grad_weights.contiguous()
            delta = delta + (weights * grad_weights).sum(-1)  # the weights' own gradient term
        else:
            grad_weights = _dummy(q, 3)
        want_rel = rel is not None and need[4]
        want_bias = bias is not None and need[5]
        rel_t = rel if rel is not None else _dummy(q, 4)
        bias_t = bias if bias is not None else _dummy(q, 3)
        k_t = k if m > 0 else _dummy(q, 3)
        v_t = v if m > 0 else _dummy(q, 3)
        prob = torch.empty((n, h, kk), dtype=dtype, device=device)
        dscore = torch.empty((n, h, kk), dtype=dtype, device=device)
        grad_rel = torch.empty((n, kk, h, d), dtype=dtype, device=device) if want_rel else _dummy(q, 4)
        grad_bias = torch.empty((n, kk, h), dtype=dtype, device=device) if want_bias else _dummy(q, 3)
        runtime.launch(
            kern.attention_backward_rows, (n, kk, h),
            [q, k_t, v_t, rel_t,
             bias_t, neighbor_idx, keep, lse,
             grad_out, grad_weights, delta, int(rel is not None), int(bias is not None), int(has_gw),
             int(want_rel), int(want_bias), scale, prob, dscore,
             grad_rel, grad_bias],
            device,
        )
        grad_q = grad_k = grad_v = None
        if need[0]:
            grad_q = torch.empty((n, h, d), dtype=dtype, device=device)
            runtime.launch(
                kern.attention_grad_q, (n, h, d),
                [k_t, rel_t, neighbor_idx,
                 keep, dscore, int(rel is not None), scale,
                 grad_q],
                device,
            )
        if need[1] or need[2]:
            starts, slots = key_slot_lists(neighbor_idx, m)
            grad_k = torch.empty((m, h, d), dtype=dtype, device=device)
            grad_v = torch.empty((m, h, d), dtype=dtype, device=device)
            runtime.launch(
                kern.attention_grad_kv, (m, h, d),
                [q, grad_out, prob, dscore,
                 starts, slots, kk, scale, grad_k,
                 grad_v],
                device,
            )
        return (grad_q, grad_k if need[1] else None, grad_v if need[2] else None, None,
                grad_rel if want_rel else None, grad_bias if want_bias else None, None, None)


def masked_local_attention(q, k, v, neighbor_idx, rel=None, bias=None, mask=None, return_weights=False):
    """Warp implementation of :func:`miretr_fast.ops.masked_local_attention` (validated inputs)."""
    contig = [t.contiguous() if t is not None else None for t in (q, k, v, neighbor_idx, rel, bias, mask)]
    return MaskedLocalAttentionFunction.apply(*contig, return_weights)
