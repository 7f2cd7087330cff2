"""Public ``kpconv``, ``max_pool`` and ``nearest_upsample``: validation and backend dispatch."""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch


def kpconv(
    q_points: torch.Tensor,
    s_points: torch.Tensor,
    neighbor_idx: torch.Tensor,
    features: torch.Tensor,
    kernel_points: torch.Tensor,
    weights: torch.Tensor,
    sigma: float,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Rigid kernel point convolution (KPConv) with linear influence and sum aggregation.

    ``out[i] = sum_j sum_k h_ijk * features[idx[i, j]] @ weights[k] / n_i`` with
    ``h_ijk = max(0, 1 - |s_points[idx[i, j]] - q_points[i] - kernel_points[k]| / sigma)`` and ``n_i`` the
    number of valid neighbours of query i whose feature row sums to > 0, at least 1. Padding slots
    (index ``S``) contribute nothing.

    Args:
        q_points: (M, 3) float32/float64 query coordinates, finite.
        s_points: (S, 3) support coordinates, same dtype and device, finite.
        neighbor_idx: (M, H) integer indices into ``s_points``, values in [0, S]; S = padding.
        features: (S, C_in) support features, same dtype. Differentiable.
        kernel_points: (K, 3) kernel point offsets, already scaled to the conv radius, finite.
        weights: (K, C_in, C_out) kernel weights, same dtype. Differentiable.
        sigma: influence extent, a finite float > 0.
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        (M, C_out) with the dtype and device of ``features``. No gradient flows to coordinates or sigma.
    """
    q_points = check.points(q_points, "q_points")
    s_points = check.points(s_points, "s_points")
    dtype, device = q_points.dtype, q_points.device
    features = check.float_tensor(features, "features", (s_points.shape[0], None), finite=False)
    kernel_points = check.float_tensor(kernel_points, "kernel_points", (None, 3))
    weights = check.float_tensor(weights, "weights", (kernel_points.shape[0], features.shape[1], None), finite=False)
    check.same_device(device, s_points=s_points, features=features, kernel_points=kernel_points, weights=weights)
    check.same_dtype(dtype, s_points=s_points, features=features, kernel_points=kernel_points, weights=weights)
    if kernel_points.shape[0] < 1:
        raise ValueError("kernel_points must hold at least one kernel point, got shape (0, 3)")
    if features.shape[1] < 1:
        raise ValueError(f"features must have at least one channel, got shape {tuple(features.shape)}")
    neighbor_idx = check.index_tensor(neighbor_idx, "neighbor_idx", (q_points.shape[0], None), s_points.shape[0])
    check.same_device(device, neighbor_idx=neighbor_idx)
    sigma = check.positive_float(sigma, "sigma")
    impl = dispatch(backend, device, "kpconv", "kpconv")
    return impl(q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma)


def _features_and_index(features, index, index_name: str, min_columns: int):
    features = check.float_tensor(features, "features", (None, None), finite=False)
    index = check.index_tensor(index, index_name, (None, None), features.shape[0])
    check.same_device(features.device, **{index_name: index})
    if index.shape[1] < min_columns:
        raise ValueError(f"{index_name} must have at least {min_columns} column(s), got shape {tuple(index.shape)}")
    return features, index


def max_pool(features: torch.Tensor, neighbor_idx: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """Max over each query's neighbours' features (the strided blocks' shortcut).

    Padding slots (index S) read a zero row, as the authors' shadow row does, so a query with any padding
    slot gets ``max(0, ...)`` per channel, and one with only padding gets zeros.

    Args:
        features: (S, C) float32/float64 support features. Differentiable (the gradient goes to the argmax).
        neighbor_idx: (M, H) integer indices in [0, S]; S = padding.

    Returns:
        (M, C) with the dtype of ``features``.
    """
    features, neighbor_idx = _features_and_index(features, neighbor_idx, "neighbor_idx", 0)
    return dispatch(backend, features.device, "kpconv", "max_pool")(features, neighbor_idx)


def nearest_upsample(features: torch.Tensor, upsampling_idx: torch.Tensor, *, backend: str | None = None) -> torch.Tensor:
    """Nearest-neighbour upsampling: each query copies the features of its first (closest) neighbour.

    Args:
        features: (S, C) float32/float64 coarse features. Differentiable.
        upsampling_idx: (M, H) integer indices in [0, S], closest first; only column 0 is used. A padding
            index S reads a zero row.

    Returns:
        (M, C) with the dtype of ``features``.
    """
    features, upsampling_idx = _features_and_index(features, upsampling_idx, "upsampling_idx", 1)
    return dispatch(backend, features.device, "kpconv", "nearest_upsample")(features, upsampling_idx)
