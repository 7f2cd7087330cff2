"""Reference local geodesic distances: dense (N, k+1, k+1) local graphs and vectorised Bellman-Ford."""
from __future__ import annotations

import torch


def local_edge_lengths(points: torch.Tensor, neighbor_idx: torch.Tensor, max_edge: float) -> torch.Tensor:
    """(N, k+1, k+1) edge lengths of every point's local graph (node 0 = the point, node c+1 = its c-th
    neighbour); inf where there is no edge. See :func:`miretr_fast.ops.geodesic_distances`."""
    n, kk = neighbor_idx.shape
    local = torch.cat([torch.arange(n, device=points.device)[:, None], neighbor_idx], dim=1)  # (N, L)
    valid = local < n
    nbr_pad = torch.cat([neighbor_idx, neighbor_idx.new_full((1, kk), n)])
    rows = torch.sort(nbr_pad, dim=1).values[local]  # (N, L, k): sorted neighbour row of each local node
    vals = local[:, None, :].expand(n, kk + 1, kk + 1).contiguous()
    pos = torch.searchsorted(rows, vals).clamp(max=kk - 1)
    listed = rows.gather(2, pos) == vals  # [i, a, b]: node b's id is in node a's neighbour row
    adjacent = listed | listed.transpose(1, 2)
    p = torch.cat([points, points.new_zeros((1, 3))])[local]  # (N, L, 3)
    length = (p[:, :, None, :] - p[:, None, :, :]).square().sum(-1).sqrt()
    ok = adjacent & (length <= max_edge) & (local[:, :, None] != local[:, None, :])
    ok &= valid[:, :, None] & valid[:, None, :]
    return torch.where(ok, length, torch.full_like(length, float("inf")))


def geodesic_distances(points, lengths, neighbor_idx, max_edge, max_steps):
    """See :func:`miretr_fast.ops.geodesic_distances`."""
    points = points.detach()
    n, kk = neighbor_idx.shape
    if n == 0 or kk == 0:
        return points.new_empty((n, kk))
    w = local_edge_lengths(points, neighbor_idx, max_edge)
    local = torch.cat([torch.arange(n, device=points.device)[:, None], neighbor_idx], dim=1)
    inf = torch.tensor(float("inf"), dtype=points.dtype, device=points.device)
    dist = torch.where(local == torch.arange(n, device=points.device)[:, None], torch.zeros_like(inf), inf)
    for _ in range(min(int(max_steps), kk)):
        step = (dist[:, :, None] + w).amin(dim=1)
        new = torch.minimum(dist, step)
        if torch.equal(new, dist):
            break
        dist = new
    out = dist[:, 1:]
    return torch.where(neighbor_idx < n, out, inf)
