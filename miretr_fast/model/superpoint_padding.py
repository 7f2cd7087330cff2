"""Bucketed padding of the transformer's stacked superpoints, so that compiled code sees a few shapes only.

A CUDA graph replays fixed shapes. Every scene has its own superpoint counts (N scene, M model), so graph replay
(``torch.compile(mode="reduce-overhead")``, whose CUDA graph trees record one graph per input shape) would
record a new graph every step. Rounding N and M up to multiples of ``multiple`` leaves a handful of shapes.

The padding is exact for the real rows: a padded row has only padding neighbours (so the local attention gives
it zeros and it is nobody's neighbour), and in the dense cross-attention the padded rows are masked out as keys
(``key_mask``); they are computed as queries and dropped at the end. Their mask logits are 0 and their
attend-masks empty, like any row without a valid neighbour.
"""
from __future__ import annotations

import torch


def padded_size(count: int, multiple: int) -> int:
    """``count`` rounded up to a multiple of ``multiple`` (>= 1)."""
    return -(-count // multiple) * multiple


def _pad_blocks(x: torch.Tensor, n: int, pad_n: int, pad_m: int, value=0) -> torch.Tensor:
    """``x`` with ``pad_n`` rows of ``value`` after its first ``n`` rows and ``pad_m`` at its end (one copy)."""
    fill = lambda rows: x.new_full((rows,) + tuple(x.shape[1:]), value)  # noqa: E731
    return torch.cat([x[:n], fill(pad_n), x[n:], fill(pad_m)])


def pad_superpoints(feats, n: int, knn, embedding, mask_embedding, geo_embedding, multiple: int):
    """The transformer's inputs (see :class:`~miretr_fast.model.transformer.InstanceAwareGeometricTransformer`)
    with the scene block padded from N to Np and the model block from M to Mp rows (multiples of ``multiple``).

    Args:
        feats (N + M, C), knn (N + M, k) int64 stacked indices padded with N + M, embedding (N + M, k, d),
        mask_embedding and geo_embedding (N, k, d); n = N; multiple >= 1.
    Returns:
        ``(feats (Np + Mp, C), Np, knn (Np + Mp, k) padded with Np + Mp, embedding (Np + Mp, k, d),
        mask_embedding (Np, k, d), geo_embedding (Np, k, d), ref_keys (Np,) bool, src_keys (Mp,) bool)``;
        the last two are True on the real rows (the cross-attention key masks).
    """
    total = feats.shape[0]
    m = total - n
    np_, mp_ = padded_size(n, multiple), padded_size(m, multiple)
    pad_index = np_ + mp_
    # real indices keep their cloud's offset (scene 0.., model Np..); the padding index becomes Np + Mp
    pad_n, pad_m = np_ - n, mp_ - m
    knn = torch.where(knn < n, knn, torch.where(knn < total, knn + pad_n, pad_index))
    knn = _pad_blocks(knn, n, pad_n, pad_m, pad_index)
    feats = _pad_blocks(feats, n, pad_n, pad_m)
    embedding = _pad_blocks(embedding, n, pad_n, pad_m)
    mask_embedding = _pad_blocks(mask_embedding, n, pad_n, 0)
    geo_embedding = _pad_blocks(geo_embedding, n, pad_n, 0)
    ref_keys = torch.arange(np_, device=feats.device) < n
    src_keys = torch.arange(mp_, device=feats.device) < m
    return feats, np_, knn, embedding, mask_embedding, geo_embedding, ref_keys, src_keys


def unpad_outputs(out: dict, n: int, m: int) -> dict:
    """The transformer's outputs on padded rows cut back to the N scene and M model superpoints."""
    return {"ref_feats": out["ref_feats"][:n], "src_feats": out["src_feats"][:m],
            "mask_logits": [x[:n] for x in out["mask_logits"]], "masks": [x[:n] for x in out["masks"]]}
