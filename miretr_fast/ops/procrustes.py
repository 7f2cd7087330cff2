"""Public ``weighted_procrustes``: validation, padded-to-segment conversion and backend dispatch."""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch


def correspondences(src: object, ref: object, weights: object, lengths: object):
    """Validate a correspondence batch; returns flat (P, 3), (P, 3), (P,) tensors and (C,) int64 lengths.

    Two forms: stacked segments ``src``/``ref`` (P, 3), ``weights`` (P,), ``lengths`` (C,); or padded
    ``src``/``ref`` (C, P, 3), ``weights`` (C, P) with ``lengths=None`` (every candidate has P slots; padding
    is given weight 0). Weights must be finite and >= 0.
    """
    src = check.float_tensor(src, "src", (None, 3) if lengths is not None else (None, None, 3))
    ref = check.float_tensor(ref, "ref", tuple(src.shape))
    check.same_dtype(src.dtype, ref=ref)
    check.same_device(src.device, ref=ref)
    weights = check.float_tensor(weights, "weights", tuple(src.shape[:-1]))
    check.same_dtype(src.dtype, weights=weights)
    check.same_device(src.device, weights=weights)
    if weights.numel() > 0 and bool((weights < 0).any()):
        raise ValueError("weights must be non-negative")
    if lengths is None:
        c, p = src.shape[0], src.shape[1]
        lengths = torch.full((c,), p, dtype=torch.int64, device=src.device)
        return src.reshape(c * p, 3), ref.reshape(c * p, 3), weights.reshape(c * p), lengths
    lengths = check.lengths(lengths, "lengths", src.shape[0], src.device)
    return src, ref, weights, lengths


def weighted_procrustes(
    src: torch.Tensor,
    ref: torch.Tensor,
    weights: torch.Tensor,
    lengths: torch.Tensor | None = None,
    return_valid: bool = False,
    *,
    backend: str | None = None,
):
    """Exact weighted least-squares rigid transforms of many candidates at once: ref ~ R @ src + t.

    For each candidate (a segment of correspondences) with weights w_i >= 0, minimises
    ``sum_i w_i |R src_i + t - ref_i|^2`` over proper rotations (det R = +1): weighted centroids, centred
    cross-covariance, 3x3 SVD with the reflection fix.

    Args:
        src, ref: (P, 3) stacked correspondences, or (C, P, 3) padded with ``lengths=None``; float32/float64,
            finite, same dtype and device. Differentiable.
        weights: (P,) or (C, P), finite, >= 0 (a negative weight raises ValueError). Differentiable.
        lengths: (C,) integer segment sizes summing to P, or None for the padded form.
        return_valid: also return ``valid``.
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        ``R`` (C, 3, 3) and ``t`` (C, 3) in the dtype of ``src``, and if asked ``valid`` (C,) bool: False where
        a candidate's weights sum to 0 (then R = I, t = 0, zero gradients). Rank-deficient candidates (fewer
        than 3 distinct points, collinear points) are valid and get a finite proper rotation (one of the
        optimal ones); the gradient components about undetermined axes are zero on the warp backend.
    """
    src, ref, weights, lengths = correspondences(src, ref, weights, lengths)
    impl = dispatch(backend, src.device, "procrustes", "weighted_procrustes")
    r, t, valid = impl(src, ref, weights, lengths)
    return (r, t, valid) if return_valid else (r, t)
