"""kpconv at the backbone stage shapes of a ~30k-point scene (also used by ``bench/bench_kpconv.py``).

The scene is a wavy height field over a 1 m square, voxelised at v = 6 mm (~30k points at stage 0) and
grid-subsampled at 2v, 4v, 8v for stages 1-3 (~7.5k, ~1.9k, ~470 points). Conv neighbours per stage are
the exact radius neighbours (r = 2.5 v_l, closest first) truncated at GeoTransformer's limits
[38, 36, 36, 38]. Channel widths are those of the KPConvs in MIRETR's blocks: the simple block 1 -> 64 and,
inside a bottleneck of width C, C/4 -> C/4.
"""
from __future__ import annotations

import functools

import torch

from miretr_fast import ops
from . import Case

VOXEL = 0.006
LIMITS = (38, 36, 36, 38)
# (name, stage, C_in, C_out)
STAGE_CASES = (
    ("s0 simple", 0, 1, 64),
    ("s0 resnetb", 0, 32, 32),
    ("s1 resnetb", 1, 64, 64),
    ("s2 resnetb", 2, 128, 128),
    ("s3 resnetb", 3, 256, 256),
)


@functools.lru_cache(maxsize=1)
def _stage_points() -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    xy = torch.rand((240_000, 2), generator=g, dtype=torch.float64)
    z = 0.05 * torch.sin(6.0 * xy[:, :1]) * torch.cos(4.0 * xy[:, 1:])
    dense = torch.cat([xy, z], dim=1).float()
    stages, pts = [], dense
    for level in range(4):
        pts, _ = ops.grid_subsample(pts, torch.tensor([pts.shape[0]]), VOXEL * 2**level, backend="torch")
        stages.append(pts)
    return tuple(stages)


def radius_neighbors(points: torch.Tensor, radius: float, limit: int) -> torch.Tensor:
    """(N, limit) int64 neighbours of each point within ``radius`` (closest first), padded with N.

    scipy's KD-tree when installed (fast setup on CPU), else a chunked brute force on the points' device.
    """
    n = points.shape[0]
    try:
        from scipy.spatial import cKDTree  # noqa: PLC0415
    except ImportError:
        cKDTree = None
    if cKDTree is not None:
        p = points.detach().cpu().double().numpy()
        _, idx = cKDTree(p).query(p, k=limit, distance_upper_bound=radius)  # missing neighbours -> index n
        return torch.from_numpy(idx.reshape(n, limit)).to(torch.int64).to(points.device)
    out = []
    for start in range(0, n, 2048):
        q = points[start:start + 2048]
        d2 = ((q[:, None, :] - points[None, :, :]) ** 2).sum(-1)
        d2, idx = torch.topk(d2, min(limit, n), dim=1, largest=False, sorted=True)
        out.append(torch.where(d2 < radius**2, idx, torch.full_like(idx, n)))
    idx = torch.cat(out)
    if idx.shape[1] < limit:
        idx = torch.cat([idx, torch.full((n, limit - idx.shape[1]), n, device=idx.device)], dim=1)
    return idx


@functools.lru_cache(maxsize=4)
def _stage_neighbors(stage: int) -> torch.Tensor:
    return radius_neighbors(_stage_points()[stage], 2.5 * VOXEL * 2**stage, LIMITS[stage])


def stage_inputs(stage: int, c_in: int, c_out: int, device: str):
    """(points, neighbor_idx, features, kernel_points, weights, sigma) for one stage; features require grad."""
    pts = _stage_points()[stage].to(device)
    v = VOXEL * 2**stage
    idx = _stage_neighbors(stage).to(device)
    g = torch.Generator().manual_seed(stage)
    feats = torch.rand((pts.shape[0], c_in), generator=g).to(device).requires_grad_(True)
    kp = (torch.randn((15, 3), generator=g) * 0.66 * 2.5 * v / 3**0.5).to(device)
    w = (torch.randn((15, c_in, c_out), generator=g) / (15 * c_in) ** 0.5).to(device).requires_grad_(True)
    return pts, idx, feats, kp, w, 2.0 * v


def make_call(stage: int, c_in: int, c_out: int, device: str, backend: str, backward: bool):
    """A zero-argument callable running kpconv forward (and backward for features and weights)."""
    pts, idx, feats, kp, w, sigma = stage_inputs(stage, c_in, c_out, device)
    grad = torch.randn((pts.shape[0], c_out), generator=torch.Generator().manual_seed(1)).to(device)

    def call():
        out = ops.kpconv(pts, pts, idx, feats, kp, w, sigma, backend=backend)
        if backward:
            return torch.autograd.grad(out, (feats, w), grad)
        return out

    return call


def _make(stage: int, c_in: int, c_out: int, backward: bool):
    def make(device: str, backend: str):
        return make_call(stage, c_in, c_out, device, backend, backward)

    return make


CASES = [
    Case("kpconv", f"{name} {c_in}->{c_out} {'fwd+bwd' if bwd else 'fwd'}", _make(stage, c_in, c_out, bwd),
         quick=stage >= 2)
    for name, stage, c_in, c_out in STAGE_CASES
    for bwd in (False, True)
]
