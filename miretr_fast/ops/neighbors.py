"""Public neighbour search: ``radius_search``, ``knn``, ``radius_count`` (validation + backend dispatch)."""
from __future__ import annotations

import math

import torch

from . import _validate as check
from ._dispatch import dispatch


def _pair(q_points, s_points, q_lengths, s_lengths, need_lengths: bool, values: bool = True):
    """Checked (q_points, s_points, q_lengths, s_lengths); every value check in one device read (none with
    ``values=False``)."""
    q_points = check.float_tensor(q_points, "q_points", (None, 3), finite=False)
    s_points = check.float_tensor(s_points, "s_points", (None, 3), finite=False)
    check.same_device(q_points.device, s_points=s_points)
    check.same_dtype(q_points.dtype, s_points=s_points)
    if q_lengths is None and s_lengths is None and not need_lengths:
        q_lengths, s_lengths = [q_points.shape[0]], [s_points.shape[0]]
    elif q_lengths is None or s_lengths is None:
        raise ValueError("q_lengths and s_lengths must be given together (or both None for one cloud each)")
    q_lengths = check.lengths_structure(q_lengths, "q_lengths", q_points.device)
    s_lengths = check.lengths_structure(s_lengths, "s_lengths", q_points.device)
    if q_lengths.numel() != s_lengths.numel():
        raise ValueError(
            f"q_lengths and s_lengths must have one entry per cloud each, got {q_lengths.numel()} and "
            f"{s_lengths.numel()} clouds"
        )
    if values:
        check.query_support_values(q_points, s_points, q_lengths, s_lengths)
    return q_points, s_points, q_lengths, s_lengths


def _checked(name: str, backend, q_points, s_points, q_lengths, s_lengths, need_lengths: bool):
    """(implementation, checked inputs). The value checks run here on the host, unless the backend has an
    ``unchecked`` entry that validates the values itself with its one device read (then that entry runs)."""
    q_points, s_points, q_lengths, s_lengths = _pair(q_points, s_points, q_lengths, s_lengths, need_lengths,
                                                     values=False)
    impl = dispatch(backend, q_points.device, "neighbors", name)
    entry = check.device_checked_entry(impl)
    if entry is None:
        check.query_support_values(q_points, s_points, q_lengths, s_lengths)
        entry = impl
    return entry, q_points, s_points, q_lengths, s_lengths


def radius_search(
    q_points: torch.Tensor,
    s_points: torch.Tensor,
    q_lengths: torch.Tensor,
    s_lengths: torch.Tensor,
    radius: float,
    neighbor_limit: int,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Capped radius neighbours of a stacked batch (KPConv/GeoTransformer semantics).

    For each query, the support points of the same cloud with ``sum((q - s)**2) < radius**2`` (strict,
    computed in the points' dtype), closest first, ties by smaller index, at most ``neighbor_limit`` of them
    (the closest ones, not the first found).

    Args:
        q_points: (Nq, 3) float32/float64 queries, finite.
        s_points: (Ns, 3) supports, same dtype and device.
        q_lengths, s_lengths: (B,) integer cloud sizes summing to Nq and Ns (same B).
        radius: finite float > 0.
        neighbor_limit: int >= 1 (the Warp backend compiles a kernel per power-of-two capacity up to 1024;
            above that it works while no query has more than 1024 neighbours in range).
        backend: ``"torch"``, ``"warp"`` or ``None``.

    Returns:
        (Nq, neighbor_limit) int64 stacked support indices, padded with ``Ns``. Not differentiable.
    """
    impl, q_points, s_points, q_lengths, s_lengths = _checked("radius_search", backend, q_points, s_points, q_lengths,
                                                             s_lengths, True)
    radius = check.positive_float(radius, "radius")
    neighbor_limit = check.positive_int(neighbor_limit, "neighbor_limit")
    return impl(q_points, s_points, q_lengths, s_lengths, radius, neighbor_limit)


def radius_count(
    q_points: torch.Tensor,
    s_points: torch.Tensor,
    q_lengths: torch.Tensor,
    s_lengths: torch.Tensor,
    radius: float,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """(Nq,) int64: how many same-cloud supports lie within ``radius`` (strict) of each query, uncapped.

    Same arguments as :func:`radius_search`; used by :func:`calibrate_neighbor_limits`.
    """
    impl, q_points, s_points, q_lengths, s_lengths = _checked("radius_count", backend, q_points, s_points, q_lengths,
                                                             s_lengths, True)
    radius = check.positive_float(radius, "radius")
    return impl(q_points, s_points, q_lengths, s_lengths, radius)


def knn(
    q_points: torch.Tensor,
    s_points: torch.Tensor,
    k: int,
    q_lengths: torch.Tensor | None = None,
    s_lengths: torch.Tensor | None = None,
    *,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest supports of the same cloud for each query, closest first, ties by smaller index.

    Args:
        q_points: (Nq, 3) float32/float64 queries, finite.
        s_points: (Ns, 3) supports, same dtype and device.
        k: int >= 1; may exceed a cloud's size (missing neighbours are padded). The Warp backend supports
            k <= 1024, or any k when no support cloud is larger than 1024 points.
        q_lengths, s_lengths: (B,) cloud sizes, or both None for a single cloud each.
        backend: ``"torch"``, ``"warp"`` or ``None``.

    Returns:
        ``sq_dists`` (Nq, k) in the points' dtype (``inf`` where padded) and ``indices`` (Nq, k) int64
        (padded with ``Ns``). When autograd is on and an input requires grad, ``sq_dists`` is recomputed
        from the indices with differentiable torch ops (the same arithmetic, so the values are unchanged).
    """
    impl, q_points, s_points, q_lengths, s_lengths = _checked("knn", backend, q_points, s_points, q_lengths,
                                                             s_lengths, False)
    k = check.positive_int(k, "k")
    dist, index = impl(q_points, s_points, k, q_lengths, s_lengths)
    if torch.is_grad_enabled() and (q_points.requires_grad or s_points.requires_grad):
        dist = _differentiable_sq_dists(q_points, s_points, index)
    return dist, index


def _differentiable_sq_dists(q_points, s_points, index):
    ns = s_points.shape[0]
    valid = index < ns
    if ns == 0:
        return torch.full(index.shape, math.inf, dtype=q_points.dtype, device=q_points.device) + 0 * q_points.sum()
    d = q_points[:, None, :] - s_points[index.clamp(max=ns - 1)]
    d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
    return torch.where(valid, d2, torch.full_like(d2, math.inf))
