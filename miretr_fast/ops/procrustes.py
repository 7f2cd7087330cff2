"""Public ``weighted_procrustes``: validation, padded-to-segment conversion and backend dispatch."""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch


def _host_checks(src: object, ref: object, weights: object, lengths: object):
    """Everything that needs no data: types, shapes, dtypes, devices (no device-to-host read)."""
    src = check.float_tensor(src, "src", (None, 3) if lengths is not None else (None, None, 3), finite=False)
    ref = check.float_tensor(ref, "ref", tuple(src.shape), finite=False)
    check.same_dtype(src.dtype, ref=ref)
    check.same_device(src.device, ref=ref)
    weights = check.float_tensor(weights, "weights", tuple(src.shape[:-1]), finite=False)
    check.same_dtype(src.dtype, weights=weights)
    check.same_device(src.device, weights=weights)
    return src, ref, weights


def _lengths_tensor(lengths: object, device: torch.device) -> torch.Tensor:
    """Host-side checks of ``lengths`` (type, integer dtype, 1-D) without reading device data; a Python
    sequence is checked fully on the host. Values on the device are checked by the backend's kernel."""
    if isinstance(lengths, (list, tuple)):
        return None  # small host data: the full check (no device read) is cheap
    lengths = check.tensor(lengths, "lengths")
    if lengths.dtype not in check.INT_DTYPES:
        raise TypeError(f"lengths must be an integer tensor, got {lengths.dtype}")
    if lengths.dim() != 1:
        raise ValueError(f"lengths must be 1-D (one size per cloud), got shape {tuple(lengths.shape)}")
    return lengths.to(device=device, dtype=torch.int64)


def correspondences(src: object, ref: object, weights: object, lengths: object):
    """Validate a correspondence batch; returns flat (P, 3), (P, 3), (P,) tensors and (C,) int64 lengths.

    Two forms: stacked segments ``src``/``ref`` (P, 3), ``weights`` (P,), ``lengths`` (C,); or padded
    ``src``/``ref`` (C, P, 3), ``weights`` (C, P) with ``lengths=None`` (every candidate has P slots; padding
    is given weight 0). Weights must be finite and >= 0.
    """
    src, ref, weights = _host_checks(src, ref, weights, lengths)
    for name, x in (("src", src), ("ref", ref), ("weights", weights)):
        check.float_tensor(x, name, tuple(x.shape))  # finiteness (one device-to-host read each)
    if weights.numel() > 0 and check.values_checked() and bool((weights < 0).any()):
        raise ValueError("weights must be non-negative")
    if lengths is None:
        c, p = src.shape[0], src.shape[1]
        lengths = torch.full((c,), p, dtype=torch.int64, device=src.device)
        return src.reshape(c * p, 3), ref.reshape(c * p, 3), weights.reshape(c * p), lengths
    lengths = check.lengths(lengths, "lengths", src.shape[0], src.device)
    return src, ref, weights, lengths


def correspondences_deferred(src: object, ref: object, weights: object, lengths: object):
    """Like :func:`correspondences` but only the data-free checks: returns flat src, ref, weights, lengths
    ((C,) int64 on the device, or None for the padded form) and the padded stride (0 for segments). The
    caller's backend must check the data (finite, weights >= 0, lengths >= 0 summing to P) itself."""
    src, ref, weights = _host_checks(src, ref, weights, lengths)
    if lengths is None:
        c, p = src.shape[0], src.shape[1]
        return src.reshape(c * p, 3), ref.reshape(c * p, 3), weights.reshape(c * p), None, p
    lt = _lengths_tensor(lengths, src.device)
    if lt is None:
        lt = check.lengths(lengths, "lengths", src.shape[0], src.device)
    return src, ref, weights, lt, 0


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
    src, ref, weights = _host_checks(src, ref, weights, lengths)
    impl = dispatch(backend, src.device, "procrustes", "weighted_procrustes")
    unchecked = check.device_checked_entry(impl)
    if unchecked is not None:
        # the backend validates the data inside its own kernel (one device-to-host read per call)
        src, ref, weights, lengths, stride = correspondences_deferred(src, ref, weights, lengths)
        r, t, valid = unchecked(src, ref, weights, lengths, stride)
    else:
        src, ref, weights, lengths = correspondences(src, ref, weights, lengths)
        r, t, valid = impl(src, ref, weights, lengths)
    return (r, t, valid) if return_valid else (r, t)
