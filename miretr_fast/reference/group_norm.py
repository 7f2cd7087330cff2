"""GroupNorm (+ optional LeakyReLU) over (N, C) point features: the torch reference."""
from __future__ import annotations

import os

import torch

#: How the statistics are computed (same math, different kernels; env MIRETR_FAST_GROUP_NORM):
#: ``"batch_norm"`` -- one batch norm of the (N, G, C / G) view (one op; on CUDA torch's batch-norm statistics
#: kernel runs one block per group over strided rows: 5 ms of GPU time per bin-scene register call on an H100,
#: run 16); ``"channels"`` -- per-channel mean and variance over the points (one coalesced column reduction),
#: combined per group by the law of total variance, then one fused multiply-add.
STATS = os.environ.get("MIRETR_FAST_GROUP_NORM", "batch_norm")
if STATS not in ("batch_norm", "channels"):
    raise ValueError(f"MIRETR_FAST_GROUP_NORM={STATS!r}: expected 'batch_norm' or 'channels'")


def _by_batch_norm(x, weight, bias, g, eps):
    n, c = x.shape
    # torch.batch_norm, not F.batch_norm: that refuses a single value per channel, which GroupNorm allows
    y = torch.batch_norm(x.reshape(n, g, c // g), None, None, None, None, True, 0.0, eps,
                         torch.backends.cudnn.enabled).view(n, c)
    return torch.addcmul(bias, y, weight)


def _by_channels(x, weight, bias, g, eps):
    c = x.shape[1]
    var_c, mean_c = torch.var_mean(x, 0, correction=0)  # (C,) each
    spread, mean = torch.var_mean(mean_c.view(g, c // g), 1, correction=0, keepdim=True)
    var = var_c.view(g, c // g).mean(1, keepdim=True).add_(spread)  # (G, 1): within + between channels
    scale = weight.view(g, c // g) * var.add_(eps).rsqrt_()
    shift = torch.addcmul(bias.view(g, c // g), mean, scale, value=-1.0)
    return torch.addcmul(shift.view(c), x, scale.view(c))


def _over_valid_rows(x, valid, weight, bias, g, eps):
    """The statistics over the rows ``valid`` marks, their count read on the device (no host read, fixed
    shapes: the padded layout of CUDA-graph replays); two passes (mean, then the centred variance), so it
    matches the unmasked op on ``x[valid]`` to rounding. Invalid rows come out as ``bias``, whatever they hold
    (NaN included), and take no part in the statistics or their gradients."""
    n, c = x.shape
    keep = valid.view(n, 1, 1)
    xg = torch.where(keep, x.view(n, g, c // g), 0.0)
    count = valid.sum().clamp_min(1).to(x.dtype) * (c // g)
    mean = xg.sum((0, 2), keepdim=True) / count  # (1, G, 1)
    centred = torch.where(keep, xg - mean, 0.0)
    var = (centred * centred).sum((0, 2), keepdim=True) / count
    return torch.addcmul(bias, (centred * torch.rsqrt(var + eps)).view(n, c), weight)


def group_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, num_groups: int, eps: float,
               negative_slope: float | None, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Per group, the mean and biased variance over the points and the group's channels (GroupNorm's
    statistics, computed as :data:`STATS` says; over the rows ``valid`` (N,) bool marks when given), the
    per-channel affine, then LeakyReLU when a slope is given. (N >= 1, C) in, (N, C) contiguous out."""
    if valid is not None:
        y = _over_valid_rows(x, valid, weight, bias, num_groups, eps)
    else:
        y = (_by_channels if STATS == "channels" else _by_batch_norm)(x, weight, bias, num_groups, eps)
    return y if negative_slope is None else torch.nn.functional.leaky_relu(y, negative_slope)
