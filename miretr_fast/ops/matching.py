"""Public ``mutual_topk``: validation and backend dispatch."""
from __future__ import annotations

import math
from numbers import Real

import torch

from . import _validate as check
from ._dispatch import dispatch


def mutual_topk(
    log_assignment: torch.Tensor,
    ref_masks: torch.Tensor,
    src_masks: torch.Tensor,
    k: int = 3,
    threshold: float = 0.05,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """Mutual top-k point matches of a batch of optimal-transport log assignments.

    Entry (p, a, b) is selected when slots a and b of candidate p are valid, ``b`` is among the k valid columns
    of row a with the largest ``log_assignment[p, a, b]``, ``a`` is among the k valid rows of column b with the
    largest, and the match probability ``exp(log_assignment[p, a, b])`` exceeds ``threshold``. Equal values:
    the Warp kernels rank by the log assignment, the lower index first; the torch reference ranks the
    probabilities with ``torch.topk``, which may take either (and entries whose probabilities round to the
    same float tie there).

    Args:
        log_assignment: (P, A+1, B+1) float32/float64 (the last row and column, the dustbins, are not read);
            ``-inf`` allowed, NaN not.
        ref_masks: (P, A) bool valid rows; src_masks: (P, B) bool valid columns.
        k: integer >= 1 (values above A or B act as A or B).
        threshold: finite real; <= 0 keeps every mutual top-k entry.
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        (P, A, B) bool on the input's device. Not differentiable.
    """
    la = check.float_tensor(log_assignment, "log_assignment", (None, None, None), finite=False)
    p, a1, b1 = la.shape
    if a1 < 1 or b1 < 1:
        raise ValueError(f"log_assignment must have shape (P, A+1, B+1) with its dustbin row and column, "
                         f"got {tuple(la.shape)}")
    ref_masks = check.bool_tensor(ref_masks, "ref_masks", (p, a1 - 1))
    src_masks = check.bool_tensor(src_masks, "src_masks", (p, b1 - 1))
    check.same_device(la.device, ref_masks=ref_masks, src_masks=src_masks)
    k = check.positive_int(k, "k")
    if isinstance(threshold, bool) or not isinstance(threshold, Real):
        raise TypeError(f"threshold must be a real number, got {type(threshold).__name__}")
    if not math.isfinite(float(threshold)):
        raise ValueError(f"threshold must be finite, got {threshold}")
    if la.numel() and check.values_checked() and bool(torch.isnan(la.detach()).any()):
        raise ValueError("log_assignment contains NaN")
    impl = dispatch(backend, la.device, "matching", "mutual_topk")
    return impl(la.detach(), ref_masks, src_masks, k, float(threshold))
