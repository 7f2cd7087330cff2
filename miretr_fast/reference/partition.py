"""Reference point-to-node partition: brute force per cloud (see :func:`miretr_fast.ops.point_to_node_partition`)."""
from __future__ import annotations

import torch

from .batching import offsets
from .neighbors import _CHUNK_ELEMENTS, _select, knn, sq_dists


def point_to_node_partition(points, nodes, k: int, point_lengths, node_lengths, authors_variant: bool):
    """See :func:`miretr_fast.ops.point_to_node_partition`."""
    with torch.no_grad():
        points, nodes = points.detach(), nodes.detach()
        device, n, m = points.device, points.shape[0], nodes.shape[0]
        point_to_node = knn(points, nodes, 1, point_lengths, node_lengths)[1][:, 0]
        node_masks = torch.zeros(m, dtype=torch.bool, device=device)
        node_masks[point_to_node[point_to_node < m]] = True
        if authors_variant:
            idx = knn(nodes, points, k, node_lengths, point_lengths)[1]
            owner = torch.cat([point_to_node, point_to_node.new_full((1,), -1)])[idx]
            masks = owner == torch.arange(m, device=device)[:, None]
            return point_to_node, node_masks, torch.where(masks, idx, torch.full_like(idx, n)), masks
        index = torch.full((m, k), n, dtype=torch.int64, device=device)
        po, no = offsets(point_lengths).tolist(), offsets(node_lengths).tolist()
        for b in range(point_lengths.numel()):
            p0, p1, n0, n1 = po[b], po[b + 1], no[b], no[b + 1]
            if p1 == p0 or n1 == n0:
                continue
            step = max(1, _CHUNK_ELEMENTS // (p1 - p0))
            for c0 in range(n0, n1, step):
                c1 = min(n1, c0 + step)
                d2 = sq_dists(nodes[c0:c1], points[p0:p1])
                member = point_to_node[None, p0:p1] == torch.arange(c0, c1, device=device)[:, None]
                _, col, found = _select(d2, member, k)
                index[c0:c1, : col.shape[1]] = torch.where(found, col + p0, torch.full_like(col, n))
        return point_to_node, node_masks, index, index < n
