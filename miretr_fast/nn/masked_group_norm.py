"""GroupNorm over the valid rows of a padded (N, C) feature tensor (the backbone's CUDA-graph layout).

:func:`miretr_fast.ops.group_norm` normalises over every row it is given. A padded layout
(:mod:`miretr_fast.model.backbone_graphs`) appends rows that belong to no point; their features must not enter
the statistics, and how many there are changes from scene to scene while the tensor shapes stay fixed. So the
statistics here run over the rows ``valid`` marks, with the count read on the device: same shapes, no
host synchronisation, whatever the number of valid rows. Plain torch (both backends, autograd), two passes
(mean, then the centred variance), so it matches the unpadded op to float rounding.
"""
from __future__ import annotations

import torch


def masked_group_norm(x: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                      num_groups: int, eps: float = 1e-5, negative_slope: float | None = None) -> torch.Tensor:
    """GroupNorm (+ optional LeakyReLU) of the rows of ``x`` where ``valid`` is True.

    Per group of C / G channels: mean and biased variance over the valid rows and the group's channels, then
    ``y = (x - mean) / sqrt(var + eps) * weight + bias`` per channel, as :func:`miretr_fast.ops.group_norm`
    on ``x[valid]``. Invalid rows come out as ``bias`` (then the activation): finite, whatever they held
    (NaN included), and they take no part in the statistics or their gradients.

    Args:
        x: (N, C) float32/float64 features. Differentiable.
        valid: (N,) bool, at least one True for meaningful statistics (none gives ``bias`` everywhere).
        weight, bias: (C,) affine parameters. Differentiable.
        num_groups: G dividing C.
        eps: variance floor.
        negative_slope: None or the LeakyReLU slope.
    Returns:
        (N, C), the dtype of ``x``.
    """
    if x.dim() != 2 or valid.shape != (x.shape[0],) or valid.dtype != torch.bool:
        raise ValueError(f"expected x (N, C) and valid (N,) bool, got {tuple(x.shape)} and "
                         f"{tuple(valid.shape)} {valid.dtype}")
    n, c = x.shape
    if c % num_groups != 0:
        raise ValueError(f"num_groups={num_groups} must divide the {c} channels")
    keep = valid.view(n, 1, 1)
    xg = torch.where(keep, x.view(n, num_groups, c // num_groups), 0.0)
    count = valid.sum().clamp_min(1).to(x.dtype) * (c // num_groups)
    mean = xg.sum((0, 2), keepdim=True) / count  # (1, G, 1)
    centred = torch.where(keep, xg - mean, 0.0)
    var = (centred * centred).sum((0, 2), keepdim=True) / count
    y = torch.addcmul(bias, (centred * torch.rsqrt(var + eps)).view(n, c), weight)
    return y if negative_slope is None else torch.nn.functional.leaky_relu(y, negative_slope)
