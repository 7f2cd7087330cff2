"""GroupNorm (+ optional LeakyReLU) over (N, C) point features: the torch reference."""
from __future__ import annotations

import torch


def group_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, num_groups: int, eps: float,
               negative_slope: float | None) -> torch.Tensor:
    """One batch norm of the (N, G, C / G) view (per group: mean and biased variance over the points and the
    group's channels, GroupNorm's statistics), the per-channel affine, then LeakyReLU when a slope is given."""
    n, c = x.shape
    # torch.batch_norm, not F.batch_norm: that refuses a single value per channel, which GroupNorm allows
    y = torch.batch_norm(x.reshape(n, num_groups, c // num_groups), None, None, None, None, True, 0.0, eps,
                         torch.backends.cudnn.enabled).view(n, c)
    y = torch.addcmul(bias, y, weight)
    return y if negative_slope is None else torch.nn.functional.leaky_relu(y, negative_slope)
