"""``weighted_procrustes`` on Warp: one block per candidate, ``wp.svd3``, an analytic polar-factor backward.

Inputs are validated (and the padded form flattened to segments) by :func:`miretr_fast.ops.weighted_procrustes`.
The default path (:func:`weighted_procrustes_unchecked`) fuses the data validation into the kernel and reads
its flags back once (the only host synchronisation); segment bounds come from one torch cumsum (or a stride for
the padded form). ``LEGACY = True`` selects the previous kernels.
"""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable
import warp as wp

from miretr_fast.kernels import procrustes as k
from . import runtime
from .batching import offsets as segment_offsets

# Lanes per candidate on CUDA (one warp: segments are 30-256 correspondences); CPU blocks are 1 wide.
CUDA_LANES = 32
# Relative singular-value floor of the backward: skew components with s_i + s_j <= EPS * s_0 are dropped.
BACKWARD_EPS = {torch.float32: 1e-6, torch.float64: 1e-12}


def lanes_for(device: torch.device, cuda_lanes: int = CUDA_LANES) -> int:
    """Threads per candidate block: ``cuda_lanes`` on CUDA, 1 on CPU (Warp CPU tiles are one thread wide)."""
    return cuda_lanes if device.type == "cuda" else 1


def mat33_array(t: torch.Tensor):
    """Kernel argument: an (N, 3, 3) float32/float64 tensor viewed as Warp mat33 (zero copy, via runtime.launch)."""
    return runtime.typed(t, wp.mat33d if t.dtype == torch.float64 else wp.mat33f)


def vec3_array(t: torch.Tensor):
    """Kernel argument: an (N, 3) float32/float64 tensor viewed as Warp vec3 (zero copy, via runtime.launch)."""
    return runtime.typed(t, runtime.vec3_dtype(t.dtype))


def scalar_array(t: torch.Tensor) -> torch.Tensor:
    """Kernel argument: a tensor with its own scalar dtype (runtime.launch views it without copying)."""
    return t


m3, v3, a = mat33_array, vec3_array, scalar_array


# Module switch: True runs the previous kernels (one 32-lane block per candidate, two passes, four block
# reductions, a redundant per-lane SVD; separate validation in ops). The bench shows both as "warp" and
# "warp-legacy".
LEGACY = False
# Candidates per 32-lane block of the grouped kernel on CUDA (<= lanes; every lane k < GROUP runs candidate
# k's SVD, so 32 makes the SVDs fully parallel).
CUDA_GROUP = 32

_FLAG_MESSAGES = (
    (k.FLAG_SRC, "src contains NaN or inf"),
    (k.FLAG_REF, "ref contains NaN or inf"),
    (k.FLAG_W_FINITE, "weights contains NaN or inf"),
    (k.FLAG_W_NEG, "weights must be non-negative"),
    (k.FLAG_LEN_NEG, "lengths must be non-negative"),
)


def group_for(device: torch.device) -> int:
    return CUDA_GROUP if device.type == "cuda" else 1


def segments(lengths: torch.Tensor | None, stride: int, device: torch.device):
    """Kernel segment description: (inclusive prefix sum of ``lengths`` (C,) int64, 0) for the stacked form, or
    (a 1-element dummy, stride) for the padded form: one cumsum launch at most, no host sync."""
    if lengths is None:
        return runtime.placeholder(device, torch.int64), stride
    return torch.cumsum(lengths, 0), 0


def new_flags(device: torch.device) -> torch.Tensor:
    return torch.zeros(k.NUM_FLAGS, dtype=torch.int32, device=device)


def raise_flags(flags: torch.Tensor, n: int, lengths: torch.Tensor | None) -> None:
    """One device-to-host read of the validation flags; raises the ValueError the first set flag names."""
    values = flags.tolist()
    if not any(values):
        return
    for slot, message in _FLAG_MESSAGES:
        if values[slot]:
            raise ValueError(message)
    if values[k.FLAG_LEN_SUM]:
        total = int(lengths.sum()) if lengths is not None else -1
        raise ValueError(f"lengths must sum to {n} (the number of stacked points), got {total}")
    raise ValueError("invalid correspondences")  # pragma: no cover


