"""Ground truth and losses of MIRETR (paper appendix "Loss functions"; released-code-notes section 6).

Total loss ``L = w_c L_circle + w_f L_nll + w_m (L_bce + L_dice)`` with all weights 1.

* :func:`build_targets` derives the superpoint-level ground truth from the GT poses (model -> scene) and the
  node partitions, as the authors do: node-pair overlaps per GT instance, superpoint instance labels and the
  GT instance masks over the scene kNN.
* :func:`circle_loss`: the overlap-aware weighted circle loss on L2-normalised superpoint features, both
  directions averaged (positives: overlap > 0.1, weighted by sqrt(overlap); negatives: overlap = 0).
* :func:`point_match_labels` + :func:`nll_loss`: negative log-likelihood of the optimal-transport assignment at
  the GT point matches of each instance candidate, with dustbin labels for unmatched valid rows and columns.
* :func:`mask_loss`: BCE + Dice (Laplace smoothing +1) on every instance masking block, averaged over blocks,
  on the anchor rows of the sampled GT superpoint correspondences, valid kNN slots only.

Deviations from the authors' code (each deliberate):

1. Mask loss: the authors' masking head already outputs sigmoid probabilities and the loss applies
   ``binary_cross_entropy_with_logits`` and a second sigmoid on them (a double sigmoid). Here the head returns
   logits, the BCE is taken with logits once and the Dice on ``sigmoid(logits)``; padded kNN slots are
   excluded from both.
2. Dice smoothing: ``1 - (2 m.g + 1) / (|m| + |g| + 1)`` (the paper's formula puts the factor 2 on the +1 too,
   which makes a perfect mask score below zero; the authors' code and this one smooth the numerator by +1).
3. GT point matches of a candidate use the pose of the instance its GT superpoint correspondence came from
   (the paper's "transformation with the highest inlier ratio" for that correspondence), instead of the
   authors' "within radius under any instance".
4. Node-pair candidates for the overlap computation: every (scene node, posed model node) pair whose centre
   distance is below the sum of the two patch radii plus the overlap radius, computed exactly (dense over
   nodes, chunked), then overlaps from the patches' points; the authors use the same sphere test.
5. Duplicate (scene node, model node) pairs produced by two instances keep the larger overlap.
6. The feature distances of the circle loss use ``sqrt(2 - 2 f.g)`` of unit features (one matrix product),
   as GeoTransformer does, not an (N, M, C) broadcast.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from miretr_fast.reference.random_keys import uniform_keys

from .config import LossConfig


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., N, 3), (..., M, 3) -> (..., N, M) squared distances from coordinate differences."""
    out = None
    for c in range(3):
        d = a[..., :, None, c] - b[..., None, :, c]
        out = d * d if out is None else out + d * d
    return out


