"""Geometric structure embedding of MIRETR restricted to kNN pairs, and the geodesic distance embedding.

For each superpoint i and each of its K listed neighbours j (never all N x N pairs):

* distance term: ``rde_proj(SE(|p_j - p_i| / sigma_d))``;
* angle term (the authors' variant, released-code notes section 4): for neighbour j, the reference vectors go
  from p_j to j's own ``angle_k`` nearest neighbours (the first entries of j's row of ``neighbor_idx`` other
  than j itself), the angle is measured against ``p_j - p_i``, embedded as ``SE(angle / sigma_a)`` (sigma_a in
  degrees), projected by ``rae_proj`` and max-pooled over the ``angle_k`` references;
* the output is rde + rae.

``SE`` is the sinusoidal embedding with sin/cos interleaved per frequency and base 10000:
``SE(x)[2m] = sin(x / 10000^(2m/d))``, ``SE(x)[2m+1] = cos(x / 10000^(2m/d))``.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from ..ops import _validate as check


def sinusoidal_embedding(x: torch.Tensor, dim: int) -> torch.Tensor:
    """(..., ) -> (..., dim) interleaved sin/cos embedding (dim even), base 10000."""
    if dim < 2 or dim % 2:
        raise ValueError(f"embedding dim must be an even number >= 2, got {dim}")
    freq = torch.exp(torch.arange(0, dim, 2, dtype=x.dtype, device=x.device) * (-math.log(10000.0) / dim))
    omega = x[..., None] * freq  # (..., dim/2)
    return torch.stack([torch.sin(omega), torch.cos(omega)], dim=-1).flatten(-2)


def _check_pairs(points: torch.Tensor, neighbor_idx: torch.Tensor) -> None:
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) tensor, got {getattr(points, 'shape', type(points))}")
    if not points.is_floating_point():
        raise TypeError(f"points must be float32 or float64, got {points.dtype}")
    if not isinstance(neighbor_idx, torch.Tensor) or neighbor_idx.dim() != 2 or neighbor_idx.shape[0] != points.shape[0]:
        raise ValueError(f"neighbor_idx must be an ({points.shape[0]}, K) tensor, got "
                         f"{getattr(neighbor_idx, 'shape', type(neighbor_idx))}")
    if neighbor_idx.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"neighbor_idx must be an integer tensor, got {neighbor_idx.dtype}")
    check.index_tensor(neighbor_idx, "neighbor_idx", tuple(neighbor_idx.shape), points.shape[0])


def reference_neighbors(neighbor_idx: torch.Tensor, angle_k: int) -> torch.Tensor:
    """(N, angle_k) int64: each point's first ``angle_k`` listed neighbours other than itself (padding N if
    the row has fewer)."""
    n, kk = neighbor_idx.shape
    self_id = torch.arange(n, device=neighbor_idx.device)[:, None]
    not_self = neighbor_idx != self_id
    # stable sort on "is self" keeps the kNN order of the others and moves self entries last
    order = torch.sort((~not_self).to(torch.int8), dim=1, stable=True).indices
    ref = neighbor_idx.gather(1, order)
    ref = torch.where(not_self.gather(1, order), ref, torch.full_like(ref, n))
    if kk < angle_k:
        ref = torch.cat([ref, ref.new_full((n, angle_k - kk), n)], dim=1)
    return ref[:, :angle_k]


class GeometricStructureEmbedding(nn.Module):
    """rde + rae for the K listed neighbours of every point.

    Args:
        hidden_dim: embedding width d (even).
        sigma_d: distance scale (metres), > 0.
        sigma_a: angle scale in degrees, > 0.
        angle_k: number of reference neighbours of j for the angle term.
    """

    def __init__(self, hidden_dim: int, sigma_d: float, sigma_a: float, angle_k: int = 3):
        super().__init__()
        if hidden_dim < 2 or hidden_dim % 2:
            raise ValueError(f"hidden_dim must be an even number >= 2, got {hidden_dim}")
        if not sigma_d > 0 or not sigma_a > 0:
            raise ValueError(f"sigma_d and sigma_a must be > 0, got {sigma_d}, {sigma_a}")
        if angle_k < 1:
            raise ValueError(f"angle_k must be >= 1, got {angle_k}")
        self.hidden_dim, self.sigma_d, self.sigma_a, self.angle_k = hidden_dim, float(sigma_d), float(sigma_a), angle_k
        self.factor_a = 180.0 / (self.sigma_a * math.pi)
        self.rde_proj = nn.Linear(hidden_dim, hidden_dim)
        self.rae_proj = nn.Linear(hidden_dim, hidden_dim)

    def distance_embedding(self, points: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
        """(N, K, d) rde for the listed pairs; 0 at padded slots."""
        _check_pairs(points, neighbor_idx)
        n = points.shape[0]
        pad = torch.cat([points, points.new_zeros((1, 3))])
        dist = (pad[neighbor_idx] - points[:, None, :]).square().sum(-1).sqrt()  # (N, K)
        rde = self.rde_proj(sinusoidal_embedding(dist / self.sigma_d, self.hidden_dim))
        return rde * (neighbor_idx < n)[..., None].to(rde.dtype)

    def angle_embedding(self, points: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
        """(N, K, d) rae for the listed pairs (authors' variant); 0 at padded slots and where neighbour j has no
        reference neighbour."""
        _check_pairs(points, neighbor_idx)
        n = points.shape[0]
        pad = torch.cat([points, points.new_zeros((1, 3))])
        ref = torch.cat([reference_neighbors(neighbor_idx, self.angle_k),
                         neighbor_idx.new_full((1, self.angle_k), n)])  # (N + 1, angle_k)
        anchor = pad[neighbor_idx] - points[:, None, :]  # p_j - p_i, (N, K, 3)
        best = None
        for r in range(self.angle_k):  # running max keeps the peak at (N, K, d), not (N, K, angle_k, d)
            ref_j = ref[neighbor_idx, r]  # (N, K)
            vec = pad[ref_j] - pad[neighbor_idx]  # p_r(j) - p_j
            sin = torch.linalg.norm(torch.cross(vec, anchor, dim=-1), dim=-1)
            cos = (vec * anchor).sum(-1)
            angle = torch.atan2(sin, cos)
            emb = self.rae_proj(sinusoidal_embedding(angle * self.factor_a, self.hidden_dim))
            emb = emb.masked_fill((ref_j >= n)[..., None], float("-inf"))
            best = emb if best is None else torch.maximum(best, emb)
        ok = torch.isfinite(best[..., :1]) & (neighbor_idx < n)[..., None]
        return torch.where(ok, best, torch.zeros_like(best))

    def forward(self, points: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
        """points (N, 3) float, neighbor_idx (N, K) int64 padded with N -> (N, K, hidden_dim)."""
        return self.distance_embedding(points, neighbor_idx) + self.angle_embedding(points, neighbor_idx)


def fill_unreachable(geodesic: torch.Tensor) -> torch.Tensor:
    """Replace inf geodesic distances (N, K) by the row's largest finite value, or by the global largest finite
    value when a whole row is unreachable (the authors' rule, applied to the K listed pairs); 0 if none."""
    finite = torch.isfinite(geodesic)
    vals = torch.where(finite, geodesic, torch.zeros_like(geodesic))
    row_max = torch.where(finite, geodesic, torch.full_like(geodesic, float("-inf"))).amax(dim=1, keepdim=True)
    glob = vals.max() if vals.numel() else vals.new_zeros(())
    row_max = torch.where(torch.isfinite(row_max), row_max, glob.expand_as(row_max))
    return torch.where(finite, geodesic, row_max.expand_as(geodesic))


class GeodesicEmbedding(nn.Module):
    """g_ij = SE(G_ij / sigma_geo) W^G for the K listed pairs (paper eq. geodesic; sigma_geo = sigma_d / 2).

    The mask blocks add it to the distance embedding rde. Unreachable (inf) distances are filled by
    :func:`fill_unreachable` first.
    """

    def __init__(self, hidden_dim: int, sigma_d: float):
        super().__init__()
        if hidden_dim < 2 or hidden_dim % 2:
            raise ValueError(f"hidden_dim must be an even number >= 2, got {hidden_dim}")
        if not sigma_d > 0:
            raise ValueError(f"sigma_d must be > 0, got {sigma_d}")
        self.hidden_dim, self.sigma_geo = hidden_dim, float(sigma_d) / 2.0
        self.proj = nn.Linear(hidden_dim, hidden_dim)

    def forward(self, geodesic: torch.Tensor) -> torch.Tensor:
        """geodesic (N, K) float (inf allowed) -> (N, K, hidden_dim)."""
        if not isinstance(geodesic, torch.Tensor) or geodesic.dim() != 2 or not geodesic.is_floating_point():
            raise ValueError("geodesic must be an (N, K) float tensor")
        g = fill_unreachable(geodesic.detach())
        return self.proj(sinusoidal_embedding(g / self.sigma_geo, self.hidden_dim))
