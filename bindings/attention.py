"""``masked_local_attention`` on Warp: fused gather/score/softmax kernels with a recomputing backward.

Inputs are validated by :func:`miretr_fast.ops.masked_local_attention`. Saved for the backward: the inputs,
the output, the (N, K) keep flags and the (N, H) logsumexp; the (N, H, K) scores are recomputed. The gradient
into keys and values walks a key -> (query, slot) list built by one stable sort of the neighbour indices, so
it is deterministic (no float atomics). No host synchronisation.

The forward and backward passes are the plain functions :func:`attention_forward` and
:func:`attention_backward`, with two front ends:

* :class:`MaskedLocalAttentionFunction`, a ``torch.autograd.Function``, for eager use (every option, the
  weights included);
* the ``torch.library`` custom ops ``miretr_fast::masked_local_attention_fwd`` / ``..._bwd`` (autograd
  registered through :func:`torch.library.register_autograd`), for ``torch.compile``. TorchDynamo cannot
  trace a Warp launch (it packs ctypes structures and calls into Warp's runtime): an autograd.Function around
  the launches breaks the compiled graph in two at every attention layer, forward and backward, and inductor
  then cannot fuse the projections and LayerNorms around it. A custom op with a fake (shape-only)
  implementation is one opaque node instead: dynamo and AOTAutograd trace through it with fake tensors, inductor
  fuses everything around it, and the Warp kernels run when the compiled graph calls the op.
  :func:`miretr_fast.ops.masked_local_attention` routes to it (:func:`masked_local_attention_traceable`) while
  ``torch.compiler.is_compiling()``. Weights (``return_weights``) stay eager-only: such a call under compile
  runs the autograd.Function outside the graph (a graph break, never a wrong answer).
"""
from __future__ import annotations

import math
from typing import Optional

import torch
from torch.autograd.function import once_differentiable
import warp as wp

from miretr_fast.kernels import attention as kern
from miretr_fast.ops import _validate as _check
from . import runtime

_values_checked = _check.values_checked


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


def attention_forward(q, k, v, neighbor_idx, rel=None, bias=None, mask=None):
    """The Warp forward on contiguous, validated inputs.

    Args:
        q: (N, H, D) float32/float64; k, v: (M, H, D) of q's dtype; neighbor_idx: (N, K) int64 in [0, M]
        (M = padding); rel: optional (N, K, H, D); bias: optional (N, K, H); mask: optional (N, K) bool.
    Returns:
        ``(out (N, H, D), keep (N, K) int32, lse (N, H), weights (N, H, K))``, floats in q's dtype: the
        output, the keep flags and logsumexp the backward needs, and the normalised attention weights.
    """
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
    return out, keep, lse, weights


def attention_backward(q, k, v, neighbor_idx, rel, bias, keep, lse, out, grad_out, need,
                       weights=None, grad_weights=None):
    """The Warp backward of :func:`attention_forward` (contiguous tensors, as it returned or took them).

    Args:
        q, k, v, neighbor_idx, rel, bias: the forward's inputs (rel, bias may be None); keep (N, K) int32,
        lse (N, H), out (N, H, D): the forward's outputs; grad_out: (N, H, D) or None (zeros).
        need: 5 bools, whether the gradients of (q, k, v, rel, bias) are wanted.
        weights, grad_weights: (N, H, K) the forward's weights and their incoming gradient, when the weights
        were returned and used (else None).
    Returns:
        ``(grad_q (N, H, D), grad_k (M, H, D), grad_v (M, H, D), grad_rel (N, K, H, D), grad_bias (N, K, H))``,
        each None when not wanted (or, for rel / bias, absent).
    """
    n, h, d = q.shape
    m, kk = k.shape[0], neighbor_idx.shape[1]
    device, dtype = q.device, q.dtype
    scale = _scalar(dtype, 1.0 / math.sqrt(d))
    grad_out = grad_out.contiguous() if grad_out is not None else torch.zeros_like(out)
    has_gw = weights is not None and grad_weights is not None
    delta = (grad_out * out).sum(-1)  # (N, H): sum_c P_c dP_c = dout . out
    if has_gw:
        grad_weights = grad_weights.contiguous()
        delta = delta + (weights * grad_weights).sum(-1)  # the weights' own gradient term
    else:
        grad_weights = _dummy(q, 3)
    want_rel = rel is not None and need[3]
    want_bias = bias is not None and need[4]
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
    return (grad_q, grad_k if need[1] else None, grad_v if need[2] else None,
            grad_rel if want_rel else None, grad_bias if want_bias else None)


