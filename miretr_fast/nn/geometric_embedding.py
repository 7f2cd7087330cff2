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


_SE_TABLES: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _sinusoid_table(dim: int, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(freq (dim,), phase (dim,)) with ``SE(x) = sin(x * freq + phase)``: each frequency twice, the phase
    alternating 0 and pi/2 (cos(a) = sin(a + pi/2)). Built in float64 once per (dim, dtype, device), outside
    inference mode so the cached tensors can be saved for a backward later."""
    key = (dim, dtype, device)
    table = _SE_TABLES.get(key)
    if table is None:
        with torch.inference_mode(False):
            freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float64) * (-math.log(10000.0) / dim))
            phase = torch.tensor([0.0, math.pi / 2], dtype=torch.float64).repeat(dim // 2)
            table = (freq.repeat_interleave(2).to(device=device, dtype=dtype), phase.to(device=device, dtype=dtype))
        _SE_TABLES[key] = table
    return table


def sinusoidal_embedding(x: torch.Tensor, dim: int) -> torch.Tensor:
    """(..., ) -> (..., dim) interleaved sin/cos embedding (dim even), base 10000.

    One fused multiply-add and one sine over a cached frequency / phase table (cos as a phase-shifted sine:
    the same values to float rounding of the phase sum) instead of separate sin, cos, stack and flatten."""
    if dim < 2 or dim % 2:
        raise ValueError(f"embedding dim must be an even number >= 2, got {dim}")
    freq, phase = _sinusoid_table(dim, x.dtype, x.device)
    return torch.sin(torch.addcmul(phase, x[..., None], freq))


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
        _, _, anchor = self._anchors(points, neighbor_idx)
        return self._rde(anchor, neighbor_idx, points.shape[0])

    def angle_embedding(self, points: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
        """(N, K, d) rae for the listed pairs (authors' variant); 0 at padded slots and where neighbour j has no
        reference neighbour."""
        _check_pairs(points, neighbor_idx)
        return self._rae(*self._anchors(points, neighbor_idx), neighbor_idx)

    def embed(self, points: torch.Tensor, neighbor_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(rde, rde + rae)``, both (N, K, d), sharing one gather of the neighbours (the model needs the
        scene's rde on its own for the masking blocks)."""
        _check_pairs(points, neighbor_idx)
        pad, p_j, anchor = self._anchors(points, neighbor_idx)
        rde = self._rde(anchor, neighbor_idx, points.shape[0])
        return rde, rde + self._rae(pad, p_j, anchor, neighbor_idx)

    def forward(self, points: torch.Tensor, neighbor_idx: torch.Tensor) -> torch.Tensor:
        """points (N, 3) float, neighbor_idx (N, K) int64 padded with N -> (N, K, hidden_dim)."""
        return self.embed(points, neighbor_idx)[1]

    @staticmethod
    def _anchors(points, neighbor_idx):
        """(points padded with a zero row (N + 1, 3), p_j (N, K, 3), p_j - p_i (N, K, 3))."""
        pad = torch.cat([points, points.new_zeros((1, 3))])
        p_j = pad[neighbor_idx]
        return pad, p_j, p_j - points[:, None, :]

    def _rde(self, anchor, neighbor_idx, n: int) -> torch.Tensor:
        dist = torch.linalg.vector_norm(anchor, dim=-1)  # (N, K)
        rde = self.rde_proj(sinusoidal_embedding(dist / self.sigma_d, self.hidden_dim))
        return rde.masked_fill((neighbor_idx >= n)[..., None], 0.0)

    def _rae(self, pad, p_j, anchor, neighbor_idx) -> torch.Tensor:
        n = pad.shape[0] - 1
        ref = torch.cat([reference_neighbors(neighbor_idx, self.angle_k),
                         neighbor_idx.new_full((1, self.angle_k), n)])[neighbor_idx]  # (N, K, angle_k)
        vec = pad[ref] - p_j[:, :, None, :]  # p_r(j) - p_j for every reference r at once
        anchor = anchor[:, :, None, :].expand_as(vec)
        angle = torch.atan2(torch.linalg.vector_norm(torch.linalg.cross(vec, anchor), dim=-1),
                            (vec * anchor).sum(-1)) * self.factor_a  # (N, K, angle_k)
        no_ref = (ref >= n)[..., None]
        best = None
        for r in range(self.angle_k):  # running max keeps the peak at (N, K, d), not (N, K, angle_k, d)
            emb = self.rae_proj(sinusoidal_embedding(angle[:, :, r], self.hidden_dim))
            emb = emb.masked_fill(no_ref[:, :, r], float("-inf"))
            best = emb if best is None else torch.maximum(best, emb)
        ok = torch.isfinite(best[..., :1]) & (neighbor_idx < n)[..., None]
        return torch.where(ok, best, torch.zeros_like(best))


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
