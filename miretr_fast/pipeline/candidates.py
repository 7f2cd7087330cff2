"""Instance candidates at test time (paper section 4.2; released-code-notes section 5), batched.

For every superpoint correspondence (i, j): the scene superpoints of kNN(i) that the predicted instance mask
of i keeps (n of them), the first n model superpoints of kNN(j), and the points of all their 64-point patches,
sampled (at most ``max_candidate_points`` per side, by a seeded generator) or padded with masks. All P
candidates are built at once by :func:`miretr_fast.model.build_candidates` (the same function the model's
training path uses, so the candidates seen in training and at test time are built alike) -- no Python loop.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from miretr_fast.model import build_candidates


@dataclass
class Candidates:
    """P instance candidates; slot indices address stage-1 points, padded with that cloud's point count.

    ``ref_anchor`` / ``src_anchor`` (P,): the superpoint correspondence of each candidate;
    ``ref_idx`` (P, A), ``ref_masks`` (P, A): scene points; ``src_idx`` (P, B), ``src_masks`` (P, B): model points.
    """

    ref_anchor: torch.Tensor
    src_anchor: torch.Tensor
    ref_idx: torch.Tensor
    ref_masks: torch.Tensor
    src_idx: torch.Tensor
    src_masks: torch.Tensor

    def __len__(self) -> int:
        return int(self.ref_anchor.numel())


def predicted_masks(out: dict, threshold: float) -> torch.Tensor:
    """(N, k) bool instance masks of the scene superpoints' kNN from the last masking block:
    ``sigmoid(logit) > threshold``, padding neighbours excluded."""
    logits = out["mask_logits"][-1]
    n = out["ref_knn"].shape[0]
    return (torch.sigmoid(logits.float()) > threshold) & (out["ref_knn"] < n)


def pad_gather(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values[idx]`` where ``idx`` may hold ``len(values)`` as padding (gives zero rows)."""
    pad = values.new_zeros((1,) + tuple(values.shape[1:]))
    return torch.cat([values, pad])[idx]


def instance_candidates(out: dict, ref_anchor: torch.Tensor, src_anchor: torch.Tensor,
                        neighbor_masks: torch.Tensor, max_points: int, seed: int = 0) -> Candidates:
    """Build the candidates of correspondences (ref_anchor, src_anchor) from a model forward's outputs.

    Args:
        out: :meth:`miretr_fast.model.MIRETR.forward` outputs (``ref_knn``, ``src_knn``, ``ref_patches``,
            ``src_patches``, ``ref_points``, ``src_points``).
        ref_anchor, src_anchor (P,) int64: superpoint correspondences.
        neighbor_masks (N, k) bool: instance masks of the scene kNN (:func:`predicted_masks` at test time).
        max_points: points per side of a candidate (256 in the paper).
        seed: the sampling seed; the same seed gives the same candidates.
    """
    if ref_anchor.shape != src_anchor.shape or ref_anchor.dim() != 1:
        raise ValueError(f"ref_anchor and src_anchor must be (P,) of one shape, got {tuple(ref_anchor.shape)} "
                         f"and {tuple(src_anchor.shape)}")
    if neighbor_masks.shape != out["ref_knn"].shape:
        raise ValueError(f"neighbor_masks must have the scene kNN's shape {tuple(out['ref_knn'].shape)}, "
                         f"got {tuple(neighbor_masks.shape)}")
    gen = torch.Generator().manual_seed(int(seed))
    ref_idx, ref_masks, src_idx, src_masks = build_candidates(
        out["ref_knn"], out["src_knn"], neighbor_masks, out["ref_patches"], out["src_patches"], ref_anchor,
        src_anchor, int(max_points), out["ref_points"].shape[0], out["src_points"].shape[0], gen)
    return Candidates(ref_anchor, src_anchor, ref_idx, ref_masks, src_idx, src_masks)
