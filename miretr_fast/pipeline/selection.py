"""Candidate selection: per-candidate poses, filters, global vote, NMS, merge and refit, pruning, duplicate
suppression (paper section 4.3; released-code-notes section 5, ``fast_compute_all_transforms``; step 8 is ours).

Every candidate is handled in one batched op call (``weighted_procrustes``, ``refine_poses``,
``count_inliers``, ``pairwise_add``, ``transform_points``, ``knn`` of :mod:`miretr_fast.ops`); the only Python
loops are the greedy NMS passes over the (C, C) ADD matrix (step 5) and the (K, K) ADD-S matrix of the kept
instances (step 8), sequential by definition (C <= N_c, the number of superpoint correspondences: 128 or 256
for ``complete``; K is the few instances that survive the pruning).

Steps (r_m = ``acceptance_radius``):
1. keep candidates with >= ``min_correspondences`` correspondences;
2. weighted Procrustes per candidate, then inliers (residual < r_m) over its own correspondences; keep those
   with > ``min_inliers``;
3. ``refine_iters`` inlier-weighted refits (:func:`ops.refine_poses`); keep those with > ``min_inliers``;
4. global vote: inliers of every pose over the union of the surviving correspondences; sort by it (the
   inlier ratio over the global correspondences);
5. NMS: greedily take the best remaining pose; every remaining pose within ADD < ``nms_threshold`` *
   diameter joins its cluster, whose correspondences are merged (duplicates removed);
6. refit each cluster from its leader's pose: ``cluster_refine_iters`` + 1 inlier refits over the merged
   correspondences (the authors refit from a plain Procrustes of the merged set, and skip it when there is
   one cluster; starting from the leader keeps a merged outlier from dragging the first fit);
7. pruning: model-point inliers (posed model points with a scene point within r_m; the scene subsampled to
   ``max_scene_points``); keep instances with > ``prune_factor`` * max;
8. duplicate suppression (not in the authors' pipeline; ``duplicate_threshold``, None / 0 = off): the kept
   instances, ranked by their model-point inliers (the output order), go through a greedy NMS by ADD-S /
   diameter < ``duplicate_threshold`` (ADD-S symmetrised as the max of both directions, on a fixed random
   subset of ``DUPLICATE_POINTS`` model points drawn with ``seed``); only the best of each group stays, with
   its correspondences. Poses of a symmetric part that differ by a symmetry rotation have a large ADD (step 5
   keeps both) but ADD-S ~ 0: without this step one physical instance came back 2-3 times.
If no candidate passes step 1, one pose is fitted to all correspondences (Procrustes + ``refine_iters``
refits), as the authors do, and then pruned like the others (one pose: nothing to de-duplicate).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from miretr_fast import ops

from .config import PipelineConfig

DUPLICATE_POINTS = 256  # model points (a fixed random subset, cfg.seed) of the ADD-S duplicate test (step 8)


@dataclass
class Instances:
    """K registered instances, best first (by model-point inliers).

    ``R`` (K, 3, 3), ``t`` (K, 3): model -> scene; ``inliers`` (K,) int64 model points with a scene point within
    r_m; ``scores`` (K,) = inliers / model points; ``votes`` (K,) int64 global-vote inliers of the cluster
    leader; ``corr_src`` / ``corr_ref`` (Q, 3) and ``corr_instance`` (Q,): the merged correspondences of the
    kept instances; ``num_candidates`` dict of how many candidates survived each step (``kept``: the pruning's
    survivors, ``duplicates``: how many of those step 8 dropped).
    """

    R: torch.Tensor
    t: torch.Tensor
    inliers: torch.Tensor
    scores: torch.Tensor
    votes: torch.Tensor
    corr_src: torch.Tensor
    corr_ref: torch.Tensor
    corr_instance: torch.Tensor
    num_candidates: dict

    def __len__(self) -> int:
        return int(self.R.shape[0])

    @property
    def poses(self) -> torch.Tensor:
        """(K, 4, 4) homogeneous poses."""
        T = torch.eye(4, dtype=self.R.dtype, device=self.R.device).repeat(len(self), 1, 1)
        T[:, :3, :3] = self.R
        T[:, :3, 3] = self.t
        return T


def _segments(lengths: torch.Tensor, total: int) -> torch.Tensor:
    """(total,) segment index of each stacked row; ``total`` = ``lengths.sum()``, given so that CUDA need not
    read it back."""
    return torch.repeat_interleave(torch.arange(lengths.numel(), device=lengths.device), lengths, output_size=total)


def _indices(keep: torch.Tensor) -> torch.Tensor:
    """(n,) int64 positions where the bool ``keep`` is True: the one host synchronisation of a filter step;
    every array of the step is then gathered with it (a boolean index would synchronise once per array)."""
    return torch.nonzero(keep).squeeze(1)


def _keep_segments(kept: torch.Tensor, keep: torch.Tensor, lengths: torch.Tensor, *arrays):
    """The segments ``kept`` (= ``_indices(keep)``) of stacked arrays, with their lengths."""
    rows = _indices(keep[_segments(lengths, arrays[0].shape[0])])
    return (lengths[kept],) + tuple(a[rows] for a in arrays)


def greedy_nms(dist: np.ndarray, threshold: float) -> np.ndarray:
    """Cluster index of each pose, for poses already sorted best first: pose i, if unassigned, leads a new
    cluster and takes every unassigned pose j with ``dist[i, j] < threshold``."""
    c = dist.shape[0]
    cluster = np.full(c, -1, dtype=np.int64)
    k = 0
    for i in range(c):
        if cluster[i] >= 0:
            continue
        take = (cluster < 0) & (dist[i] < threshold)
        take[i] = True
        cluster[take] = k
        k += 1
    return cluster


def model_point_inliers(R, t, model_points, scene_points, radius: float, backend=None,
                        neighbor_backend=None) -> torch.Tensor:
    """(K,) int64: posed model points whose nearest scene point is closer than ``radius`` (``Cal_Inliers``);
    the nearest-point search runs on ``neighbor_backend`` (None = ``backend``)."""
    k, m = R.shape[0], model_points.shape[0]
    if k == 0 or scene_points.shape[0] == 0:
        return torch.zeros(k, dtype=torch.int64, device=R.device)
    moved = ops.transform_points(R, t, model_points, backend=backend).reshape(-1, 3)
    d2, _ = ops.knn(moved, scene_points, 1, backend=neighbor_backend or backend)
    return (d2[:, 0] < radius * radius).reshape(k, m).sum(1)


def _empty(dtype, device, counts) -> Instances:
    z3 = torch.zeros((0, 3), dtype=dtype, device=device)
    zi = torch.zeros(0, dtype=torch.int64, device=device)
    return Instances(torch.zeros((0, 3, 3), dtype=dtype, device=device), z3, zi, torch.zeros(0, dtype=dtype,
                     device=device), zi, z3, z3.clone(), zi.clone(), counts)


def select_instances(src: torch.Tensor, ref: torch.Tensor, weights: torch.Tensor, lengths: torch.Tensor,
                     model_points: torch.Tensor, scene_points: torch.Tensor, diameter: float,
                     config: PipelineConfig = PipelineConfig(), keys: torch.Tensor | None = None,
                     backend: str | None = None, trace: dict | None = None,
                     neighbor_backend: str | None = None) -> Instances:
    """Poses of the instances from per-candidate correspondences (steps in the module docstring).

    Args:
        src (Q, 3) model points, ref (Q, 3) scene points, weights (Q,) >= 0 (matching confidences), stacked
            candidate by candidate with ``lengths`` (C,).
        model_points (M, 3): the model cloud for NMS (ADD) and pruning; scene_points (S, 3): for pruning.
        diameter: the model's diameter (ADD is divided by it).
        keys: optional (Q,) int64 id of each correspondence's (scene point, model point) pair; equal keys are
            merged once. Default: no de-duplication.
        backend: op backend (None = current default).
        neighbor_backend: backend of the nearest-scene-point search of the pruning step (None = ``backend``);
            :func:`miretr_fast.pipeline.register` passes the pyramid's, so that a CPU selection on the torch
            reference (``backend="auto"``) does not brute-force it (tens of seconds for a 20k-point scene).
        trace: optional dict, filled with the surviving candidates of every step (diagnostics,
            ``tools/diagnose_recall.py``): ``trace[step] = {"ids": (n,) original candidate indices, "R", "t"}``
            (poses in the input units) for the steps ``fit_all`` (first fit of every candidate with enough
            correspondences, with ``inliers``), ``fit`` (its survivors), ``refined``, ``nms`` (the cluster
            leaders' poses before the refit, with ``votes`` and ``cluster``: the cluster of each refined
            candidate, in ``trace["refined"]`` order), ``merged`` (the refitted clusters, ``ids`` = leaders,
            with model-point ``inliers``), ``deduplicated`` (the pruning's survivors that step 8 keeps, in
            ``merged`` order, with ``inliers``) and ``kept`` (the output order).
    """
    cfg, tau = config, float(config.acceptance_radius)
    dtype, device = src.dtype, src.device
    if keys is None:
        keys = torch.arange(src.shape[0], device=device)
    if not diameter > 0:
        raise ValueError(f"diameter must be > 0, got {diameter}")
    # work in units of the diameter: every step is scale-equivariant, and float32 Procrustes on centimetre
    # coordinates (cross-covariances ~1e-5) loses orthogonality on the warp backend (an absolute epsilon)
    scale = 1.0 / float(diameter)
    src, ref, model_points, scene_points = src * scale, ref * scale, model_points * scale, scene_points * scale
    tau, diameter = tau * scale, 1.0
    rec = None
    if trace is not None:
        def rec(step, ids, R, t, **extra):
            trace[step] = {"ids": ids.clone(), "R": R.clone(), "t": t / scale, **extra}
    inst = _select(src, ref, weights, lengths, model_points, scene_points, diameter, cfg, tau, keys, backend, rec,
                   neighbor_backend)
    inst.t, inst.corr_src, inst.corr_ref = inst.t / scale, inst.corr_src / scale, inst.corr_ref / scale
    return inst


def _select(src, ref, weights, lengths, model_points, scene_points, diameter, cfg, tau, keys, backend, rec=None,
            neighbor_backend=None):
    dtype, device = src.dtype, src.device
    ids = torch.arange(lengths.numel(), device=device)  # original candidate index of each survivor
    counts = {"candidates": int(lengths.numel())}
    gen = torch.Generator().manual_seed(int(cfg.seed))
    if scene_points.shape[0] > cfg.max_scene_points:
        pick = torch.randperm(scene_points.shape[0], generator=gen)[: cfg.max_scene_points].to(device)
        scene_points = scene_points[pick]

    # 1. enough correspondences
    keep = lengths >= cfg.min_correspondences
    kept = _indices(keep)
    counts["enough_correspondences"] = int(kept.numel())
    if counts["enough_correspondences"] == 0:
        if src.shape[0] < 3:
            return _empty(dtype, device, counts)
        one = torch.tensor([src.shape[0]], device=device)
        R, t = ops.weighted_procrustes(src, ref, weights, one, backend=backend)
        R, t, _ = ops.refine_poses(R, t, src, ref, weights, one, tau, cfg.refine_iters, backend=backend)
        inl = model_point_inliers(R, t, model_points, scene_points, tau, backend, neighbor_backend)
        counts["fallback"] = 1
        if int(inl[0]) == 0:
            return _empty(dtype, device, counts)
        return Instances(R, t, inl, inl.to(dtype) / model_points.shape[0],
                         ops.count_inliers(R, t, src, ref, tau, backend=backend), src, ref,
                         torch.zeros(src.shape[0], dtype=torch.int64, device=device), counts)
    lengths, src, ref, weights, keys = _keep_segments(kept, keep, lengths, src, ref, weights, keys)
    ids = ids[kept]

    # 2. Procrustes, inlier filter
    R, t = ops.weighted_procrustes(src, ref, weights, lengths, backend=backend)
    R, t, n_in = ops.refine_poses(R, t, src, ref, weights, lengths, tau, 0, backend=backend)
    keep = n_in > cfg.min_inliers
    kept = _indices(keep)
    counts["inliers_fit"] = int(kept.numel())
    if rec is not None:
        rec("fit_all", ids, R, t, inliers=n_in.clone())
    if kept.numel() == 0:
        return _empty(dtype, device, counts)
    R, t, ids = R[kept], t[kept], ids[kept]
    lengths, src, ref, weights, keys = _keep_segments(kept, keep, lengths, src, ref, weights, keys)
    if rec is not None:
        rec("fit", ids, R, t)

    # 3. refinement, inlier filter
    R, t, n_in = ops.refine_poses(R, t, src, ref, weights, lengths, tau, cfg.refine_iters, backend=backend)
    keep = n_in > cfg.min_inliers
    kept = _indices(keep)
    counts["inliers_refined"] = int(kept.numel())
    if kept.numel() == 0:
        return _empty(dtype, device, counts)
    R, t, ids = R[kept], t[kept], ids[kept]
    lengths, src, ref, weights, keys = _keep_segments(kept, keep, lengths, src, ref, weights, keys)
    seg = _segments(lengths, src.shape[0])
    if rec is not None:
        rec("refined", ids, R, t)

    # 4. global vote over the union of the surviving correspondences
    uniq, first = _unique_first(keys)
    votes = ops.count_inliers(R, t, src[first], ref[first], tau, backend=backend)
    order = torch.sort(-votes, stable=True).indices
    R, t, votes, ids = R[order], t[order], votes[order], ids[order]
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=device)

    # 5. NMS by ADD / diameter
    dist = ops.pairwise_add(R, t, model_points, backend=backend) / float(diameter)
    cluster_np = greedy_nms(dist.cpu().numpy(), cfg.nms_threshold)
    cluster = torch.from_numpy(cluster_np).to(device)
    num_clusters = int(cluster_np.max()) + 1
    counts["clusters"] = num_clusters
    leader = torch.zeros(num_clusters, dtype=torch.int64, device=device)
    leader.scatter_reduce_(0, cluster, torch.arange(cluster.numel(), device=device), "amin", include_self=False)
    if rec is not None:
        rec("nms", ids[leader], R[leader], t[leader], cluster=cluster[rank], votes=votes[leader].clone())

    # merge: the correspondences of each cluster, de-duplicated, stacked cluster by cluster
    corr_cluster = cluster[rank[seg]]
    width = int(keys.max()) + 1 if keys.numel() else 1
    merged_key = corr_cluster * width + keys
    _, first = _unique_first(merged_key)  # sorted by merged key -> grouped by cluster
    m_src, m_ref, m_w, m_cluster = src[first], ref[first], weights[first], corr_cluster[first]
    # a scatter, not bincount: on CUDA bincount reads the maximum back to the host
    m_len = torch.zeros(num_clusters, dtype=torch.int64, device=device).scatter_add_(
        0, m_cluster, torch.ones_like(m_cluster))

    # 6. refit each cluster from its leader
    R, t, _ = ops.refine_poses(R[leader], t[leader], m_src, m_ref, m_w, m_len, tau, cfg.cluster_refine_iters + 1,
                               backend=backend)
    votes, ids = votes[leader], ids[leader]

    # 7. pruning by model-point inliers
    inl = model_point_inliers(R, t, model_points, scene_points, tau, backend, neighbor_backend)
    keep = inl > cfg.prune_factor * inl.max()
    kept = _indices(keep)
    counts["kept"] = int(kept.numel())
    if rec is not None:
        rec("merged", ids, R, t, inliers=inl.clone())

    # 8. duplicate suppression by ADD-S among the kept instances, ranked by model-point inliers (as the output)
    if cfg.duplicate_threshold and kept.numel() > 1:
        kept = kept[torch.sort(-inl[kept], stable=True).indices]  # best first, the output's order
        pts = model_points
        if pts.shape[0] > DUPLICATE_POINTS:
            sub = torch.Generator().manual_seed(int(cfg.seed))
            pts = pts[torch.randperm(pts.shape[0], generator=sub)[:DUPLICATE_POINTS].to(device)]
        d = ops.pairwise_add(R[kept], t[kept], pts, symmetric=True, backend=backend) / float(diameter)
        d = torch.maximum(d, d.T)  # both posed models cover the other
        dup_cluster = greedy_nms(d.cpu().numpy(), float(cfg.duplicate_threshold))
        leaders = np.unique(dup_cluster, return_index=True)[1]  # the best of each group survives
        survivors = kept[torch.from_numpy(leaders).to(device)]
        keep = torch.zeros_like(keep)
        keep[survivors] = True
        kept = torch.sort(survivors).values  # ascending, as _indices(keep) would give them
    counts["duplicates"] = counts["kept"] - int(kept.numel())
    if rec is not None:
        rec("deduplicated", ids[kept], R[kept], t[kept], inliers=inl[kept].clone())
    R, t, inl, votes, ids = R[kept], t[kept], inl[kept], votes[kept], ids[kept]
    new_id = torch.cumsum(keep.long(), 0) - 1
    corr_rows = _indices(keep[m_cluster])
    order = torch.sort(-inl, stable=True).indices
    R, t, inl, votes, ids = R[order], t[order], inl[order], votes[order], ids[order]
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=device)
    if rec is not None:
        rec("kept", ids, R, t, inliers=inl.clone())
    return Instances(R, t, inl, inl.to(dtype) / model_points.shape[0], votes, m_src[corr_rows], m_ref[corr_rows],
                     rank[new_id[m_cluster[corr_rows]]], counts)


def _unique_first(keys: torch.Tensor):
    """Sorted unique keys and the index of one occurrence (the first in ``keys`` order) of each."""
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    pos = torch.arange(keys.numel(), device=keys.device)
    first = torch.full((uniq.numel(),), keys.numel(), dtype=torch.int64, device=keys.device)
    first.scatter_reduce_(0, inverse, pos, "amin", include_self=True)
    return uniq, first
