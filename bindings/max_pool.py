"""``max_pool`` on Warp (inputs validated by :func:`miretr_fast.ops.max_pool`): one forward launch that also
records the argmax, and a deterministic backward over the transposed neighbour list
(:mod:`miretr_fast.kernels.max_pool`).

The reference gathers an (M, H, C) tensor and its backward scatters the whole of it with ``index_add_``
(~250 us of H100 time per strided block of a bin-scene training step). Here the forward saves only the (M, C)
int32 argmax (support index, S for the padding's zero; ties go to the first slot in list order), and the
backward reuses KPConv's transposed neighbour list (:func:`bindings.kpconv._transpose_neighbors`, a stable
int32 radix sort of the (support, query) pairs) so that one thread per (support, channel) sums its gradient in
query order: no float atomics, bitwise repeatable. No host synchronisation: capturable in a CUDA graph.

``KERNELS`` picks the path: None (the default) the kernels on CUDA and the torch reference on the CPU (Warp's
CPU kernels are serial); True the kernels everywhere; False the reference everywhere.
"""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from miretr_fast.kernels import max_pool as k
from miretr_fast.reference.kpconv import max_pool as _reference
from . import runtime

KERNELS: bool | None = None


class MaxPoolFunction(torch.autograd.Function):
    """(S, C) features, (M, H) int64 neighbour indices in [0, S] -> (M, C); gradient for ``features`` only."""

    @staticmethod
    def forward(ctx, features, neighbor_idx):
        s, c = features.shape
        m = neighbor_idx.shape[0]
        need_grad = ctx.needs_input_grad[0]
        out = torch.empty((m, c), dtype=features.dtype, device=features.device)
        if need_grad:
            argmax = torch.empty((m, c), dtype=torch.int32, device=features.device)
        else:  # inference: no argmax to keep
            argmax = runtime.placeholder(features.device, torch.int32, (1, 1))
        runtime.launch(k.max_pool_forward, (m, c), [features, neighbor_idx, int(need_grad), out, argmax],
                       features.device)
        if need_grad:
            ctx.save_for_backward(neighbor_idx, argmax)
            ctx.num_supports = s
        return out

    @staticmethod
    @once_differentiable  # the backward launches a Warp kernel: no graph for a second derivative
    def backward(ctx, grad_out):
        from .kpconv import _transpose_neighbors  # noqa: PLC0415 - kpconv imports this module

        neighbor_idx, argmax = ctx.saved_tensors
        s, (m, c), h = ctx.num_supports, argmax.shape, neighbor_idx.shape[1]
        if s == 0 or m == 0 or h == 0 or c == 0:  # shapes only (no host read): nothing reaches any support
            return grad_out.new_zeros((s, c)), None
        grad_out = grad_out.contiguous()
        offsets, queries = _transpose_neighbors(neighbor_idx, s)
        grad_features = torch.empty((s, c), dtype=grad_out.dtype, device=grad_out.device)
        runtime.launch(k.max_pool_backward, (s, c), [offsets, queries, argmax, grad_out, grad_features],
                       grad_out.device)
        return grad_features, None


def max_pool(features: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
    """Warp implementation of :func:`miretr_fast.ops.max_pool`: (S, C) float32/float64 features and (M, H)
    int64 indices in [0, S] (S = padding, a zero row) -> (M, C)."""
    kernels = KERNELS
    if kernels is None:
        kernels = features.device.type == "cuda"
    if not kernels:
        return _reference(features, neighbor_idx)
    return MaxPoolFunction.apply(features.contiguous(), neighbor_idx.contiguous())
