"""Point matching inside the instance candidates (paper section 4.2; released-code-notes section 5).

Scores ``<f_ref, f_src> / sqrt(C)`` of the candidates' fine features, the optimal-transport layer of the model
(:func:`miretr_fast.ops.log_sinkhorn`, learnable dustbin), then mutual top-k on the log assignment with a
confidence threshold (:func:`miretr_fast.ops.mutual_topk`) -- all candidates in one batch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from miretr_fast.ops import mutual_topk  # noqa: F401  (re-exported: the pipeline's point matching)

from .candidates import Candidates, pad_gather


def candidate_scores(ref_feats: torch.Tensor, src_feats: torch.Tensor, cand: Candidates) -> torch.Tensor:
    """(P, A, B) ``<f_ref, f_src> / sqrt(C)`` of the candidates' points (padding slots give 0)."""
    rf = pad_gather(ref_feats, cand.ref_idx)
    sf = pad_gather(src_feats, cand.src_idx)
    return torch.einsum("pac,pbc->pab", rf, sf).float() / math.sqrt(rf.shape[-1])


def optimal_transport(ot_layer, scores: torch.Tensor, cand: Candidates) -> torch.Tensor:
    """(P, A+1, B+1) log assignment of the model's OT layer (``MIRETR.optimal_transport``) with the masks."""
    return ot_layer(scores, cand.ref_masks, cand.src_masks)


@dataclass
class PointCorrespondences:
    """Q point correspondences, stacked candidate by candidate (``lengths`` (P,) per candidate).

    ``candidate`` (Q,), ``ref_index`` (Q,) / ``src_index`` (Q,) stage-1 point indices, ``ref`` (Q, 3) scene
    points, ``src`` (Q, 3) model points, ``scores`` (Q,) matching confidences."""

    candidate: torch.Tensor
    ref_index: torch.Tensor
    src_index: torch.Tensor
    ref: torch.Tensor
    src: torch.Tensor
    scores: torch.Tensor
    lengths: torch.Tensor

    @property
    def keys(self) -> torch.Tensor:
        """(Q,) int64 id of each (scene point, model point) pair, for de-duplication when merging."""
        return self.ref_index * (int(self.src_index.max()) + 1 if self.src_index.numel() else 1) + self.src_index


def point_correspondences(log_assignment: torch.Tensor, cand: Candidates, ref_points: torch.Tensor,
                          src_points: torch.Tensor, k: int = 3, threshold: float = 0.05) -> PointCorrespondences:
    """The mutual top-k correspondences of every candidate, in candidate order."""
    sel = mutual_topk(log_assignment, cand.ref_masks, cand.src_masks, k, threshold)
    c, a, b = sel.nonzero(as_tuple=True)  # row-major: sorted by candidate
    ri, si = cand.ref_idx[c, a], cand.src_idx[c, b]
    scores = log_assignment[c, a, b].exp()
    # a scatter, not bincount: on CUDA bincount reads the maximum back to the host
    lengths = torch.zeros(len(cand), dtype=torch.int64, device=c.device).scatter_add_(0, c, torch.ones_like(c))
    return PointCorrespondences(c, ri, si, ref_points[ri], src_points[si], scores, lengths)
