"""The KPConv layer and its kernel point disposition.

The authors load a fixed 15-point disposition with a centre point (``k_015_center_3D.ply``, produced by
KPConv's repulsion optimiser). We generate an equivalent one ourselves: :func:`kernel_disposition` runs a
small deterministic repulsion optimisation inside the unit ball with the centre fixed at the origin, and
rescales it the way KPConv's optimiser does (mean radius of the non-centre points = 0.66 of the unit ball).
:func:`kernel_points` then perturbs it (N(0, 0.01) noise, centre kept fixed), rotates it by a random angle
about z and scales it by the conv radius, all drawn from a seeded generator. The result is a buffer of the
module, so checkpoints carry it.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import nn

from miretr_fast import ops

MEAN_RADIUS = 0.66  # KPConv's optimiser rescales its dispositions to this mean radius (centre excluded)
DISPOSITION_SEED = 0  # one fixed disposition for every layer, as the authors load one file


@functools.lru_cache(maxsize=16)
def _disposition(num_points: int, seed: int, iterations: int) -> tuple[tuple[float, float, float], ...]:
    rng = np.random.default_rng(seed)
    free = np.empty((0, 3))
    while free.shape[0] < num_points - 1:  # rejection sampling in the unit ball
        cand = rng.uniform(-1.0, 1.0, size=(4 * num_points, 3))
        free = np.vstack([free, cand[np.linalg.norm(cand, axis=1) < 1.0]])
    free = free[: num_points - 1]
    step = 0.05
    for _ in range(iterations):
        pts = np.vstack([np.zeros((1, 3)), free])
        diff = free[:, None, :] - pts[None, :, :]  # (K-1, K, 3)
        dist = np.linalg.norm(diff, axis=-1)
        dist[np.arange(num_points - 1), np.arange(1, num_points)] = np.inf  # no self-interaction
        # energy sum 1/d (repulsion, the centre included) + 0.5 |x|^2 (attraction to the centre)
        force = (diff / dist[..., None] ** 3).sum(axis=1) - free
        norm = np.linalg.norm(force, axis=1, keepdims=True)
        free = free + step * force / np.maximum(norm, 1e-12)
        radius = np.linalg.norm(free, axis=1, keepdims=True)
        free = np.where(radius > 1.0, free / radius, free)
        step *= 0.99
    free = free * (MEAN_RADIUS / np.linalg.norm(free, axis=1).mean())
    return tuple(map(tuple, np.vstack([np.zeros((1, 3)), free]).tolist()))


def kernel_disposition(num_points: int = 15, seed: int = DISPOSITION_SEED, iterations: int = 400) -> torch.Tensor:
    """(num_points, 3) float64 well-spread points in the unit ball; row 0 is the fixed centre (the origin).

    Deterministic given ``seed``; the non-centre points have mean radius 0.66 and none lies outside radius 1.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if num_points == 1:
        return torch.zeros((1, 3), dtype=torch.float64)
    return torch.tensor(_disposition(int(num_points), int(seed), int(iterations)), dtype=torch.float64)


def kernel_points(num_points: int, radius: float, seed: int = 0, noise: float = 0.01) -> torch.Tensor:
    """(num_points, 3) float32 kernel points for a layer of conv radius ``radius``.

    The fixed disposition plus N(0, noise) on the non-centre points, rotated about z by a random angle and
    scaled by ``radius``; ``seed`` drives the noise and the angle (give each layer its own seed).
    """
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite number > 0, got {radius}")
    g = torch.Generator().manual_seed(int(seed))
    pts = kernel_disposition(num_points).clone()
    pts[1:] += noise * torch.randn(pts[1:].shape, generator=g, dtype=torch.float64)
    theta = float(torch.rand((), generator=g, dtype=torch.float64)) * 2.0 * math.pi
    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return (radius * pts @ rot.T).to(torch.float32)


class KPConv(nn.Module):
    """Rigid KPConv with linear influence (see :func:`miretr_fast.ops.kpconv`).

    Args:
        in_channels, out_channels: feature widths.
        radius: conv radius (kernel points are scaled by it).
        sigma: influence extent.
        kernel_size: number of kernel points K (15 in MIRETR).
        bias: add a learnable (out_channels,) bias (the authors use none).
        seed: drives this layer's kernel point noise and rotation.

    Forward: ``(features (S, C_in), q_points (M, 3), s_points (S, 3), neighbor_idx (M, H)) -> (M, C_out)``.
    """

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, kernel_size: int = 15,
                 bias: bool = False, seed: int = 0):
        super().__init__()
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.radius, self.sigma, self.kernel_size = float(radius), float(sigma), int(kernel_size)
        if self.in_channels < 1 or self.out_channels < 1:
            raise ValueError(f"channels must be >= 1, got in={in_channels}, out={out_channels}")
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma must be a finite number > 0, got {sigma}")
        self.register_buffer("kernel_points", kernel_points(self.kernel_size, self.radius, seed))
        self.weights = nn.Parameter(torch.empty(self.kernel_size, self.in_channels, self.out_channels))
        # kaiming-uniform on the (K, C_in, C_out) tensor as KPConv-PyTorch does (torch's fan_in = C_in * C_out)
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        self.bias = nn.Parameter(torch.zeros(self.out_channels)) if bias else None

    def forward(self, features: torch.Tensor, q_points: torch.Tensor, s_points: torch.Tensor,
                neighbor_idx: torch.Tensor) -> torch.Tensor:
        kp = self.kernel_points.to(dtype=q_points.dtype)
        out = ops.kpconv(q_points, s_points, neighbor_idx, features, kp, self.weights.to(features.dtype), self.sigma)
        return out if self.bias is None else out + self.bias.to(out.dtype)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, radius={self.radius:g}, "
                f"sigma={self.sigma:g}, bias={self.bias is not None}")
