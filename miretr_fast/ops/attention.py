"""Public ``masked_local_attention``: validation and backend dispatch."""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch


def masked_local_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    neighbor_idx: torch.Tensor,
    rel: torch.Tensor | None = None,
    bias: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    return_weights: bool = False,
    *,
    backend: str | None = None,
):
    """Multi-head attention of each query over its K listed neighbours (the kNN local attention of MIRETR).

    ``score[i, h, c] = q[i, h] . (k[j, h] + rel[i, c, h]) / sqrt(D) + bias[i, c, h]`` with ``j =
    neighbor_idx[i, c]``; a softmax over the slots c that are valid (``j < M``) and kept by ``mask``; ``out[i, h]
    = sum_c w[i, h, c] v[j, h]``. A row whose valid neighbours are all masked attends to all its valid
    neighbours (as the authors' code does); a row without any valid neighbour outputs zeros and zero weights.
    Padded (and, in a row that is not fully masked, masked) slots get weight exactly 0.

    Args:
        q: (N, H, D) float32/float64 queries.
        k, v: (M, H, D) keys and values, same dtype and device (M may differ from N).
        neighbor_idx: (N, K) integer, values in [0, M]; M is the padding index.
        rel: optional (N, K, H, D) term added to the gathered keys (the geometric embedding r_ij W^R).
        bias: optional (N, K, H) additive score bias.
        mask: optional (N, K) bool, True = attend.
        return_weights: also return the attention weights.
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        ``out`` (N, H, D), and with ``return_weights`` also ``weights`` (N, H, K), both in the dtype of q.
        Differentiable in q, k, v, rel and bias (also through the weights). Values are not checked for NaN/inf
        (they propagate as usual); a ``-inf`` bias on every kept slot of a row gives NaN, as in torch.

    Under ``torch.compile``: pass ``backend`` explicitly (resolving the default reads a ``ContextVar``, which
    TorchDynamo cannot trace: a graph break); dynamo then guards on the name. The warp backend runs as the
    custom op ``miretr_fast::masked_local_attention_fwd`` (see :mod:`miretr_fast.bindings.attention`), which
    checks the neighbour index range at run time; the torch backend is traced as it is and skips that check
    while compiling (it reads the data), so an out-of-range index there is torch's own indexing error.
    ``return_weights=True`` with the warp backend runs eagerly, outside the compiled graph.
    """
    q = check.float_tensor(q, "q", (None, None, None), finite=False)
    n, h, d = q.shape
    if h < 1 or d < 1:
        raise ValueError(f"q must have at least one head and one channel, got shape {tuple(q.shape)}")
    k = check.float_tensor(k, "k", (None, h, d), finite=False)
    v = check.float_tensor(v, "v", (k.shape[0], h, d), finite=False)
    m = k.shape[0]
    check.tensor(neighbor_idx, "neighbor_idx")
    if neighbor_idx.dim() != 2 or neighbor_idx.shape[0] != n:
        raise ValueError(f"neighbor_idx must have shape ({n}, K), got {tuple(neighbor_idx.shape)}")
    kk = neighbor_idx.shape[1]
    neighbor_idx = check.index_tensor(neighbor_idx, "neighbor_idx", (n, kk), m)
    if rel is not None:
        rel = check.float_tensor(rel, "rel", (n, kk, h, d), finite=False)
    if bias is not None:
        bias = check.float_tensor(bias, "bias", (n, kk, h), finite=False)
    if mask is not None:
        mask = check.bool_tensor(mask, "mask", (n, kk))
    if not isinstance(return_weights, bool):
        raise TypeError(f"return_weights must be a bool, got {type(return_weights).__name__}")
    check.same_dtype(q.dtype, k=k, v=v, rel=rel, bias=bias)
    check.same_device(q.device, k=k, v=v, neighbor_idx=neighbor_idx, rel=rel, bias=bias, mask=mask)
    impl = dispatch(backend, q.device, "attention", "masked_local_attention")
    return impl(q, k, v, neighbor_idx, rel, bias, mask, return_weights)
