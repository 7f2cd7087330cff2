"""``point_to_node_partition`` on Warp: nearest node by the Warp kNN, then two stable radix sorts.

Inputs are validated by :mod:`miretr_fast.ops.partition`. Corrected variant: each point's distance to its
node (from the k = 1 search) is the first sort key, its node id the second (stable LSD passes, so ties keep
the smaller point index); :func:`miretr_fast.kernels.partition.node_runs` then reads every node's run. The
authors' variant takes each node's k nearest points of its cloud (Warp kNN) and masks the non-members.
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import partition as kp
from . import neighbors, runtime
from .batching import sort_pairs


def point_to_node_partition(points, nodes, k: int, point_lengths, node_lengths, authors_variant: bool):
    """Warp implementation of :func:`miretr_fast.ops.point_to_node_partition` (validated inputs)."""
    device, n, m = points.device, points.shape[0], nodes.shape[0]
    dist, nearest = neighbors.knn(points, nodes, 1, point_lengths, node_lengths)
    point_to_node = nearest[:, 0]
    if authors_variant:
        _, idx = neighbors.knn(nodes, points, k, node_lengths, point_lengths)
        node_masks = torch.zeros(m, dtype=torch.bool, device=device)
        if n > 0:
            node_masks[point_to_node[point_to_node < m]] = True
        owner = torch.cat([point_to_node, point_to_node.new_full((1,), -1)])[idx]
        masks = owner == torch.arange(m, device=device)[:, None]
        return point_to_node, node_masks, torch.where(masks, idx, torch.full_like(idx, n)), masks
    node_masks = torch.empty(m, dtype=torch.bool, device=device)
    knn_index = torch.empty((m, k), dtype=torch.int64, device=device)
    knn_masks = torch.empty((m, k), dtype=torch.bool, device=device)
    if n == 0:
        node_masks.fill_(False)
        knn_index.fill_(n)
        knn_masks.fill_(False)
        return point_to_node, node_masks, knn_index, knn_masks
    keys = torch.empty(2 * n, dtype=dist.dtype, device=device)
    keys[:n] = dist[:, 0]  # inf for points of a cloud without nodes; they sort last within node id m
    order = torch.empty(2 * n, dtype=torch.int32, device=device)
    order[:n] = torch.arange(n, dtype=torch.int32, device=device)
    node_keys = torch.empty(2 * n, dtype=torch.int32, device=device)
    with runtime.torch_stream(device):
        sort_pairs(keys, order, n)
        node_keys[:n] = point_to_node.to(torch.int32)[order[:n].long()]
        sort_pairs(node_keys, order, n, m)
    runtime.launch(kp.node_runs, m,
                   [node_keys[:n], order[:n], k, wp.int64(n),
                    node_masks, knn_index, knn_masks], device)
    return point_to_node, node_masks, knn_index, knn_masks
