"""Public ``geodesic_distances``: validation and backend dispatch."""
from __future__ import annotations

import torch

from . import _validate as check
from ._dispatch import dispatch


def geodesic_distances(
    points: torch.Tensor,
    lengths: torch.Tensor,
    neighbor_idx: torch.Tensor,
    max_edge: float,
    max_steps: int,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Exact shortest-path (geodesic) lengths from every point to each of its k listed neighbours.

    The graph: point a and point b are joined when b is in a's row of ``neighbor_idx`` or a is in b's (the kNN
    graph made symmetric), they are different points, and |p_a - p_b| <= ``max_edge``; an edge costs its
    Euclidean length. **Search bound:** the paths from point i may only pass through i's local graph, the
    nodes {i} and ``neighbor_idx[i]`` (its Euclidean kNN ball), and use at most ``max_steps`` edges.
    Within that bound the result is exact (hop-bounded Bellman-Ford, not a first-found path); a listed
    neighbour that cannot be reached so (or a padding slot) gets ``inf``. A neighbour equal to i gets 0.
    Memory is O(N * k).

    Difference from the authors (``cal_geodesic_vectorize``, adapted from ISBNet): they expand a BFS frontier
    over the whole scene graph for up to 32 steps and keep, per (point, query), the length of the *first* path
    found (fewest hops first, not the shortest), in dense N x N maps; unreachable entries become the row
    maximum. Here paths are the shortest ones, confined to the source's own neighbourhood, and unreachable =
    inf (callers that want the authors' fill value can replace inf by a row maximum).

    Args:
        points: (N, 3) float32/float64, finite (stacked clouds). Not differentiable (detached).
        lengths: (B,) integer cloud sizes summing to N; a neighbour in another cloud raises ValueError.
        neighbor_idx: (N, k) integer, values in [0, N], N = padding (e.g. from ``knn``, self allowed).
        max_edge: finite float > 0, the longest usable edge.
        max_steps: integer >= 1, the most edges a path may use (values above k act as k: a simple path in a
            local graph has at most k edges).
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        (N, k) distances in the dtype of ``points``, ``inf`` where unreachable.
    """
    points, lengths = check.points_with_lengths(points, lengths)
    n = points.shape[0]
    check.tensor(neighbor_idx, "neighbor_idx")
    if neighbor_idx.dim() != 2 or neighbor_idx.shape[0] != n:
        raise ValueError(f"neighbor_idx must have shape ({n}, k), got {tuple(neighbor_idx.shape)}")
    check.same_device(points.device, neighbor_idx=neighbor_idx)
    neighbor_idx = check.index_tensor(neighbor_idx, "neighbor_idx", (n, neighbor_idx.shape[1]), n)
    max_edge = check.positive_float(max_edge, "max_edge")
    max_steps = check.positive_int(max_steps, "max_steps")
    if neighbor_idx.numel() > 0 and check.values_checked():
        cloud = torch.repeat_interleave(torch.arange(lengths.numel(), device=points.device), lengths)
        cloud_pad = torch.cat([cloud, cloud.new_full((1,), -1)])
        other = (cloud_pad[neighbor_idx] != cloud[:, None]) & (neighbor_idx < n)
        if bool(other.any()):
            row = int(other.any(dim=1).nonzero()[0])
            raise ValueError(f"neighbor_idx row {row} lists a point of another cloud; neighbour lists must stay "
                             "within each cloud of the stacked batch")
    impl = dispatch(backend, points.device, "geodesic", "geodesic_distances")
    return impl(points, lengths, neighbor_idx, max_edge, max_steps)
