"""``mutual_topk`` on Warp: per-row and per-column top-k by insertion, then the mutual test
(:mod:`miretr_fast.kernels.mutual_topk`); three launches, no host synchronisation.

Inputs are validated by :func:`miretr_fast.ops.mutual_topk`. Scratch: the (P, A, k) and (P, B, k) top-k
values and indices (k <= min(A, B) after clamping).
"""
from __future__ import annotations

import torch
import warp as wp

from miretr_fast.kernels import mutual_topk as kern
from miretr_fast.reference import matching as reference
from . import runtime

#: Device types whose tensors run the kernels; the others take the reference's two torch.topk. CUDA since run
#: 23 (H200; CUDA parity passed): 0.404 ms of GPU time against 1.84 for the two torch.topk at the pipeline's
#: shape (256 x 257 x 257, k = 3), 0.142 against 0.146 at 64 x 129 x 129. Not the CPU: on the 2-core VM the
#: one-thread kernels lose to torch (217 vs 143 ms at 256 x 257 x 257; 17 vs 20 ms at 64 x 129 x 129;
#: bench/results/cpu-epyc-2core-s17).
KERNEL_DEVICES: set[str] = {"cuda"}


def mutual_topk(log_assignment, ref_masks, src_masks, k, threshold):
    """Warp implementation of :func:`miretr_fast.ops.mutual_topk` (validated inputs)."""
    if log_assignment.device.type not in KERNEL_DEVICES:
        return reference.mutual_topk(log_assignment, ref_masks, src_masks, k, threshold)
    la = log_assignment.contiguous()
    p, a1, b1 = la.shape
    a, b = a1 - 1, b1 - 1
    device, dtype = la.device, la.dtype
    out = torch.zeros((p, a, b), dtype=torch.bool, device=device)
    if out.numel() == 0:
        return out
    rm, sm = ref_masks.contiguous(), src_masks.contiguous()
    kr, kc = min(k, b), min(k, a)
    row_val = torch.empty((p, a, kr), dtype=dtype, device=device)
    row_idx = torch.empty((p, a, kr), dtype=torch.int32, device=device)
    col_val = torch.empty((p, b, kc), dtype=dtype, device=device)
    col_idx = torch.empty((p, b, kc), dtype=torch.int32, device=device)
    runtime.launch(kern.line_topk, (p, a), [la, rm, sm, 1, kr, row_val, row_idx], device)
    runtime.launch(kern.line_topk, (p, b), [la, sm, rm, 0, kc, col_val, col_idx], device)
    thr = wp.float64(threshold) if dtype == torch.float64 else wp.float32(threshold)
    runtime.launch(kern.mutual_select, (p, a), [la, row_idx, col_idx, kr, kc, thr, out], device)
    return out