def apply_transform(points: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """(..., N, 3) points, (..., 4, 4) rigid transforms -> R p + t."""
    return points @ transform[..., :3, :3].transpose(-1, -2) + transform[..., None, :3, 3]


@dataclass
class Targets:
    """Superpoint-level ground truth of one scene/model pair.

    node_corr (G, 2) int64 [ref node, src node] with node_corr_overlaps (G,) > min_overlap and
    node_corr_instance (G,) the GT instance index; ref_node_instance (N,) int64 (-1 = background);
    gt_masks (N, k) bool, True where the neighbour has the anchor's instance (valid slots only).
    """

    node_corr: torch.Tensor
    node_corr_overlaps: torch.Tensor
    node_corr_instance: torch.Tensor
    ref_node_instance: torch.Tensor
    gt_masks: torch.Tensor


def _patch_radius(nodes, points, knn_idx, knn_mask):
    pts = torch.cat([points, points.new_zeros(1, 3)], 0)[knn_idx]
    d = ((pts - nodes[:, None, :]) ** 2).sum(-1).sqrt().masked_fill(~knn_mask, 0.0)
    return d.max(dim=1).values


@torch.no_grad()
def build_targets(ref_nodes, src_nodes, ref_points, src_points, ref_patches, src_patches, transforms, ref_knn,
                  cfg: LossConfig, pair_chunk: int = 512) -> Targets:
    """Ground truth from GT poses.

    Args:
        ref_nodes (N, 3), src_nodes (M, 3): superpoints (stage 3) of scene and model.
        ref_points (Nr, 3), src_points (Ns, 3): the stage-1 points the patches index.
        ref_patches, src_patches: ``(knn_indices (N, K), knn_masks (N, K))`` of the point-to-node partition,
            indices padded with Nr / Ns.
        transforms (I, 4, 4): GT poses, model -> scene.
        ref_knn (N, k): the scene superpoint kNN (padded with N).
    """
    device = ref_nodes.device
    n, m, num_inst = ref_nodes.shape[0], src_nodes.shape[0], transforms.shape[0]
    ref_idx, ref_msk = ref_patches
    src_idx, src_msk = src_patches
    r2 = cfg.overlap_radius ** 2
    ref_rad = _patch_radius(ref_nodes, ref_points, ref_idx, ref_msk)
    src_rad = _patch_radius(src_nodes, src_points, src_idx, src_msk)
    posed_nodes = apply_transform(src_nodes[None].expand(num_inst, m, 3), transforms)  # (I, M, 3)

    # superpoint instance labels: the instance of the nearest posed model superpoint, if within the radius
    if num_inst > 0 and m > 0 and n > 0:
        d_all = _sq_dist(ref_nodes, posed_nodes.reshape(-1, 3))  # (N, I*M)
        best, arg = d_all.min(dim=1)
        ref_node_instance = torch.where(best < cfg.instance_radius ** 2, arg // m, torch.full_like(arg, -1))
        # candidate pairs by the sphere test
        d_pair = d_all.view(n, num_inst, m).sqrt()
        ok = d_pair < (ref_rad[:, None, None] + src_rad[None, None, :] + cfg.overlap_radius)
        ok &= ref_msk.any(1)[:, None, None] & src_msk.any(1)[None, None, :]
        cand = ok.nonzero()  # (P, 3): ref node, instance, src node
    else:
        ref_node_instance = torch.full((n,), -1, dtype=torch.long, device=device)
        cand = torch.zeros((0, 3), dtype=torch.long, device=device)

    ref_pad = torch.cat([ref_points, ref_points.new_zeros(1, 3)], 0)
    src_pad = torch.cat([src_points, src_points.new_zeros(1, 3)], 0)
    overlaps = []
    for s in range(0, cand.shape[0], pair_chunk):
        c = cand[s:s + pair_chunk]
        rp = ref_pad[ref_idx[c[:, 0]]]  # (P, K, 3)
        sp = apply_transform(src_pad[src_idx[c[:, 2]]], transforms[c[:, 1]])
        rm, sm = ref_msk[c[:, 0]], src_msk[c[:, 2]]
        close = (_sq_dist(rp, sp) < r2) & rm[:, :, None] & sm[:, None, :]
        dt = ref_nodes.dtype  # integer / integer would give the default dtype (float32)
        ref_ratio = close.any(2).sum(1).to(dt) / rm.sum(1).clamp_min(1).to(dt)
        src_ratio = close.any(1).sum(1).to(dt) / sm.sum(1).clamp_min(1).to(dt)
        overlaps.append((ref_ratio + src_ratio) / 2)
    overlaps = torch.cat(overlaps) if overlaps else ref_nodes.new_zeros(0)
    keep = overlaps > cfg.min_overlap
    kept = keep.nonzero().squeeze(1)  # one host read for both tensors
    cand, overlaps = cand[kept], overlaps[kept]
    # duplicate (ref, src) pairs from different instances: keep the larger overlap
    if cand.shape[0]:
        key = cand[:, 0] * m + cand[:, 2]
        order = torch.argsort(overlaps, descending=True, stable=True)
        key_sorted = key[order]
        uniq, inverse = torch.unique(key_sorted, return_inverse=True)
        first = torch.full((uniq.shape[0],), key.shape[0], dtype=torch.long, device=device)
        first = first.scatter_reduce(0, inverse, torch.arange(key.shape[0], device=device), reduce="amin")
        sel = order[first]
        sel = sel.sort().values
        cand, overlaps = cand[sel], overlaps[sel]

    valid = ref_knn < n
    lab = torch.cat([ref_node_instance, ref_node_instance.new_full((1,), -2)])
    gt_masks = (lab[ref_knn] == ref_node_instance[:, None]) & valid
    return Targets(node_corr=cand[:, [0, 2]], node_corr_overlaps=overlaps, node_corr_instance=cand[:, 1],
                   ref_node_instance=ref_node_instance, gt_masks=gt_masks)


def targets_from_collate(gt: dict, ref_knn: torch.Tensor) -> Targets:
    """:class:`Targets` from one pair's ground truth of :func:`miretr_fast.data.collate.collate` (keys
    ``node_corr``, ``node_corr_overlap``, ``node_corr_instance``, ``node_labels``); the GT instance masks
    are recomputed over ``ref_knn`` (the model's own kNN, whose k may differ from the collate's)."""
    labels = gt["node_labels"].to(ref_knn.device)
    n = labels.shape[0]
    lab = torch.cat([labels, labels.new_full((1,), -2)])
    gt_masks = (lab[ref_knn] == labels[:, None]) & (ref_knn < n)
    return Targets(node_corr=gt["node_corr"].to(ref_knn.device), node_corr_overlaps=gt["node_corr_overlap"],
                   node_corr_instance=gt["node_corr_instance"].to(ref_knn.device), ref_node_instance=labels,
                   gt_masks=gt_masks)


def sample_gt_correspondence_slots(targets: Targets, cfg: LossConfig, generator: torch.Generator | None = None):
    """At most ``num_gt_correspondences`` GT correspondences with overlap > ``positive_overlap``, drawn uniformly
    without replacement (the authors' ``CoarseTargetGenerator``), in slots of a size known on the host, so that
    no device data is read back: ``(sel (P,) int64, valid (P,) bool)`` indices into ``targets.node_corr``, P =
    min(``num_gt_correspondences``, number of GT correspondences). The sampled positives (the P largest of
    i.i.d. uniform keys) come first, marked ``valid``; the remaining slots hold other correspondences, marked
    invalid, which the losses leave out."""
    overlaps = targets.node_corr_overlaps
    count = min(int(cfg.num_gt_correspondences), overlaps.shape[0])
    keys = uniform_keys(tuple(overlaps.shape), generator, overlaps.device)
    positive = overlaps > cfg.positive_overlap
    keys = torch.where(positive, keys, torch.full_like(keys, -1.0))
    top, sel = keys.topk(count)
    return sel, top >= 0


def circle_loss(ref_feats, src_feats, targets: Targets, cfg: LossConfig) -> torch.Tensor:
    """Overlap-aware weighted circle loss on superpoint features (both directions averaged).

    A zero (with a gradient path) when there is no anchor with both a positive and a negative."""
    ref = F.normalize(ref_feats, dim=1)
    src = F.normalize(src_feats, dim=1)
    dists = (2.0 - 2.0 * ref @ src.t()).clamp_min(0.0).add(1e-12).sqrt()  # (N, M)
    overlaps = dists.new_zeros(dists.shape)
    if targets.node_corr.shape[0]:
        overlaps[targets.node_corr[:, 0], targets.node_corr[:, 1]] = targets.node_corr_overlaps.to(dists.dtype)
    pos = overlaps > cfg.positive_overlap
    neg = overlaps == 0
    pos_scales = torch.sqrt(overlaps * pos)
    big = 1e5
    pos_w = ((dists - big * (~pos)) - cfg.positive_optimal).clamp_min(0.0).detach() * pos_scales
    neg_w = (cfg.negative_optimal - (dists + big * (~neg))).clamp_min(0.0).detach()
    s = cfg.log_scale
    lp = s * (dists - cfg.positive_margin) * pos_w
    ln = s * (cfg.negative_margin - dists) * neg_w
    row = F.softplus(torch.logsumexp(lp, 1) + torch.logsumexp(ln, 1)) / s
    col = F.softplus(torch.logsumexp(lp, 0) + torch.logsumexp(ln, 0)) / s
    # masked means without a host read: a direction counts when it has an anchor with a positive and a negative
    row_ok = (pos.any(1) & neg.any(1)).to(dists.dtype)
    col_ok = (pos.any(0) & neg.any(0)).to(dists.dtype)
    n_row, n_col = row_ok.sum(), col_ok.sum()
    row_mean = (row * row_ok).sum() / n_row.clamp_min(1.0)
    col_mean = (col * col_ok).sum() / n_col.clamp_min(1.0)
    has_row, has_col = (n_row > 0).to(dists.dtype), (n_col > 0).to(dists.dtype)
    return (row_mean * has_row + col_mean * has_col) / (has_row + has_col).clamp_min(1.0)


@torch.no_grad()
def point_match_labels(ref_points, src_points, ref_masks, src_masks, transforms, radius: float) -> torch.Tensor:
    """(P, Mr, 3) scene points, (P, Ns, 3) model points (model frame), their (P, Mr) / (P, Ns) validity and
    (P, 4, 4) GT poses -> (P, Mr+1, Ns+1) bool labels: matches within ``radius``, dustbin column for valid
    rows without a match, dustbin row for valid columns without a match."""
    posed = apply_transform(src_points, transforms)
    match = (_sq_dist(ref_points, posed) < radius * radius) & ref_masks[:, :, None] & src_masks[:, None, :]
    p, mr, ns = match.shape
    labels = torch.zeros((p, mr + 1, ns + 1), dtype=torch.bool, device=match.device)
    labels[:, :mr, :ns] = match
    labels[:, :mr, ns] = ref_masks & ~match.any(2)
    labels[:, mr, :ns] = src_masks & ~match.any(1)
    return labels


def nll_loss(log_assignment: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Negative mean log-assignment at the labels (the authors' fine loss); zero if there is no label."""
    picked = torch.where(labels, log_assignment, torch.zeros_like(log_assignment))  # no host read
    return -picked.sum() / labels.sum().clamp_min(1).to(log_assignment.dtype)


def mask_loss(mask_logits: list[torch.Tensor], gt_masks: torch.Tensor, valid: torch.Tensor,
              rows: torch.Tensor, row_valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(BCE, Dice) averaged over the masking blocks, on ``rows`` (anchor superpoints), valid slots only;
    ``row_valid`` (rows,) bool leaves rows out (as if not in ``rows``) without a host read."""
    if rows.numel() == 0:
        zero = sum(l.sum() for l in mask_logits) * 0.0
        return zero, zero
    g = gt_masks[rows].to(mask_logits[0].dtype)
    v = valid[rows]
    if row_valid is not None:
        v = v & row_valid[:, None]
    vf = v.to(g.dtype)
    rw = row_valid.to(g.dtype) if row_valid is not None else None
    bces, dices = [], []
    for logits in mask_logits:
        x = logits[rows]
        bce = F.binary_cross_entropy_with_logits(x, g, reduction="none")
        bces.append((bce * vf).sum() / vf.sum().clamp_min(1.0))
        p = torch.sigmoid(x) * vf
        dice = 1.0 - (2.0 * (p * g).sum(1) + 1.0) / (p.sum(1) + (g * vf).sum(1) + 1.0)
        dices.append(dice.mean() if rw is None else (dice * rw).sum() / rw.sum().clamp_min(1.0))
    return sum(bces) / len(bces), sum(dices) / len(dices)


def total_loss(terms: dict, cfg: LossConfig) -> torch.Tensor:
    return (cfg.weight_circle * terms["circle"] + cfg.weight_nll * terms["nll"]
            + cfg.weight_mask * (terms["mask_bce"] + terms["mask_dice"]))


class MIRETRLoss(torch.nn.Module):
    """Computes every loss term from the model's output dict (see :class:`miretr_fast.model.MIRETR`).

    Returns a dict ``loss`` (total), ``circle``, ``nll``, ``mask_bce``, ``mask_dice`` (0-d tensors)."""

    def __init__(self, cfg: LossConfig):
        super().__init__()
        self.cfg = cfg

    def forward(self, out: dict) -> dict:
        t: Targets = out["targets"]
        terms = {"circle": circle_loss(out["ref_node_feats"], out["src_node_feats"], t, self.cfg)}
        if out.get("candidates") is not None:
            c = out["candidates"]
            terms["nll"] = nll_loss(c["log_assignment"], c["labels"])
        else:
            terms["nll"] = out["ref_node_feats"].sum() * 0.0
        rows = t.node_corr[out["gt_corr_sel"], 0]
        terms["mask_bce"], terms["mask_dice"] = mask_loss(out["mask_logits"], t.gt_masks, out["ref_knn"] < out[
            "ref_node_feats"].shape[0], rows, out.get("gt_corr_valid"))
        terms["loss"] = total_loss(terms, self.cfg)
        return terms
