"""``topk``: torch.topk's largest-first values and indices, through a stable sort on CUDA.

At MIRETR's shapes torch.topk's radix selection is slow on CUDA when k is large: the global top-256 of the
N x M superpoint scores (one slice of ~10^5 elements) ran 1.15 ms on an H200, a single block for the whole
slice; per-row top-128 of 2,048 candidate keys ~0.3 ms. A sort (CUB radix sort, or a shared-memory sort for
rows of <= 4,096) returns the same values; among equal values the lower index comes first (torch.topk leaves
their order unspecified). CPU tensors keep torch.topk (a partial sort there).
"""
from __future__ import annotations

import torch

#: Sort-based selection on CUDA (False: torch.topk everywhere; the bench label ``-topk``).
SORTED = True


def topk(x: torch.Tensor, k: int, dim: int = -1) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` largest entries of ``x`` along ``dim``, largest first: ``(values, indices (int64))``, shaped
    like ``x`` with ``k`` along ``dim`` (``0 <= k <= x.shape[dim]``)."""
    if not (SORTED and x.is_cuda):
        return torch.topk(x, k, dim=dim)
    return sorted_topk(x, k, dim)


def sorted_topk(x: torch.Tensor, k: int, dim: int = -1) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`topk` by a stable descending sort on any device (equal values: the lower index first)."""
    values, indices = torch.sort(x, dim=dim, descending=True, stable=True)
    return values.narrow(dim, 0, k), indices.narrow(dim, 0, k)
