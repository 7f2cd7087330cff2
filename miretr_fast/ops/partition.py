"""Public ``point_to_node_partition``: every point to its nearest node, every node its nearest k members."""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch
from .neighbors import _pair


def point_to_node_partition(
    points: torch.Tensor,
    nodes: torch.Tensor,
    k: int = 64,
    point_lengths: torch.Tensor | None = None,
    node_lengths: torch.Tensor | None = None,
    *,
    authors_variant: bool = False,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Partition stacked points among stacked nodes (superpoints) of the same cloud.

    Every point goes to its nearest node of its cloud (ties by smaller node index). Default (the corrected
    GeoTransformer ``point_to_node_partition``): each node lists the k nearest of the points *assigned to
    it*, closest first (ties by smaller point index), so a node with >= k members always gets k of them.

    ``authors_variant=True`` reproduces MIRETR's ``get_point_to_node_indices_and_masks`` (GeoTransformer's
    ``point_to_node_partition_bug``): each node takes its k nearest points of the whole cloud first and then
    keeps only those assigned to it, so a node can end up with fewer than k members even when it owns more,
    and the kept entries stay at their positions in that k-nearest list (not compacted).

    Args:
        points: (N, 3) float32/float64, finite (MIRETR: stage-1 points).
        nodes: (M, 3) same dtype and device (MIRETR: stage-3 superpoints).
        k: points per node, int >= 1 (MIRETR's ``point_to_node_max_point`` = 64).
        point_lengths, node_lengths: (B,) cloud sizes, or both None for one cloud each.
        authors_variant: see above.
        backend: ``"torch"``, ``"warp"`` or ``None``.

    Returns:
        ``point_to_node`` (N,) int64 stacked node index (``M`` for points of a cloud without nodes),
        ``node_masks`` (M,) bool (the node owns at least one point), ``node_knn_indices`` (M, k) int64 stacked
        point indices padded with ``N``, ``node_knn_masks`` (M, k) bool (entry is a real member). Not
        differentiable.
    """
    if not isinstance(authors_variant, bool):
        raise TypeError(f"authors_variant must be a bool, got {type(authors_variant).__name__}")
    try:
        points, nodes, point_lengths, node_lengths = _pair(points, nodes, point_lengths, node_lengths, False)
    except (TypeError, ValueError) as e:
        msg = str(e).replace("q_points", "points").replace("s_points", "nodes")
        msg = msg.replace("q_lengths", "point_lengths").replace("s_lengths", "node_lengths")
        raise type(e)(msg) from None
    k = check.positive_int(k, "k")
    impl = dispatch(backend, points.device, "partition", "point_to_node_partition")
    return impl(points, nodes, k, point_lengths, node_lengths, authors_variant)
