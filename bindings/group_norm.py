"""``group_norm`` on Warp (inputs validated by :func:`miretr_fast.ops.group_norm`): float64 partial sums over
chunks x groups threads, one torch sum over the chunks, the group statistics, and one fused normalise + affine +
LeakyReLU pass (:mod:`miretr_fast.kernels.group_norm`). The backward (three kernels and a torch sum,
deterministic: no float atomics) sums d bias and d weight per channel over row chunks, derives the per-group
means of d xhat and d xhat * xhat from them (sum_c w_c d bias_c, sum_c w_c d weight_c) and writes dx in one
pass, from the saved per-group mean and 1 / std and the recomputed pre-activation. With a row mask (``valid``) the statistics and the input gradient
cover the valid rows only (:mod:`miretr_fast.kernels.group_norm`); the count stays on the device.

``KERNELS`` picks the path: False (the default) the torch reference everywhere; True the Warp kernels everywhere;
None the kernels on CUDA only for a call autograd will differentiate (grad mode on and an input that requires
grad), the reference otherwise. In a training step torch's batch-norm kernels, which the reference runs on the
(N, G, C / G) view, take ~14 ms of GPU time per bin-scene step, 8.8 ms of it in the backward (run 35, H200:
they reduce per batch-norm channel, here the G = 32 groups, too few to fill the GPU); but the step is bound by
host time, and the kernels' seven launches per layer cost more of it than the reference's aten ops: in run 36
(H200, side by side) the step took 142.0 ms with None against 127.7 ms with the reference (bench label
``warp-gn-kernels``). In ``register`` (no grad), run 17 (H200): 55.6 ms with the kernels against 54.2 ms
without. On the CPU Warp's kernels are serial and torch's batch norm is not.

``MASKED_KERNELS`` picks the path of the masked calls (``valid`` given: the padded layout that the backbone's CUDA
graphs replay, where a launch costs no host time, only its GPU time): None (the default) the kernels on CUDA and
the reference on the CPU, True / False the kernels / the reference everywhere. The reference's masked form is
~13 torch ops forward and ~25 backward per layer over the whole (N, C) tensor; the kernels make 3 and 4 passes.
"""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from miretr_fast.kernels import group_norm as k
from miretr_fast.reference.group_norm import group_norm as _reference
from . import runtime
from .runtime import scalar

KERNELS: bool | None = False
MASKED_KERNELS: bool | None = None
#: Elements a partial-sum thread adds (chunks = rows / (this / group size), at most MAX_CHUNKS); the chunks'
#: sums are then added by one torch column reduction.
ELEMENTS_PER_THREAD = 64
MAX_CHUNKS = 4096


def chunk_rows(n: int, group_size: int) -> int:
    """Rows per statistics chunk for N rows and groups of ``group_size`` channels."""
    rows = max(1, ELEMENTS_PER_THREAD // group_size)
    return max(rows, -(-n // MAX_CHUNKS))


def _mask_args(x: torch.Tensor, valid: torch.Tensor | None) -> tuple[torch.Tensor, int]:
    """(the uint8 mask the kernels read, masked flag); without a mask a one-byte placeholder they never read."""
    if valid is None:
        return torch.empty(1, dtype=torch.uint8, device=x.device), 0
    return valid.contiguous().view(torch.uint8), 1


def statistics(x: torch.Tensor, num_groups: int, eps: float, valid: torch.Tensor | None = None) -> torch.Tensor:
    """(G, 3): per group (mean, 1 / sqrt(var + eps), element count) of (N, C) x, N >= 1, over the rows
    ``valid`` (N,) bool marks (all rows when None): two launches and a torch column sum."""
    n, c = x.shape
    group_size = c // num_groups
    rows = chunk_rows(n, group_size)
    chunks = -(-n // rows)
    partial = torch.empty((chunks, num_groups, 3), dtype=torch.float64, device=x.device)
    stats = torch.empty((num_groups, 3), dtype=x.dtype, device=x.device)
    mask, masked = _mask_args(x, valid)
    runtime.launch(k.group_partials, (chunks, num_groups), [x, mask, masked, group_size, rows, partial], x.device)
    runtime.launch(k.group_stats, num_groups, [partial.sum(0), scalar(eps, x.dtype), stats], x.device)
    return stats


class GroupNormFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, num_groups: int, eps: float, negative_slope, valid=None):
        x, w, b = x.detach().contiguous(), weight.detach().contiguous(), bias.detach().contiguous()
        stats = statistics(x, num_groups, eps, valid)
        y = torch.empty_like(x)
        mask, masked = _mask_args(x, valid)
        runtime.launch(k.group_apply, x.shape,
                       [x, mask, masked, stats, w, b, x.shape[1] // num_groups, int(negative_slope is not None),
                        scalar(negative_slope or 0.0, x.dtype), y], x.device)
        ctx.save_for_backward(x, w, b, stats, mask)
        ctx.masked = masked
        ctx.num_groups, ctx.negative_slope = num_groups, negative_slope
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, dy):
        x, weight, bias, stats, mask = ctx.saved_tensors
        n, c = x.shape
        g, slope = ctx.num_groups, ctx.negative_slope
        dy = dy.contiguous()
        group_size = c // g
        act, wslope = int(slope is not None), scalar(slope or 0.0, x.dtype)
        rows = chunk_rows(n, 1)  # per-channel sums: ELEMENTS_PER_THREAD rows per thread, at most MAX_CHUNKS
        chunks = -(-n // rows)
        partial = torch.empty((3, chunks, c), dtype=x.dtype, device=x.device)
        runtime.launch(k.channel_grad_partials, (chunks, c),
                       [x, mask, ctx.masked, dy, stats, weight, bias, group_size, act, wslope, rows, partial],
                       x.device)
        d_bias = torch.empty(c, dtype=x.dtype, device=x.device)
        d_weight = torch.empty(c, dtype=x.dtype, device=x.device)
        coefs = torch.empty((g, 2), dtype=x.dtype, device=x.device)
        runtime.launch(k.group_grad_sums, g, [partial.sum(1), weight, stats, group_size, d_bias, d_weight, coefs],
                       x.device)
        d_x = None
        if ctx.needs_input_grad[0]:
            d_x = torch.empty_like(x)
            runtime.launch(k.group_input_grad, (n, c),
                           [x, mask, ctx.masked, dy, stats, weight, bias, coefs, group_size, act, wslope, d_x],
                           x.device)
        return (d_x, d_weight if ctx.needs_input_grad[1] else None, d_bias if ctx.needs_input_grad[2] else None,
                None, None, None, None)


def group_norm(x, weight, bias, num_groups: int, eps: float, negative_slope, valid=None):
    """(N, C) GroupNorm (+ LeakyReLU), over the ``valid`` rows when given; see :func:`miretr_fast.ops.group_norm`."""
    if valid is not None:
        kernels = x.device.type == "cuda" if MASKED_KERNELS is None else MASKED_KERNELS
    else:
        kernels = KERNELS
        if kernels is None:
            kernels = x.device.type == "cuda" and torch.is_grad_enabled() and (
                x.requires_grad or weight.requires_grad or bias.requires_grad)
    if not kernels:
        return _reference(x, weight, bias, num_groups, eps, negative_slope, valid)
    return GroupNormFunction.apply(x, weight, bias, num_groups, eps, negative_slope, valid)