class MaskedLocalAttentionFunction(torch.autograd.Function):
    """Eager autograd front end of :func:`attention_forward` / :func:`attention_backward` (all options)."""

    @staticmethod
    def forward(ctx, q, k, v, neighbor_idx, rel, bias, mask, return_weights):
        out, keep, lse, weights = attention_forward(q, k, v, neighbor_idx, rel, bias, mask)
        ctx.save_for_backward(q, k, v, neighbor_idx, rel, bias, keep, lse, out, weights if return_weights else None)
        ctx.return_weights = return_weights
        if return_weights:
            return out, weights
        return out

    @staticmethod
    @once_differentiable  # the backward launches Warp kernels: no graph for a second derivative
    def backward(ctx, grad_out, grad_weights=None):
        q, k, v, neighbor_idx, rel, bias, keep, lse, out, weights = ctx.saved_tensors
        need = ctx.needs_input_grad
        grads = attention_backward(q, k, v, neighbor_idx, rel, bias, keep, lse, out, grad_out,
                                   (need[0], need[1], need[2], need[4], need[5]),
                                   weights if ctx.return_weights else None, grad_weights)
        grad_q, grad_k, grad_v, grad_rel, grad_bias = grads
        return grad_q, grad_k, grad_v, None, grad_rel, grad_bias, None, None


def _contiguous(*tensors):
    return [t.contiguous() if t is not None else None for t in tensors]


def masked_local_attention(q, k, v, neighbor_idx, rel=None, bias=None, mask=None, return_weights=False):
    """Warp implementation of :func:`miretr_fast.ops.masked_local_attention` (validated inputs)."""
    return MaskedLocalAttentionFunction.apply(*_contiguous(q, k, v, neighbor_idx, rel, bias, mask), return_weights)


# ---------------------------------------------------------------------------------------------- torch.compile
# Custom ops: one opaque node each for dynamo / AOTAutograd / inductor (see the module docstring). They return
# tensors only, so a gradient that is not wanted (or of an absent rel / bias) comes back as an empty (0,) tensor
# and the autograd formula maps it to None.

def _empty(like: torch.Tensor) -> torch.Tensor:
    return like.new_empty((0,))


