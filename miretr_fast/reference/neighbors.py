"""Reference neighbour search: brute force per cloud, chunked over queries to bound memory.

Squared distances are ``dx*dx + dy*dy + dz*dz`` of coordinate differences in the points' dtype (the exact
sequence the Warp kernels compute). Selection with ties by smaller index: for float32 the squared distance's
bit pattern (monotone for non-negative floats) and the support index are packed into one int64 key, so
``topk`` on unique keys is exact and deterministic; float64 distances do not fit that packing and use a
stable sort of the whole row instead (float64 is for tests and gradchecks, small inputs).
"""
from __future__ import annotations

import math

import torch

from .batching import offsets

_CHUNK_ELEMENTS = 1 << 23  # query rows x supports per block
_NO_KEY = torch.iinfo(torch.int64).max


def sq_dists(q: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """(Nq, Ns) squared distances by coordinate differences."""
    d = q[:, None, :] - s[None, :, :]
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def _select(d2: torch.Tensor, valid: torch.Tensor, width: int):
    """Per row, the ``width`` smallest valid entries ordered by (d2, column): (values, columns, found)."""
    rows, cols = d2.shape
    w = min(width, cols)
    if d2.dtype == torch.float32:
        bits = d2.contiguous().view(torch.int32).to(torch.int64)
        key = (bits << 31) | torch.arange(cols, device=d2.device, dtype=torch.int64)
        key = torch.where(valid, key, torch.full_like(key, _NO_KEY))
        key, col = torch.topk(key, w, dim=1, largest=False, sorted=True)
        found = key != _NO_KEY
    else:
        masked = torch.where(valid, d2, torch.full_like(d2, math.inf))
        _, col = torch.sort(masked, dim=1, stable=True)
        col = col[:, :w]
        found = torch.gather(valid, 1, col)
    return torch.gather(d2, 1, col), col, found


def _search(q_points, s_points, q_lengths, s_lengths, width: int, r2):
    """(values (Nq, width), indices (Nq, width)) padded with inf / Ns; r2 None = no radius."""
    nq, ns = q_points.shape[0], s_points.shape[0]
    dist = torch.full((nq, width), math.inf, dtype=q_points.dtype, device=q_points.device)
    index = torch.full((nq, width), ns, dtype=torch.int64, device=q_points.device)
    qo, so = offsets(q_lengths).tolist(), offsets(s_lengths).tolist()
    for b in range(q_lengths.numel()):
        q0, q1, s0, s1 = qo[b], qo[b + 1], so[b], so[b + 1]
        if q1 == q0 or s1 == s0:
            continue
        s = s_points[s0:s1]
        step = max(1, _CHUNK_ELEMENTS // (s1 - s0))
        for c0 in range(q0, q1, step):
            c1 = min(q1, c0 + step)
            d2 = sq_dists(q_points[c0:c1], s)
            valid = torch.ones_like(d2, dtype=torch.bool) if r2 is None else d2 < r2
            val, col, found = _select(d2, valid, width)
            w = col.shape[1]
            dist[c0:c1, :w] = torch.where(found, val, torch.full_like(val, math.inf))
            index[c0:c1, :w] = torch.where(found, col + s0, torch.full_like(col, ns))
    return dist, index


def radius_search(q_points, s_points, q_lengths, s_lengths, radius: float, neighbor_limit: int) -> torch.Tensor:
    """See :func:`miretr_fast.ops.radius_search`."""
    with torch.no_grad():
        r2 = torch.tensor(radius * radius, dtype=q_points.dtype, device=q_points.device)
        return _search(q_points.detach(), s_points.detach(), q_lengths, s_lengths, neighbor_limit, r2)[1]


def knn(q_points, s_points, k: int, q_lengths, s_lengths):
    """See :func:`miretr_fast.ops.knn` (not differentiable here; the op recomputes distances for autograd)."""
    with torch.no_grad():
        return _search(q_points.detach(), s_points.detach(), q_lengths, s_lengths, k, None)


def radius_count(q_points, s_points, q_lengths, s_lengths, radius: float) -> torch.Tensor:
    """(Nq,) int64 number of same-cloud supports with squared distance < radius^2."""
    with torch.no_grad():
        r2 = torch.tensor(radius * radius, dtype=q_points.dtype, device=q_points.device)
        counts = torch.zeros(q_points.shape[0], dtype=torch.int64, device=q_points.device)
        qo, so = offsets(q_lengths).tolist(), offsets(s_lengths).tolist()
        for b in range(q_lengths.numel()):
            q0, q1, s0, s1 = qo[b], qo[b + 1], so[b], so[b + 1]
            if q1 == q0 or s1 == s0:
                continue
            step = max(1, _CHUNK_ELEMENTS // (s1 - s0))
            for c0 in range(q0, q1, step):
                c1 = min(q1, c0 + step)
                counts[c0:c1] = (sq_dists(q_points[c0:c1], s_points[s0:s1]) < r2).sum(1)
        return counts


def pyramid_neighbors(points: list, lengths: list, radii: list, limits: list, search=None):
    """Conv, pooling and upsampling neighbours of a pyramid (see :func:`miretr_fast.ops.precompute_pyramid`)
    through ``search`` (a ``radius_search`` implementation; default this module's)."""
    find = search or radius_search
    stages = len(points)
    conv = [find(points[s], points[s], lengths[s], lengths[s], radii[s], limits[s]) for s in range(stages)]
    pool = [find(points[s + 1], points[s], lengths[s + 1], lengths[s], radii[s], limits[s])
            for s in range(stages - 1)]
    up = [find(points[s], points[s + 1], lengths[s], lengths[s + 1], 2 * radii[s], limits[s])
          for s in range(stages - 1)]
    return conv, pool, up