def check_correspondences(src, ref, weights, lengths, stride: int) -> None:
    """Validate data on the device in one pass (finite src/ref/weights, weights >= 0, lengths >= 0 summing to P)
    with a single device-to-host read; used by ops that do not fuse the checks into their own kernel."""
    device = src.device
    flags = new_flags(device)
    cum, stride = segments(lengths, stride, device)
    c = lengths.numel() if lengths is not None else (src.shape[0] // stride if stride > 0 else 0)
    n = max(src.shape[0], c)
    if n > 0:
        runtime.launch(k.check_correspondences, n, [v3(src), v3(ref), a(weights), cum, stride, c, flags], device)
    raise_flags(flags, src.shape[0], lengths)


class WeightedProcrustesFunction(torch.autograd.Function):
    """Grouped forward (fused validation) and backward on Warp; saves the SVD factors and centroids."""

    @staticmethod
    def forward(ctx, src, ref, weights, lengths, stride, c, check):
        device, dtype = src.device, src.dtype
        cum, stride = segments(lengths, stride, device)
        rot = torch.empty((c, 3, 3), dtype=dtype, device=device)
        trans = torch.empty((c, 3), dtype=dtype, device=device)
        valid = torch.empty(c, dtype=torch.bool, device=device)
        # one allocation for everything the backward needs: U, V (9 each), s, x_bar, y_bar (3 each), W
        aux = torch.empty(c * 28, dtype=dtype, device=device)
        u = aux[: 9 * c].view(c, 3, 3)
        v = aux[9 * c: 18 * c].view(c, 3, 3)
        s = aux[18 * c: 21 * c].view(c, 3)
        xm = aux[21 * c: 24 * c].view(c, 3)
        ym = aux[24 * c: 27 * c].view(c, 3)
        wsum = aux[27 * c:]
        flags = new_flags(device) if check else _flags_unused(device)
        lanes = lanes_for(device)
        group = min(group_for(device), lanes)
        runtime.launch(
            k.procrustes_forward_grouped, (-(-c // group), lanes),
            [v3(src), v3(ref), a(weights), cum, stride, c, group, int(check), m3(rot), v3(trans), a(valid), m3(u),
             v3(s), m3(v), v3(xm), v3(ym), a(wsum), flags],
            device, block_dim=lanes,
        )
        if check:
            raise_flags(flags, src.shape[0], lengths)
        ctx.stride = stride
        ctx.save_for_backward(src, ref, weights, cum, rot, u, s, v, xm, ym, wsum)
        ctx.mark_non_differentiable(valid)
        return rot, trans, valid

    @staticmethod
    @once_differentiable  # the backward launches Warp kernels: no graph for a second derivative
    def backward(ctx, grad_rot, grad_trans, _grad_valid):
        src, ref, weights, cum, rot, u, s, v, xm, ym, wsum = ctx.saved_tensors
        c = rot.shape[0]
        grad_rot = torch.zeros_like(rot) if grad_rot is None else grad_rot.contiguous()
        grad_trans = torch.zeros_like(xm) if grad_trans is None else grad_trans.contiguous()
        g_src = torch.empty_like(src)
        g_ref = torch.empty_like(ref)
        g_w = torch.empty_like(weights)
        eps = (wp.float64 if src.dtype == torch.float64 else wp.float32)(BACKWARD_EPS[src.dtype])
        lanes = lanes_for(src.device)
        runtime.launch(
            k.procrustes_backward_segments, (c, lanes),
            [v3(src), v3(ref), a(weights), cum, ctx.stride, m3(rot), m3(u), v3(s), m3(v), v3(xm), v3(ym), a(wsum),
             m3(grad_rot), v3(grad_trans), eps, v3(g_src), v3(g_ref), a(g_w)],
            src.device, block_dim=lanes,
        )
        return g_src, g_ref, g_w, None, None, None, None


_unused: dict = {}


def _flags_unused(device: torch.device) -> torch.Tensor:
    t = _unused.get(device)
    if t is None:
        t = _unused[device] = torch.zeros(k.NUM_FLAGS, dtype=torch.int32, device=device)
    return t


class LegacyWeightedProcrustesFunction(torch.autograd.Function):
    """The previous kernels: one block per candidate, two passes; inputs fully validated by ops beforehand."""

    @staticmethod
    def forward(ctx, src, ref, weights, lengths):
        device, dtype, c = src.device, src.dtype, lengths.numel()
        offsets = segment_offsets(lengths)
        rot = torch.empty((c, 3, 3), dtype=dtype, device=device)
        trans = torch.empty((c, 3), dtype=dtype, device=device)
        valid = torch.empty(c, dtype=torch.bool, device=device)
        u = torch.empty_like(rot)
        v = torch.empty_like(rot)
        s = torch.empty_like(trans)
        xm = torch.empty_like(trans)
        ym = torch.empty_like(trans)
        wsum = torch.empty(c, dtype=dtype, device=device)
        lanes = lanes_for(device)
        runtime.launch(
            k.procrustes_forward, (c, lanes),
            [v3(src), v3(ref), a(weights), a(offsets), m3(rot), v3(trans), a(valid), m3(u), v3(s), m3(v), v3(xm),
             v3(ym), a(wsum)],
            device, block_dim=lanes,
        )
        ctx.save_for_backward(src, ref, weights, offsets, rot, u, s, v, xm, ym, wsum)
        ctx.mark_non_differentiable(valid)
        return rot, trans, valid

    @staticmethod
    @once_differentiable  # the backward launches Warp kernels: no graph for a second derivative
    def backward(ctx, grad_rot, grad_trans, _grad_valid):
        src, ref, weights, offsets, rot, u, s, v, xm, ym, wsum = ctx.saved_tensors
        c = rot.shape[0]
        grad_rot = torch.zeros_like(rot) if grad_rot is None else grad_rot.contiguous()
        grad_trans = torch.zeros_like(xm) if grad_trans is None else grad_trans.contiguous()
        g_src = torch.empty_like(src)
        g_ref = torch.empty_like(ref)
        g_w = torch.empty_like(weights)
        eps = (wp.float64 if src.dtype == torch.float64 else wp.float32)(BACKWARD_EPS[src.dtype])
        lanes = lanes_for(src.device, 64)
        runtime.launch(
            k.procrustes_backward, (c, lanes),
            [v3(src), v3(ref), a(weights), a(offsets), m3(rot), m3(u), v3(s), m3(v), v3(xm), v3(ym), a(wsum),
             m3(grad_rot), v3(grad_trans), eps, v3(g_src), v3(g_ref), a(g_w)],
            src.device, block_dim=lanes,
        )
        return g_src, g_ref, g_w, None


def weighted_procrustes(src: torch.Tensor, ref: torch.Tensor, weights: torch.Tensor, lengths: torch.Tensor):
    """Warp implementation of :func:`miretr_fast.ops.weighted_procrustes` on segments (validated inputs).

    src, ref: (P, 3); weights: (P,); lengths: (C,) int64 summing to P. Returns R (C, 3, 3), t (C, 3), valid (C,).
    """
    if lengths.numel() == 0:
        return src.new_zeros((0, 3, 3)), src.new_zeros((0, 3)), torch.zeros(0, dtype=torch.bool, device=src.device)
    if LEGACY:
        return LegacyWeightedProcrustesFunction.apply(src.contiguous(), ref.contiguous(), weights.contiguous(),
                                                      lengths)
    return WeightedProcrustesFunction.apply(src.contiguous(), ref.contiguous(), weights.contiguous(), lengths, 0,
                                            lengths.numel(), False)


def weighted_procrustes_unchecked(src, ref, weights, lengths, stride: int = 0):
    """Fast path of :func:`miretr_fast.ops.weighted_procrustes`: only shapes/dtypes/devices were checked on the
    host; the data checks (finite, weights >= 0, lengths >= 0 summing to P) run fused in the kernel and are read
    back with one device-to-host copy. ``lengths`` (C,) int64 on the device, or None with ``stride`` = P per
    candidate (padded form, src (C * stride, 3))."""
    c = lengths.numel() if lengths is not None else (src.shape[0] // stride if stride > 0 else 0)
    if LEGACY:
        if lengths is None:
            lengths = torch.full((c,), stride, dtype=torch.int64, device=src.device)
        check_correspondences(src, ref, weights, lengths, 0)
        return weighted_procrustes(src, ref, weights, lengths)
    if c == 0:
        check_correspondences(src, ref, weights, lengths, stride)
        return src.new_zeros((0, 3, 3)), src.new_zeros((0, 3)), torch.zeros(0, dtype=torch.bool, device=src.device)
    return WeightedProcrustesFunction.apply(src.contiguous(), ref.contiguous(), weights.contiguous(), lengths,
                                            stride, c, True)


# the public op may hand the data checks to this backend (see miretr_fast.ops.procrustes)
weighted_procrustes.unchecked = weighted_procrustes_unchecked