@torch.library.custom_op("miretr_fast::masked_local_attention_fwd", mutates_args=())
def masked_local_attention_fwd(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, neighbor_idx: torch.Tensor,
                               rel: Optional[torch.Tensor], bias: Optional[torch.Tensor],
                               mask: Optional[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Custom-op forward: q (N, H, D), k, v (M, H, D), neighbor_idx (N, K) int64 in [0, M], rel (N, K, H, D) or
    None, bias (N, K, H) or None, mask (N, K) bool or None -> ``(out (N, H, D), keep (N, K) int32, lse (N, H))``.

    Shapes, dtypes and devices were checked when :func:`miretr_fast.ops.masked_local_attention` was traced; the
    neighbour index range (a read of the data) is checked here, at run time, unless inside
    :func:`miretr_fast.ops.trusted_inputs` (the model's forward), so a bad index is a ValueError under compile
    too, never an out-of-bounds read."""
    if _values_checked():
        _check.index_tensor(neighbor_idx, "neighbor_idx", tuple(neighbor_idx.shape), k.shape[0])
    out, keep, lse, _ = attention_forward(*_contiguous(q, k, v, neighbor_idx, rel, bias, mask))
    return out, keep, lse


@masked_local_attention_fwd.register_fake
def _(q, k, v, neighbor_idx, rel, bias, mask):
    n, h, d = q.shape
    return q.new_empty((n, h, d)), q.new_empty((n, neighbor_idx.shape[1]), dtype=torch.int32), q.new_empty((n, h))


@torch.library.custom_op("miretr_fast::masked_local_attention_bwd", mutates_args=())
def masked_local_attention_bwd(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, neighbor_idx: torch.Tensor,
                               rel: Optional[torch.Tensor], bias: Optional[torch.Tensor], keep: torch.Tensor,
                               lse: torch.Tensor, out: torch.Tensor, grad_out: torch.Tensor, need_q: bool,
                               need_kv: bool, need_rel: bool, need_bias: bool
                               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Custom-op backward of :func:`masked_local_attention_fwd`: its inputs (less the mask), its outputs
    ``keep``, ``lse``, ``out`` and ``grad_out`` (N, H, D) -> ``(grad_q (N, H, D), grad_k (M, H, D),
    grad_v (M, H, D), grad_rel (N, K, H, D), grad_bias (N, K, H))``; a gradient whose ``need_*`` flag is False
    (or of an absent rel / bias) is an empty (0,) tensor."""
    grads = attention_backward(*_contiguous(q, k, v, neighbor_idx, rel, bias, keep, lse, out, grad_out),
                               (need_q, need_kv, need_kv, need_rel, need_bias))
    return tuple(g if g is not None else _empty(q) for g in grads)


@masked_local_attention_bwd.register_fake
def _(q, k, v, neighbor_idx, rel, bias, keep, lse, out, grad_out, need_q, need_kv, need_rel, need_bias):
    n, h, d = q.shape
    m, kk = k.shape[0], neighbor_idx.shape[1]
    return (q.new_empty((n, h, d)) if need_q else _empty(q),
            q.new_empty((m, h, d)) if need_kv else _empty(q),
            q.new_empty((m, h, d)) if need_kv else _empty(q),
            q.new_empty((n, kk, h, d)) if need_rel and rel is not None else _empty(q),
            q.new_empty((n, kk, h)) if need_bias and bias is not None else _empty(q))


def _setup_context(ctx, inputs, output):
    q, k, v, neighbor_idx, rel, bias, _mask = inputs
    out, keep, lse = output
    ctx.mark_non_differentiable(keep, lse)
    ctx.save_for_backward(q, k, v, neighbor_idx, rel, bias, keep, lse, out)


def _backward(ctx, grad_out, _grad_keep, _grad_lse):
    q, k, v, neighbor_idx, rel, bias, keep, lse, out = ctx.saved_tensors
    need = ctx.needs_input_grad
    if grad_out is None:
        grad_out = torch.zeros_like(out)
    grad_q, grad_k, grad_v, grad_rel, grad_bias = masked_local_attention_bwd(
        q, k, v, neighbor_idx, rel, bias, keep, lse, out, grad_out, need[0], need[1] or need[2],
        rel is not None and need[4], bias is not None and need[5])
    return (grad_q if need[0] else None, grad_k if need[1] else None, grad_v if need[2] else None, None,
            grad_rel if rel is not None and need[4] else None, grad_bias if bias is not None and need[5] else None,
            None)


masked_local_attention_fwd.register_autograd(_backward, setup_context=_setup_context)


@torch.compiler.disable
def _with_weights(q, k, v, neighbor_idx, rel, bias, mask):
    """Eager (a graph break under compile): the custom ops do not return the weights."""
    return masked_local_attention(q, k, v, neighbor_idx, rel, bias, mask, True)


def masked_local_attention_traceable(q, k, v, neighbor_idx, rel=None, bias=None, mask=None, return_weights=False):
    """:func:`masked_local_attention` through the custom ops: the entry
    :func:`miretr_fast.ops.masked_local_attention` takes while ``torch.compiler.is_compiling()`` (same
    arguments, same results; with ``return_weights`` it runs eagerly, outside the graph)."""
    if return_weights:
        return _with_weights(q, k, v, neighbor_idx, rel, bias, mask)
    return masked_local_attention_fwd(q, k, v, neighbor_idx, rel, bias, mask)[0]


masked_local_attention.traceable = masked_local_attention_traceable
