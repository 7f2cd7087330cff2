"""Evaluation metrics of multi-instance registration, as defined in the paper's appendix (notes section 7).

* A predicted pose *registers* a GT instance when, for a non-symmetric part, RRE <= 15 deg and
  RTE <= ``rte_threshold`` (ROBI: 6 mm, Scan2CAD: 0.1 m; this project's bins: 4 voxels = 8 mm); for a
  symmetric part, ADD-S <= 0.1 * diameter. The authors' evaluator additionally requires, for symmetric parts,
  a 3D IoU > 0.7 between the axis-aligned boxes of the model under both poses; the paper does not mention
  it, so it is off by default and enabled with ``box_iou_threshold=0.7``.
* Per scene (no one-to-one assignment, as in the authors' code): precision = fraction of predictions that
  register some GT instance (0 when there is no prediction), recall = fraction of GT instances registered by
  some prediction. MP / MR are means over scenes and MF = 2 MP MR / (MP + MR) (of the means).
* IR: fraction of correspondences (model point p, scene point q) with ||T_k p - q|| < radius for some GT
  pose T_k, per scene (0 without correspondences), averaged over scenes by the caller or :class:`RegistrationMeter`.
* mIoU of instance masks: the IoU of predicted and GT masks per row (anchor), averaged over rows whose union
  is non-empty.

Inputs may be numpy arrays or torch tensors; everything is computed in float64 numpy. Poses are (4, 4)
model -> scene.
"""
from __future__ import annotations

import numpy as np


def _np(x, dtype=np.float64) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _poses(x, name: str) -> np.ndarray:
    p = _np(x)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (4, 4) or (K, 4, 4), got shape {tuple(p.shape)}")
    return p


def _points(x, name: str) -> np.ndarray:
    p = _np(x)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) array, got shape {tuple(p.shape)}")
    return p


def rre(r_est, r_gt) -> np.ndarray:
    """Relative rotation error in degrees: arccos((trace(R_gt^T R_est) - 1) / 2); (..., 3, 3) -> (...)."""
    r_est, r_gt = _np(r_est), _np(r_gt)
    tr = np.einsum("...ji,...ji->...", r_gt, r_est)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def rte(t_est, t_gt) -> np.ndarray:
    """Relative translation error ||t_est - t_gt|| (same unit as t); (..., 3) -> (...)."""
    return np.linalg.norm(_np(t_est) - _np(t_gt), axis=-1)


