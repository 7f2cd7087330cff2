"""Pure-torch batched weighted Procrustes (Kabsch with weights): the oracle and the speed baseline.

Segment sums with ``index_add``, one batched ``torch.linalg.svd`` over all candidates (no Python loop),
reflection fix ``R = U diag(1, 1, sign det(U V^T)) V^T``. Autograd gives the gradients (those of
``torch.linalg.svd``, which are not finite when singular values coincide).
"""
from __future__ import annotations

import torch

from .batching import cloud_ids


def segment_moments(src: torch.Tensor, ref: torch.Tensor, weights: torch.Tensor, lengths: torch.Tensor):
    """Per-segment total weight W (C,), centroids x_bar, y_bar (C, 3) (zero where W = 0) and the centred
    cross-covariance ``M = sum w (y - y_bar)(x - x_bar)^T`` (C, 3, 3)."""
    c = lengths.numel()
    cid = cloud_ids(lengths)
    wsum = weights.new_zeros(c).index_add(0, cid, weights)
    safe = torch.where(wsum > 0, wsum, torch.ones_like(wsum))
    xm = src.new_zeros((c, 3)).index_add(0, cid, weights[:, None] * src) / safe[:, None]
    ym = ref.new_zeros((c, 3)).index_add(0, cid, weights[:, None] * ref) / safe[:, None]
    xc = src - xm[cid]
    yc = ref - ym[cid]
    m = src.new_zeros((c, 3, 3)).index_add(0, cid, weights[:, None, None] * yc[:, :, None] * xc[:, None, :])
    return wsum, xm, ym, m


def rotation_from_covariance(m: torch.Tensor) -> torch.Tensor:
    """(C, 3, 3) proper rotations maximising tr(R^T M) for each (3, 3) M."""
    u, _, vh = torch.linalg.svd(m)
    d = torch.sign(torch.det(u) * torch.det(vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.ones_like(m[..., 0])
    diag = torch.cat([diag[:, :2], d[:, None]], dim=1)
    return u @ (diag[:, :, None] * vh)


def weighted_procrustes(src: torch.Tensor, ref: torch.Tensor, weights: torch.Tensor, lengths: torch.Tensor):
    """Reference for :func:`miretr_fast.ops.weighted_procrustes` on segments (validated inputs).

    src, ref: (P, 3); weights: (P,) >= 0; lengths: (C,) int64 summing to P.
    Returns R (C, 3, 3), t (C, 3) with ref ~ R src + t, and valid (C,) bool = (sum of weights > 0);
    invalid candidates get R = I, t = 0.
    """
    c = lengths.numel()
    if c == 0:
        return src.new_zeros((0, 3, 3)), src.new_zeros((0, 3)), torch.zeros(0, dtype=torch.bool, device=src.device)
    wsum, xm, ym, m = segment_moments(src, ref, weights, lengths)
    valid = wsum > 0
    eye = torch.eye(3, dtype=src.dtype, device=src.device).expand(c, 3, 3)
    # invalid candidates get a harmless matrix so svd's backward stays finite there
    r = rotation_from_covariance(torch.where(valid[:, None, None], m, eye))
    r = torch.where(valid[:, None, None], r, eye)
    t = ym - (r @ xm[:, :, None])[:, :, 0]
    t = torch.where(valid[:, None], t, torch.zeros_like(t))
    return r, t, valid
