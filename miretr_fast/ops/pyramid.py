"""The KPConv preprocessing pyramid (``precompute_data_stack_mode``) and neighbour-limit calibration."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import torch

from . import _validate as check
from ._dispatch import dispatch
from ..reference.pyramid import stage_points
from .neighbors import radius_count


@dataclass
class Pyramid:
    """Per-stage data of a stacked batch (stage 0 = the input cloud).

    Fields (lists over stages; ``S`` = num_stages, ``N_l`` points at stage l):
        points: S tensors (N_l, 3); lengths: S tensors (B,) int64;
        neighbors: S tensors (N_l, limit_l) int64 conv neighbours (stage l in stage l, padded with N_l);
        subsampling: S - 1 tensors (N_{l+1}, limit_l) pooling neighbours (stage l+1 in stage l, padded N_l);
        upsampling: S - 1 tensors (N_l, limit_l) upsampling neighbours (stage l in stage l+1, padded N_{l+1}).
    """

    points: list[torch.Tensor] = field(default_factory=list)
    lengths: list[torch.Tensor] = field(default_factory=list)
    neighbors: list[torch.Tensor] = field(default_factory=list)
    subsampling: list[torch.Tensor] = field(default_factory=list)
    upsampling: list[torch.Tensor] = field(default_factory=list)

    def to(self, device) -> "Pyramid":
        """A copy with every tensor on ``device``."""
        move = lambda ts: [t.to(device) for t in ts]  # noqa: E731
        return Pyramid(move(self.points), move(self.lengths), move(self.neighbors), move(self.subsampling),
                       move(self.upsampling))


def _limits(neighbor_limits, num_stages: int) -> list[int]:
    if isinstance(neighbor_limits, torch.Tensor):
        neighbor_limits = neighbor_limits.tolist()
    if not isinstance(neighbor_limits, (list, tuple)):
        raise TypeError(f"neighbor_limits must be a list of ints, got {type(neighbor_limits).__name__}")
    if len(neighbor_limits) != num_stages:
        raise ValueError(f"neighbor_limits must have num_stages={num_stages} entries, got {len(neighbor_limits)}")
    return [check.positive_int(v, f"neighbor_limits[{i}]") for i, v in enumerate(neighbor_limits)]


def _stage_points(points, lengths, num_stages, voxel_size, backend):
    """Stage clouds of validated ``points`` / ``lengths``. The coarser stages subsample the previous stage's
    output directly through the backend (no re-validation: that data is this function's own output)."""
    subsample = dispatch(backend, points.device, "grid_subsample", "grid_subsample")
    return stage_points(subsample, points, lengths, num_stages, voxel_size)


def precompute_pyramid(
    points: torch.Tensor,
    lengths: torch.Tensor,
    num_stages: int,
    voxel_size: float,
    radius: float,
    neighbor_limits,
    *,
    backend: str | None = None,
) -> Pyramid:
    """Points and neighbour indices of every stage, as the authors' ``generate_input_data`` computes them.

    Stage 0 is ``points`` as given (not subsampled again); stage l+1 = ``grid_subsample(stage l, 2 v_l)``
    with ``v_l = voxel_size * 2**l``. With ``r_l = radius * 2**l`` (configs: radius = 2.5 voxel_size):
    conv neighbours query stage l in stage l within r_l; pooling neighbours query stage l+1 in stage l within
    r_l; upsampling neighbours query stage l in stage l+1 within 2 r_l. All three use ``neighbor_limits[l]``
    as MIRETR does (GeoTransformer uses ``neighbor_limits[l+1]`` for upsampling). Everything runs on the
    device of ``points``; several clouds (e.g. scene + model) go in one stacked call.

    Args:
        points: (N, 3) float32/float64; lengths: (B,) cloud sizes.
        num_stages: int >= 1; voxel_size, radius: floats > 0; neighbor_limits: num_stages ints >= 1.
        backend: ``"torch"``, ``"warp"`` or ``None`` (the Warp path, :mod:`miretr_fast.bindings.pyramid`, reads
            each stage's bounds once, builds one cell grid over all stages and runs every query in one launch).
    """
    points, lengths = check.points_with_lengths(points, lengths)
    num_stages = check.positive_int(num_stages, "num_stages")
    voxel_size = check.positive_float(voxel_size, "voxel_size")
    radius = check.positive_float(radius, "radius")
    limits = _limits(neighbor_limits, num_stages)
    impl = dispatch(backend, points.device, "pyramid", "pyramid")
    radii = [radius * 2**s for s in range(num_stages)]
    pts, lens, conv, pool, up = impl(points, lengths, num_stages, voxel_size, radii, limits)
    return Pyramid(pts, lens, conv, pool, up)


def calibrate_neighbor_limits(
    samples: Iterable,
    num_stages: int,
    voxel_size: float,
    radius: float,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
    *,
    backend: str | None = None,
) -> list[int]:
    """Per-stage neighbour limits: the ``keep_ratio`` percentile of conv-neighbour counts over samples.

    As GeoTransformer's ``calibrate_neighbors_stack_mode`` / the authors' ``calibrate_neighbors``: counts are
    capped at ``hist_n = ceil(4/3 pi (radius / voxel_size + 1)**3)`` and histogrammed over ``[0, hist_n)``
    (a count reaching the cap is dropped, as there); samples are consumed until every stage has histogrammed
    more than ``sample_threshold`` query points (or the samples run out); the limit of stage l is the number
    of bins whose cumulative count is below ``keep_ratio`` of the total. Unlike there, a limit is at least 1.

    Args:
        samples: an iterable of ``(points (N, 3), lengths (B,))`` stacked batches (e.g. scene + model).
        num_stages, voxel_size, radius: as :func:`precompute_pyramid`.
        keep_ratio: float in (0, 1]; sample_threshold: int >= 0.

    Returns:
        ``num_stages`` Python ints.
    """
    num_stages = check.positive_int(num_stages, "num_stages")
    voxel_size = check.positive_float(voxel_size, "voxel_size")
    radius = check.positive_float(radius, "radius")
    keep_ratio = check.positive_float(keep_ratio, "keep_ratio")
    if keep_ratio > 1.0:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    if isinstance(sample_threshold, bool) or not isinstance(sample_threshold, int) or sample_threshold < 0:
        raise ValueError(f"sample_threshold must be an int >= 0, got {sample_threshold!r}")
    hist_n = int(math.ceil(4.0 / 3.0 * math.pi * (radius / voxel_size + 1.0) ** 3))
    hists = torch.zeros((num_stages, hist_n), dtype=torch.int64)
    seen = 0
    for i, sample in enumerate(samples):
        if not isinstance(sample, (tuple, list)) or len(sample) != 2:
            raise TypeError(f"samples[{i}] must be a (points, lengths) pair")
        points = check.points(sample[0], f"samples[{i}] points")
        lengths = check.lengths(sample[1], f"samples[{i}] lengths", points.shape[0], points.device)
        pts, lens = _stage_points(points, lengths, num_stages, voxel_size, backend)
        for s in range(num_stages):
            counts = radius_count(pts[s], pts[s], lens[s], lens[s], radius * 2**s, backend=backend)
            counts = counts.clamp(max=hist_n)
            hists[s] += torch.bincount(counts, minlength=hist_n + 1)[:hist_n].cpu()
        seen += 1
        if int(hists.sum(1).min()) > sample_threshold:
            break
    if seen == 0:
        raise ValueError("samples must contain at least one (points, lengths) pair")
    cum = hists.cumsum(1)
    limits = (cum < keep_ratio * cum[:, -1:]).sum(1)
    return [max(1, int(v)) for v in limits]
