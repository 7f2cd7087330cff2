"""KPConv-FPN building blocks (released-code-notes, section 3): unary, simple, bottleneck and strided
bottleneck blocks, and nearest upsampling. GroupNorm(32) and LeakyReLU(0.1) throughout (one
:func:`miretr_fast.ops.group_norm` call where the activation follows the norm), no biases.

Point features are (N, C) tensors of a stacked batch. Blocks take the pyramid's neighbour tensors as
:func:`miretr_fast.ops.precompute_pyramid` lays them out per stage: ``neighbors[l]`` (conv, queries = supports
= stage l), ``subsampling[l]`` (queries = stage l + 1, supports = stage l) and ``upsampling[l]`` (queries =
stage l, supports = stage l + 1), all padded with the support count.

Every block also takes optional row masks ((rows,) bool, the ``valid`` / ``s_valid`` / ``q_valid`` arguments)
for a padded layout (:mod:`miretr_fast.model.backbone_graphs`): the GroupNorm statistics then run over the
marked rows only (:func:`miretr_fast.ops.group_norm`'s ``valid``). Without them (the default) the
blocks are the authors' over all rows.
"""
from __future__ import annotations

import torch
from torch import nn

from miretr_fast import ops
from .kpconv import KPConv

NEGATIVE_SLOPE = 0.1


class GroupNorm(nn.Module):
    """GroupNorm over point features: (N, C) is normalised as the authors' (1, C, N), optionally followed by
    LeakyReLU (``negative_slope``; fused into the Warp kernels of :func:`miretr_fast.ops.group_norm`).

    Per group, the mean and biased variance over all N points and the group's channels, exactly GroupNorm's,
    then the per-channel affine, on the (N, C) layout: ``nn.GroupNorm`` on the transposed (1, C, N) view first
    copies it to contiguous memory and hands back a transposed result that the next KPConv copies again. The
    parameters stay those of the wrapped ``nn.GroupNorm`` (``norm.weight``, ``norm.bias``), so checkpoints are
    unchanged. Input (N, C) float (and optionally ``valid`` (N,) bool: statistics over those rows only), output
    (N, C) contiguous.
    """

    def __init__(self, num_groups: int, num_channels: int, negative_slope: float | None = None):
        super().__init__()
        if num_channels % num_groups != 0:
            raise ValueError(f"num_channels={num_channels} must be divisible by num_groups={num_groups}")
        self.norm = nn.GroupNorm(num_groups, num_channels)
        self.negative_slope = negative_slope

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        gn = self.norm
        return ops.group_norm(x, gn.weight, gn.bias, gn.num_groups, gn.eps, self.negative_slope, valid=valid)


class UnaryBlock(nn.Module):
    """Linear (no bias) + optional GroupNorm + optional LeakyReLU(0.1): (N, C_in) -> (N, C_out)."""

    def __init__(self, in_channels: int, out_channels: int, group_norm: int | None = 32, has_relu: bool = True,
                 bias: bool = False):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels, bias=bias)
        slope = NEGATIVE_SLOPE if has_relu else None
        self.norm = GroupNorm(group_norm, out_channels, slope) if group_norm else nn.Identity()
        self.act = nn.LeakyReLU(NEGATIVE_SLOPE) if has_relu and not group_norm else nn.Identity()  # else fused

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        y = self.mlp(x)
        if isinstance(self.norm, GroupNorm):
            y = self.norm(y, valid)
        return self.act(y)


class SimpleBlock(nn.Module):
    """KPConv + GroupNorm + LeakyReLU(0.1) (MIRETR's first block, 1 -> 64).

    Forward: ``(features (S, C_in), q_points (M, 3), s_points (S, 3), neighbor_idx (M, H), valid (M,) bool
    or None) -> (M, C_out)``.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, group_norm: int = 32,
                 kernel_size: int = 15, seed: int = 0):
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, radius, sigma, kernel_size, seed=seed)
        self.norm = GroupNorm(group_norm, out_channels, NEGATIVE_SLOPE)  # LeakyReLU fused

    def forward(self, features, q_points, s_points, neighbor_idx, valid=None):
        return self.norm(self.conv(features, q_points, s_points, neighbor_idx), valid)


class ResnetBottleneckBlock(nn.Module):
    """Bottleneck residual block (``resnetb``; ``strided=True`` gives ``resnetb_strided``).

    Main path: unary in -> out/4 (identity when in == out/4), KPConv out/4 -> out/4 + GroupNorm + LeakyReLU,
    unary out/4 -> out without activation. Shortcut: max-pool of the input over ``neighbor_idx`` when strided,
    then a unary in -> out without activation when in != out. Sum, then LeakyReLU(0.1). A strided block uses
    the finer stage's radius and sigma, with ``neighbor_idx`` = that stage's ``subsampling`` indices.

    Forward: ``(features (S, C_in), q_points (M, 3), s_points (S, 3), neighbor_idx (M, H), s_valid (S,) and
    q_valid (M,) bool or None) -> (M, C_out)``; without stride, q_points is s_points (M = S).
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, group_norm: int = 32,
                 strided: bool = False, kernel_size: int = 15, seed: int = 0):
        super().__init__()
        if out_channels % 4 != 0:
            raise ValueError(f"out_channels must be divisible by 4 (bottleneck width), got {out_channels}")
        mid = out_channels // 4
        self.strided = bool(strided)
        self.unary1 = UnaryBlock(in_channels, mid, group_norm) if in_channels != mid else nn.Identity()
        self.conv = KPConv(mid, mid, radius, sigma, kernel_size, seed=seed)
        self.norm_conv = GroupNorm(group_norm, mid, NEGATIVE_SLOPE)  # LeakyReLU fused
        self.unary2 = UnaryBlock(mid, out_channels, group_norm, has_relu=False)
        self.shortcut = (UnaryBlock(in_channels, out_channels, group_norm, has_relu=False)
                         if in_channels != out_channels else nn.Identity())
        self.act = nn.LeakyReLU(NEGATIVE_SLOPE)

    def forward(self, features, q_points, s_points, neighbor_idx, s_valid=None, q_valid=None):
        x = features if isinstance(self.unary1, nn.Identity) else self.unary1(features, s_valid)
        x = self.norm_conv(self.conv(x, q_points, s_points, neighbor_idx), q_valid)
        x = self.unary2(x, q_valid)
        shortcut = ops.max_pool(features, neighbor_idx) if self.strided else features
        if not isinstance(self.shortcut, nn.Identity):
            shortcut = self.shortcut(shortcut, q_valid)
        return self.act(x + shortcut)


def nearest_upsample(features: torch.Tensor, upsampling_idx: torch.Tensor) -> torch.Tensor:
    """(S, C) coarse features -> (M, C) fine ones: each fine point copies its nearest coarse point (column 0
    of ``upsampling_idx`` (M, H)); see :func:`miretr_fast.ops.nearest_upsample`."""
    return ops.nearest_upsample(features, upsampling_idx)


class NearestUpsampleBlock(nn.Module):
    """Module form of :func:`nearest_upsample` (``forward(features, upsampling_idx)``)."""

    def forward(self, features: torch.Tensor, upsampling_idx: torch.Tensor) -> torch.Tensor:
        return nearest_upsample(features, upsampling_idx)
