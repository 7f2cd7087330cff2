"""The top-level MIRETR model (paper section 4; released-code-notes sections 3-6).

``MIRETR(config)(batch)`` runs, on one scene (ref) / model (src) pair stacked as two clouds (ref first, the
authors' batch size 1):

1. the KPConv-FPN backbone -> 1024-d stage-3 superpoint features and 256-d stage-1 fine features;
2. the point-to-node partition of the stage-1 points to the stage-3 superpoints (patches of K = 64 points);
3. the superpoint kNN graph of each cloud (k = 32 / 16, self included), the geometric structure embedding
   over those pairs, geodesic distances over the scene kNN graph and their embedding;
4. the instance-aware geometric transformer -> superpoint features and instance masks per masking block;
5. superpoint matching (global top N_c);
6. with GT poses (``batch["transforms"]``): the ground truth, N_g sampled GT superpoint correspondences,
   their instance candidates built with the GT instance masks, the optimal-transport log assignment over each
   candidate's fine features and its GT labels -- everything :class:`~miretr_fast.model.losses.MIRETRLoss`
   needs.

Every geometric op goes through :mod:`miretr_fast.ops`, so ``miretr_fast.use_backend("warp")`` swaps them all.

Deviations from the authors' code (see also :mod:`miretr_fast.model.losses`):

- point-to-node partition: the corrected GeoTransformer variant (each node lists the nearest of its own
  members) instead of the authors' "bug" variant (nearest K overall, then non-members dropped);
- geodesic distances: exact hop-bounded shortest paths inside each superpoint's kNN ball
  (:func:`miretr_fast.ops.geodesic_distances`), not the first-found BFS path over dense N x N maps; the
  search graph is the same kNN graph as the attention (the authors build a separate one with k - 1);
- the kNN-distance masks the authors compute but never use are not computed;
- candidate points are sampled with torch's RNG (``generator``), not Python's ``random.sample``; the N_g GT
  correspondences too, by random keys in slots of a host-known size (the same uniform sample of the positives,
  without reading their count back);
- dense cross-attention uses ``torch.nn.functional.scaled_dot_product_attention`` (the same math).

Batch format (a dict; ``batch["pyramid"]`` may instead hold an object or dict with the same lists):
``points``, ``lengths``, ``neighbors``, ``subsampling``, ``upsampling`` -- lists over the 4 stages as
:func:`miretr_fast.ops.precompute_pyramid` returns them, with 2 clouds per stage (scene, then model);
optional ``features`` (N0, 1) (default: ones); optional ``stage_lengths`` (the pyramid's lengths as host ints,
one list per stage, as the collate adds them: spares the model a device-to-host read; trusted, checked only
against the point counts); optional ``matching``, a dict of the superpoint matching's
``num_correspondences`` (default: the config's N_c) and ``per_ref`` (see
:func:`~miretr_fast.model.superpoint_matching`; default None, the global top N_c), as the inference pipeline
sets them; optional ``transforms`` (I, 4, 4) GT poses model -> scene
(or the collate's ``poses`` list of one pair). When the batch holds the collate's ``gt`` list
(:func:`miretr_fast.data.collate.collate`), its superpoint correspondences, overlaps and instance labels are
used; otherwise :func:`~miretr_fast.model.losses.build_targets` derives them from the poses.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from miretr_fast import ops
from miretr_fast.reference.gather import gather_rows
from miretr_fast.reference.random_keys import uniform_keys
from miretr_fast.nn.geometric_embedding import GeodesicEmbedding, GeometricStructureEmbedding
from miretr_fast.nn.optimal_transport import LearnableLogOptimalTransport

from . import losses as L
from .backbone import KPConvFPN
from .config import MIRETRConfig
from .matching import superpoint_matching
from .transformer import InstanceAwareGeometricTransformer

PYRAMID_FIELDS = ("points", "lengths", "neighbors", "subsampling", "upsampling")


def pyramid_fields(batch) -> dict:
    """The pyramid lists of a batch (``batch[...]``, or ``batch["pyramid"]`` as a dict or an object)."""
    src = batch.get("pyramid", batch) if isinstance(batch, dict) else batch
    get = (lambda k: src[k]) if isinstance(src, dict) else (lambda k: getattr(src, k))
    try:
        return {k: list(get(k)) for k in PYRAMID_FIELDS}
    except (KeyError, AttributeError) as e:
        raise ValueError(f"batch lacks the pyramid field {e}; expected {PYRAMID_FIELDS}") from None


def batch_transforms(batch):
    """GT poses (I, 4, 4) model -> scene of a one-pair batch: ``batch["transforms"]``, or the collate's
    ``batch["poses"][0]``; None if absent."""
    if not isinstance(batch, dict):
        return None
    if batch.get("transforms") is not None:
        return batch["transforms"]
    poses = batch.get("poses")
    if poses is None:
        return None
    if isinstance(poses, (list, tuple)):
        if len(poses) != 1:
            raise ValueError(f"MIRETR takes one scene/model pair per batch, got {len(poses)}")
        return poses[0]
    return poses


def _split_pairs(*lengths: tuple[torch.Tensor, str]) -> list[int]:
    """The (scene, model) sizes of each ``(lengths, name)`` stage as host ints, in one device-to-host read."""
    for x, name in lengths:
        if x.numel() != 2:
            raise ValueError(f"{name} must hold 2 clouds (scene, model), got {x.numel()}")
    return [int(v) for v in torch.cat([x for x, _ in lengths]).tolist()]


def _pair_sizes(batch, pts, lens) -> list[int]:
    """(scene, model) sizes of stages 3 and 1: from the collate's host-side ``stage_lengths`` when the batch has
    them (checked against the point counts), else read from the device lengths."""
    host = batch.get("stage_lengths") if isinstance(batch, dict) else None
    if host is None:
        return _split_pairs((lens[3], "lengths[3]"), (lens[1], "lengths[1]"))
    try:
        sizes = [int(v) for l in (3, 1) for v in host[l]]
    except (TypeError, ValueError, IndexError):
        raise ValueError("batch['stage_lengths'] must hold one list of cloud sizes per stage") from None
    if len(sizes) != 4:
        raise ValueError(f"stage_lengths must hold 2 clouds (scene, model) per stage, got {host[3]} and {host[1]}")
    for l, pair in ((3, sizes[:2]), (1, sizes[2:])):
        if min(pair) < 0 or sum(pair) != pts[l].shape[0]:
            raise ValueError(f"stage_lengths[{l}] = {pair} does not split the stage's {pts[l].shape[0]} points")
    return sizes


def _localise(idx: torch.Tensor, valid: torch.Tensor, offset: int, pad: int) -> torch.Tensor:
    return torch.where(valid, idx - offset, torch.full_like(idx, pad))


def build_candidates(ref_knn, src_knn, ref_neighbor_masks, ref_patches, src_patches, ref_anchor, src_anchor,
                     max_points: int, num_ref_points: int, num_src_points: int,
                     generator: torch.Generator | None = None):
    """Instance candidates of superpoint correspondences (paper section 4.2; notes section 5), vectorised.

    For correspondence (i, j): the scene superpoints ``ref_knn[i]`` kept by ``ref_neighbor_masks[i]`` (n of
    them) and the first n valid model superpoints of ``src_knn[j]``; the candidate holds the points of all
    their patches, at most ``max_points`` per side drawn at random (``generator``) among the valid ones.

    Args:
        ref_knn (N, k), src_knn (M, k): superpoint kNN, padded with N / M.
        ref_neighbor_masks (N, k) bool: instance masks (GT in training, predicted at test time).
        ref_patches, src_patches: ``(indices (N, K) padded with the point count, masks (N, K))``.
        ref_anchor, src_anchor (P,) int64: the correspondences.
        num_ref_points, num_src_points: stage-1 point counts (the patches' padding values).
    Returns:
        ``ref_idx (P, A)``, ``ref_masks (P, A)``, ``src_idx (P, B)``, ``src_masks (P, B)`` with A, B <=
        max_points; indices into the stage-1 points of each cloud, padded with that cloud's point count.
    """
    n, m = ref_knn.shape[0], src_knn.shape[0]
    rk = ref_knn[ref_anchor]  # (P, k)
    r_keep = ref_neighbor_masks[ref_anchor] & (rk < n)
    count = r_keep.sum(1, keepdim=True)
    sk = src_knn[src_anchor]
    s_valid = sk < m
    rank = torch.cumsum(s_valid.long(), 1)  # first `count` valid model neighbours
    s_keep = s_valid & (rank <= count)

    def gather(knn, keep, patches, num_nodes, num_points):
        idx, msk = patches
        idx_pad = torch.cat([idx, idx.new_full((1, idx.shape[1]), num_points)], 0)
        msk_pad = torch.cat([msk, msk.new_zeros(1, msk.shape[1])], 0)
        nodes = torch.where(keep, knn, torch.full_like(knn, num_nodes))
        pidx = idx_pad[nodes].flatten(1)  # (P, k*K)
        pmsk = (msk_pad[nodes] & keep[..., None]).flatten(1)
        width = min(max_points, pidx.shape[1])
        key = uniform_keys(tuple(pidx.shape), generator, pidx.device)
        key = torch.where(pmsk, key, torch.full_like(key, -1.0))
        top, sel = key.topk(width, dim=1)
        ok = top >= 0
        return torch.where(ok, pidx.gather(1, sel), torch.full_like(sel, num_points)), ok

    ref_idx, ref_masks = gather(rk, r_keep, ref_patches, n, num_ref_points)
    src_idx, src_masks = gather(sk, s_keep, src_patches, m, num_src_points)
    return ref_idx, ref_masks, src_idx, src_masks


class MIRETR(nn.Module):
    """Faithful MIRETR on :mod:`miretr_fast.ops`. See the module docstring for the batch format.

    ``forward(batch)`` returns a dict:
      - ``ref_node_feats`` (N, 256), ``src_node_feats`` (M, 256): transformer output features;
      - ``ref_nodes`` (N, 3), ``src_nodes`` (M, 3): superpoints; ``ref_points`` (Nr, 3), ``src_points``
        (Ns, 3): stage-1 points; ``ref_feats`` (Nr, 256), ``src_feats`` (Ns, 256): fine features;
      - ``ref_knn`` (N, k), ``src_knn`` (M, k): superpoint kNN (padded with N / M);
      - ``ref_patches`` / ``src_patches``: ``(indices (N, K) padded with Nr, masks (N, K))``;
        ``ref_node_masks`` (N,), ``src_node_masks`` (M,): superpoints with a non-empty patch;
        ``ref_point_to_node`` (Nr,), ``src_point_to_node`` (Ns,);
      - ``mask_logits``: list of N_t (N, k) logits; ``masks``: list of N_t (N, k) bool attend-masks
        (``masks[-1]`` at the transformer's threshold); ``geodesic`` (N, k) scene geodesic distances;
      - ``corr_ref``, ``corr_src``, ``corr_scores``: the top N_c superpoint correspondences (``batch["matching"]``;
        absent with ``superpoint_matches=False``);
      - with ``batch["transforms"]``: ``targets`` (:class:`~miretr_fast.model.losses.Targets`),
        ``gt_corr_sel`` (indices of the sampled GT correspondences,
        :func:`~miretr_fast.model.losses.sample_gt_correspondence_slots`), ``gt_corr_valid`` (which of them are
        sampled positives; the others' candidates are empty and the losses leave them out) and ``candidates``
        (dict with ``ref_idx``, ``ref_masks``, ``src_idx``, ``src_masks``, ``log_assignment`` (P, A+1, B+1),
        ``labels``).
    """

    def __init__(self, config: MIRETRConfig):
        super().__init__()
        self.config = config
        tc, mc = config.transformer, config.matching
        self.backbone = KPConvFPN(config)
        if tc.input_dim != self.backbone.superpoint_dim:
            raise ValueError(f"transformer.input_dim={tc.input_dim} must equal the backbone's superpoint width "
                             f"{self.backbone.superpoint_dim} (16 x init_dim)")
        self.embedding = GeometricStructureEmbedding(tc.hidden_dim, tc.sigma_d, tc.sigma_a, tc.angle_k)
        self.geodesic_embedding = GeodesicEmbedding(tc.hidden_dim, tc.sigma_d)
        self.transformer = InstanceAwareGeometricTransformer(tc)
        self.optimal_transport = LearnableLogOptimalTransport(mc.sinkhorn_iters, mc.dustbin_init)

    # ------------------------------------------------------------------ pieces usable by the pipeline
    def candidate_assignment(self, out: dict, ref_anchor, src_anchor, ref_neighbor_masks,
                             generator: torch.Generator | None = None, anchor_valid=None) -> dict:
        """Instance candidates for correspondences (ref_anchor, src_anchor) and their OT log assignment
        ``(P, A+1, B+1)`` on ``<f_ref, f_src> / sqrt(C)`` of the fine features (dustbin included).
        ``anchor_valid`` (P,) bool, when given, empties the candidates of the False correspondences (no valid
        point on either side: no label, no gradient)."""
        ref_idx, ref_masks, src_idx, src_masks = build_candidates(
            out["ref_knn"], out["src_knn"], ref_neighbor_masks, out["ref_patches"], out["src_patches"],
            ref_anchor, src_anchor, self.config.matching.max_candidate_points, out["ref_points"].shape[0],
            out["src_points"].shape[0], generator)
        if anchor_valid is not None:
            ref_masks, src_masks = ref_masks & anchor_valid[:, None], src_masks & anchor_valid[:, None]
        rf = gather_rows(torch.cat([out["ref_feats"], out["ref_feats"].new_zeros(1, out["ref_feats"].shape[1])]),
                         ref_idx)
        sf = gather_rows(torch.cat([out["src_feats"], out["src_feats"].new_zeros(1, out["src_feats"].shape[1])]),
                         src_idx)
        scores = torch.einsum("pac,pbc->pab", rf, sf) / math.sqrt(rf.shape[-1])
        # the working dtype of the points (float32/float64), up from autocast's half precision
        log_assignment = self.optimal_transport(scores.to(out["ref_points"].dtype), ref_masks, src_masks)
        return {"ref_idx": ref_idx, "ref_masks": ref_masks, "src_idx": src_idx, "src_masks": src_masks,
                "log_assignment": log_assignment}

    # ------------------------------------------------------------------ forward
    def forward(self, batch: dict, generator: torch.Generator | None = None, *,
                superpoint_matches: bool = True) -> dict:
        """See the class docstring; ``superpoint_matches=False`` leaves out ``corr_ref`` / ``corr_src`` /
        ``corr_scores`` (no loss reads them, and their count is a host read), as the trainer does."""
        # every op input below comes from the pyramid (checked when it was built) or from this model, so the
        # ops skip their value checks, each a host synchronisation on CUDA (ops.trusted_inputs)
        with ops.trusted_inputs():
            return self._forward(batch, generator, superpoint_matches)

    def _forward(self, batch: dict, generator: torch.Generator | None, superpoint_matches: bool = True) -> dict:
        cfg, tc = self.config, self.config.transformer
        pyr = pyramid_fields(batch)
        pts, lens = pyr["points"], pyr["lengths"]
        if len(pts) != cfg.backbone.num_stages:
            raise ValueError(f"the pyramid must have {cfg.backbone.num_stages} stages, got {len(pts)}")
        feats0 = batch.get("features") if isinstance(batch, dict) else None
        if feats0 is None:
            feats0 = pts[0].new_ones((pts[0].shape[0], cfg.backbone.input_dim))
        with torch.autocast(pts[0].device.type, enabled=False):  # the KPConv ops take float32/float64 only
            feats_s3, feats_s1 = self.backbone(feats0, pyr)
        n, m, nr, ns = _pair_sizes(batch, pts, lens)
        nodes, points1 = pts[3], pts[1]
        ref_nodes, src_nodes = nodes[:n], nodes[n:]
        ref_points, src_points = points1[:nr], points1[nr:]

        with torch.no_grad():
            p2n, node_masks, knn_idx, knn_masks = ops.point_to_node_partition(
                points1, nodes, cfg.matching.patch_size, lens[1], lens[3])
            ref_patches = (_localise(knn_idx[:n], knn_masks[:n], 0, nr), knn_masks[:n])
            src_patches = (_localise(knn_idx[n:], knn_masks[n:], nr, ns), knn_masks[n:])
            _, sp_knn = ops.knn(nodes, nodes, tc.num_neighbors, lens[3], lens[3])
            ref_knn = _localise(sp_knn[:n], sp_knn[:n] < n + m, 0, n)
            src_knn = _localise(sp_knn[n:], sp_knn[n:] < n + m, n, m)
            geodesic = ops.geodesic_distances(ref_nodes, lens[3][:1], ref_knn, tc.geodesic_radius,
                                              tc.geodesic_steps)

        # both clouds' embeddings in one pass over the stacked kNN (ops.knn pads it with n + m; the clouds' graphs
        # never join)
        with torch.autocast(pts[0].device.type, enabled=False):  # embeddings stay float32 (op inputs)
            rde, emb = self.embedding.embed(nodes, sp_knn)
            geo_emb = self.geodesic_embedding(geodesic)
        t = self.transformer(feats_s3, n, sp_knn, emb, rde[:n] + geo_emb, geo_emb)
        out = {
            "ref_node_feats": t["ref_feats"].to(nodes.dtype), "src_node_feats": t["src_feats"].to(nodes.dtype),
            "ref_nodes": ref_nodes, "src_nodes": src_nodes, "ref_points": ref_points, "src_points": src_points,
            "ref_feats": feats_s1[:nr], "src_feats": feats_s1[nr:],
            "ref_knn": ref_knn, "src_knn": src_knn, "ref_patches": ref_patches, "src_patches": src_patches,
            "ref_node_masks": node_masks[:n], "src_node_masks": node_masks[n:],
            "ref_point_to_node": p2n[:nr], "src_point_to_node": p2n[nr:] - n,
            "mask_logits": t["mask_logits"], "masks": t["masks"], "geodesic": geodesic,
        }
        match = (batch.get("matching") if isinstance(batch, dict) else None) or {}
        if superpoint_matches:
            out["corr_ref"], out["corr_src"], out["corr_scores"] = superpoint_matching(
                out["ref_node_feats"], out["src_node_feats"],
                int(match.get("num_correspondences") or cfg.matching.num_correspondences),
                out["ref_node_masks"], out["src_node_masks"], per_ref=match.get("per_ref"))

        transforms = batch_transforms(batch)
        if transforms is not None:
            transforms = transforms.to(device=nodes.device, dtype=nodes.dtype)
            gt = batch.get("gt") if isinstance(batch, dict) else None
            if gt:  # the collate's superpoint ground truth; the GT masks follow this model's kNN
                targets = L.targets_from_collate(gt[0], ref_knn)
            else:
                targets = L.build_targets(ref_nodes, src_nodes, ref_points, src_points, ref_patches, src_patches,
                                          transforms, ref_knn, cfg.loss)
            # a sample of host-known size, the slots of non-positive correspondences marked invalid: no read-back
            sel, sel_valid = L.sample_gt_correspondence_slots(targets, cfg.loss, generator)
            out["targets"], out["gt_corr_sel"], out["gt_corr_valid"] = targets, sel, sel_valid
            out["candidates"] = None
            if sel.numel():
                anchors = targets.node_corr[sel]
                cand = self.candidate_assignment(out, anchors[:, 0], anchors[:, 1], targets.gt_masks, generator,
                                                 anchor_valid=sel_valid)
                pad = lambda p: torch.cat([p, p.new_zeros(1, 3)])  # noqa: E731
                cand["labels"] = L.point_match_labels(
                    pad(ref_points)[cand["ref_idx"]], pad(src_points)[cand["src_idx"]], cand["ref_masks"],
                    cand["src_masks"], transforms[targets.node_corr_instance[sel]], cfg.loss.point_match_radius)
                out["candidates"] = cand
        return out