def _apply(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ pose[:3, :3].T + pose[:3, 3]


def add(model_points, pose_est, pose_gt) -> float:
    """ADD: mean distance between the model points under the estimated and the GT pose."""
    pts = _points(model_points, "model_points")
    e, g = _poses(pose_est, "pose_est")[0], _poses(pose_gt, "pose_gt")[0]
    return float(np.linalg.norm(_apply(e, pts) - _apply(g, pts), axis=1).mean())


def adds(model_points, pose_est, pose_gt, chunk: int = 2048) -> float:
    """ADD-S: mean over the GT-posed model points of the distance to the nearest estimate-posed point."""
    pts = _points(model_points, "model_points")
    return _adds_posed(_apply(_poses(pose_gt, "pose_gt")[0], pts), _apply(_poses(pose_est, "pose_est")[0], pts),
                       chunk)


def _adds_posed(a: np.ndarray, b: np.ndarray, chunk: int = 2048) -> float:
    """ADD-S of the GT-posed (N, 3) ``a`` against the estimate-posed (N, 3) ``b`` (float64).

    The nearest point comes from squared distances as |a|^2 + |b|^2 - 2 a.b (one matrix product per chunk of
    ``chunk`` GT points, coordinates centred at the GT centroid: the cancellation error is ~1e-17 m^2, so only
    exact near-ties can swap); the distance to it is then computed directly."""
    centre = a.mean(0)
    a, b = a - centre, b - centre
    bb = (b * b).sum(1)
    total = 0.0
    for s in range(0, len(a), chunk):
        ac = a[s:s + chunk]
        d2 = (ac * ac).sum(1)[:, None] + bb[None, :] - 2.0 * (ac @ b.T)
        nearest = d2.argmin(1)
        total += float(np.linalg.norm(ac - b[nearest], axis=1).sum())  # the exact distance to the nearest
    return total / len(a)


def box_iou(model_points, pose_est, pose_gt) -> float:
    """3D IoU of the axis-aligned bounding boxes of the model points under both poses."""
    pts = _points(model_points, "model_points")
    a = _apply(_poses(pose_est, "pose_est")[0], pts)
    b = _apply(_poses(pose_gt, "pose_gt")[0], pts)
    lo, hi = np.maximum(a.min(0), b.min(0)), np.minimum(a.max(0), b.max(0))
    inter = float(np.prod(np.clip(hi - lo, 0, None)))
    va, vb = float(np.prod(a.max(0) - a.min(0))), float(np.prod(b.max(0) - b.min(0)))
    union = va + vb - inter
    return inter / union if union > 0 else 0.0


def registration_matches(est_poses, gt_poses, model_points, symmetric: bool, diameter: float,
                         rte_threshold: float, rre_threshold: float = 15.0, adds_factor: float = 0.1,
                         box_iou_threshold: float | None = None) -> np.ndarray:
    """(P, K) bool: prediction p registers GT instance k (rules in the module docstring)."""
    gt = _poses(gt_poses, "gt_poses")
    est = _np(est_poses)
    est = est.reshape(0, 4, 4) if est.size == 0 else _poses(est, "est_poses")
    if not rte_threshold > 0:
        raise ValueError(f"rte_threshold must be > 0, got {rte_threshold}")
    if not diameter > 0:
        raise ValueError(f"diameter must be > 0, got {diameter}")
    if not symmetric:
        r = rre(est[:, None, :3, :3], gt[None, :, :3, :3])
        t = rte(est[:, None, :3, 3], gt[None, :, :3, 3])
        return (r <= rre_threshold) & (t <= rte_threshold)
    out = np.zeros((len(est), len(gt)), dtype=bool)
    limit = adds_factor * diameter
    pts = _points(model_points, "model_points")
    for i, k in zip(*np.nonzero(adds_may_pass(est, gt, pts, limit))):
        if box_iou_threshold is not None and box_iou(pts, est[i], gt[k]) <= box_iou_threshold:
            continue
        a, b = _apply(gt[k], pts), _apply(est[i], pts)
        # ADD >= ADD-S (the corresponding point is a candidate nearest point): the O(N) ADD decides most pairs
        out[i, k] = np.linalg.norm(a - b, axis=1).mean() <= limit or _adds_posed(a, b) <= limit
    return out


def adds_may_pass(est_poses, gt_poses, model_points, limit: float) -> np.ndarray:
    """(P, K) bool: the pairs whose ADD-S can be <= ``limit``; the others certainly exceed it.

    With c the posed centroids and r the model's largest distance from its centroid, every nearest-point
    distance is at least |a_i - c_est| - r, and by Jensen the mean of |a_i - c_est| is at least |c_gt - c_est|:
    ADD-S >= |c_gt - c_est| - r. This skips the O(N^2) ADD-S of pairs whose instances are far apart (most of
    them in a scene of many instances)."""
    pts = _points(model_points, "model_points")
    centroid = pts.mean(0)
    r = float(np.linalg.norm(pts - centroid, axis=1).max()) if len(pts) else 0.0
    est, gt = _np(est_poses).reshape(-1, 4, 4), _np(gt_poses).reshape(-1, 4, 4)
    ce = est[:, :3, :3] @ centroid + est[:, :3, 3]
    cg = gt[:, :3, :3] @ centroid + gt[:, :3, 3]
    gap = np.linalg.norm(ce[:, None, :] - cg[None, :, :], axis=-1)
    return gap - r <= limit * (1.0 + 1e-9) + 1e-12


def precision_recall(matches) -> tuple[float, float]:
    """Per-scene (precision, recall) from a (P, K) match matrix; precision is 0 with no prediction."""
    m = _np(matches, bool)
    if m.ndim != 2 or m.shape[1] == 0:
        raise ValueError(f"matches must be (P, K) with K >= 1 GT instances, got shape {m.shape}")
    precision = float(m.any(1).mean()) if m.shape[0] else 0.0
    return precision, float(m.any(0).mean())


def f1(mp: float, mr: float) -> float:
    return 0.0 if mp + mr == 0 else 2.0 * mp * mr / (mp + mr)


def inlier_ratio(model_corr, scene_corr, gt_poses, radius: float) -> float:
    """Fraction of correspondences (model_corr[i] -> scene_corr[i], both (C, 3)) within ``radius`` under any
    GT pose; 0.0 for no correspondences."""
    src, ref = _np(model_corr).reshape(-1, 3), _np(scene_corr).reshape(-1, 3)
    if len(src) != len(ref):
        raise ValueError(f"model_corr and scene_corr must have the same length, got {len(src)} and {len(ref)}")
    if len(src) == 0:
        return 0.0
    gt = _poses(gt_poses, "gt_poses")
    moved = np.einsum("kij,cj->kci", gt[:, :3, :3], src) + gt[:, None, :3, 3]
    d = np.linalg.norm(moved - ref[None], axis=-1).min(0)
    return float((d < radius).mean())


def mask_miou(pred, gt, valid=None) -> float:
    """Mean over rows of IoU(pred[i], gt[i]) for (N, K) bool masks (``valid`` (N, K) marks real neighbours);
    rows with an empty union are skipped; 0.0 if every row is."""
    p, g = _np(pred, bool), _np(gt, bool)
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same shape, got {p.shape} and {g.shape}")
    if valid is not None:
        v = _np(valid, bool)
        p, g = p & v, g & v
    inter = (p & g).sum(-1)
    union = (p | g).sum(-1)
    keep = union > 0
    return float((inter[keep] / union[keep]).mean()) if keep.any() else 0.0


class RegistrationMeter:
    """Accumulates per-scene precision, recall and IR; :meth:`summary` gives MP, MR, MF, IR (fractions)."""

    def __init__(self, rte_threshold: float, rre_threshold: float = 15.0, adds_factor: float = 0.1,
                 box_iou_threshold: float | None = None):
        self.kw = dict(rte_threshold=rte_threshold, rre_threshold=rre_threshold, adds_factor=adds_factor,
                       box_iou_threshold=box_iou_threshold)
        self.precision: list[float] = []
        self.recall: list[float] = []
        self.ir: list[float] = []

    def update(self, est_poses, gt_poses, model_points, symmetric: bool, diameter: float,
               inlier_ratio_value: float | None = None) -> tuple[float, float]:
        m = registration_matches(est_poses, gt_poses, model_points, symmetric, diameter, **self.kw)
        p, r = precision_recall(m)
        self.precision.append(p)
        self.recall.append(r)
        if inlier_ratio_value is not None:
            self.ir.append(float(inlier_ratio_value))
        return p, r

    def summary(self) -> dict[str, float]:
        mp = float(np.mean(self.precision)) if self.precision else 0.0
        mr = float(np.mean(self.recall)) if self.recall else 0.0
        out = {"MP": mp, "MR": mr, "MF": f1(mp, mr), "scenes": len(self.precision)}
        if self.ir:
            out["IR"] = float(np.mean(self.ir))
        return out
