"""``kpconv`` on Warp: a fused aggregation kernel, cuBLAS matmuls, and a sort-based deterministic backward,
all processed in chunks of queries so that no (M, K, C_in) tensor ever exists.

Inputs are validated by :func:`miretr_fast.ops.kpconv`. All buffers are torch tensors viewed by Warp without
copies, and all work runs on torch's current stream; there is no host synchronisation.

Chunking: queries are split into ``n = ceil(M * K * C_in * itemsize / budget)`` equal contiguous chunks, the
budget being ``CHUNK_BYTES`` on the CPU (4 MiB, cache-sized) and ``CUDA_CHUNK_BYTES`` on CUDA (32 MiB: a
stage-0 layer of the bin model takes 2-3 chunks instead of 11-21; every chunk costs a launch, a matmul and a few
tensor ops, and at MIRETR's sizes the GPU waits on those, while the buffer costs at most 32 MiB per layer
until its backward). Both are module-level knobs. One (rows, K, C_in) buffer is allocated per call and
reused by every chunk.

Forward, per chunk: ``agg = scale * sum_j h * f_j`` (kernel ``aggregate``) into the buffer, then
``out[chunk] = agg.view(rows, K * C_in) @ weights.view(K * C_in, C_out)`` written in place. Saved for the
backward: the inputs, the (M,) neighbour scale and the chunk buffer (<= the budget), which still holds
the last chunk's aggregate; influences are always recomputed from coordinates.

Backward: the transposed neighbour list (per support, the queries naming it, ascending) comes from a stable
int32 radix sort of (support, query) pairs with per-support offsets from ``searchsorted``. Then, per chunk
in a fixed order (last chunk first): recompute ``agg`` into the buffer (not for the last chunk, whose
aggregate is still there, unless a previous backward of the same graph overwrote it),
``d weights += agg^T @ d out[chunk]`` (in-place addmm), overwrite the buffer with
``d agg = d out[chunk] @ weights^T``, and let ``scatter_features_grad`` add the
chunk's contribution to ``d features`` (each support thread binary-searches its segment for the chunk's
queries). Every gradient element is summed by one thread per launch in a fixed order: deterministic, no
float atomics. Chunked and unchunked results agree to rounding (sums are grouped differently).

Peak memory of forward + backward above what exists before the call (float32, n_e = M * H slots):
``out`` 4 M C_out + ``scale`` 4 M + ``d features`` 4 S C_in + ``d weights`` 4 K C_in C_out (the floor:
output and gradients) plus the chunk buffer (<= the budget, from the forward to the end of the backward)
plus the larger of the sort phase (keys and values, double-buffered: 16 n_e) and the chunk phase (sorted
queries 8 n_e, offsets 8 (S + 1)). Warp's radix sort also takes a small cub scratch buffer outside torch.
At the bench shapes this gives (MiB, fwd+bwd; floor; torch reference measured on an H100):
stage 0 1->64: 28.5 (floor 7.9, ref 506); stage 0 32->32: 30.5 (7.8, ref 636); stage 1 64->64: 12.5
(4.3, ref 227); stage 2 128->128: 7.4 (3.0, ref 91); stage 3 256->256: 8.6 (4.8, ref 40.3). The sort
dominates stage 0 (18.4 MiB), ``d weights`` stage 3. These numbers come from tracking torch allocations on
CPU; the same tracker reproduces the reference's H100 figures to 1 MiB. The previous design kept the whole
(M, K, C_in) aggregate for the backward and materialised (M, K, C_in) ``d agg`` plus an int64 sort.

``max_pool`` is :mod:`bindings.max_pool` (on CUDA a one-launch forward that keeps the argmax and a
deterministic backward over the same transposed neighbour list; the reference on the CPU).
``nearest_upsample`` is a pure gather for which torch is already bandwidth-bound; this backend runs the
reference implementation for it.
"""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable
import warp as wp

from miretr_fast.kernels import kpconv as k
from miretr_fast.reference.kpconv import nearest_upsample  # noqa: F401  (re-exported, see above)
from . import runtime
from .batching import sort_pairs
from .kpconv_blas import KPConvBlasFunction
from .max_pool import max_pool  # noqa: F401  (re-exported, see above)

#: Size in bytes of the per-chunk (rows, K, C_in) buffer the queries are processed in (see module docstring):
#: on the CPU, and on CUDA.
CHUNK_BYTES = 4 << 20
CUDA_CHUNK_BYTES = 32 << 20


def _scalar(x: float, dtype: torch.dtype):
    return wp.float64(x) if dtype == torch.float64 else wp.float32(x)


def _blocks(channels: int) -> int:
    return (channels + k.CHANNEL_BLOCK - 1) // k.CHANNEL_BLOCK


def _chunk_rows(m: int, kk: int, c: int, dtype: torch.dtype, device: torch.device | None = None) -> int:
    """Rows per chunk: ``m`` split evenly into the fewest chunks whose buffer fits the device's budget
    (``CUDA_CHUNK_BYTES`` on CUDA, else ``CHUNK_BYTES``)."""
    if m == 0:
        return 0
    budget = CUDA_CHUNK_BYTES if device is not None and device.type == "cuda" else CHUNK_BYTES
    total = m * kk * c * dtype.itemsize
    chunks = min(m, max(1, -(-total // max(1, int(budget)))))
    return -(-m // chunks)


def _chunks(m: int, rows: int):
    for q0 in range(0, m, max(rows, 1)):
        yield q0, min(m, q0 + rows)


def _neighbor_scale(neighbor_idx: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """(M,) 1 / max(1, number of valid neighbours whose feature row sums to > 0)."""
    m, s = neighbor_idx.shape[0], features.shape[0]
    positive = (features.sum(dim=1) > 0).to(torch.uint8)
    scale = torch.empty(m, dtype=features.dtype, device=features.device)
    runtime.launch(
        k.neighbor_scale, m,
        [neighbor_idx, positive, s, scale],
        features.device,
    )
    return scale


class _Geometry:
    """The typed coordinate views and scalars every kernel launch of one call shares."""

    def __init__(self, q_points, s_points, neighbor_idx, kernel_points, sigma, dtype):
        vec = runtime.vec3_dtype(dtype)
        self.q = runtime.typed(q_points, vec)
        self.s = runtime.typed(s_points, vec)
        self.kp = runtime.typed(kernel_points, vec)
        self.idx = neighbor_idx
        self.inv_sigma = _scalar(1.0 / sigma, dtype)


def _aggregate_chunk(geo: _Geometry, features, scale, q0: int, q1: int, buf) -> None:
    """buf[:q1 - q0] (rows, K, C_in) <- the aggregate of queries ``q0 .. q1``."""
    kk, c = buf.shape[1], buf.shape[2]
    runtime.launch(
        k.aggregate, (q1 - q0, kk, _blocks(c)),
        [geo.q, geo.s, geo.idx, features, geo.kp, geo.inv_sigma, scale, q0, buf],
        features.device,
    )


def _transpose_neighbors(neighbor_idx: torch.Tensor, num_supports: int):
    """(S + 1) int64 offsets and (>= M * H) int32 query indices grouped by support, ascending within a group.

    A stable radix sort of the (support, query) pairs of all slots (padding key S sorts last); the keys'
    double buffer is dropped before returning, the values' (8 bytes per slot) is kept.
    """
    m, h = neighbor_idx.shape
    n = m * h
    device = neighbor_idx.device
    keys = torch.empty(2 * n, dtype=torch.int32, device=device)
    queries = torch.empty(2 * n, dtype=torch.int32, device=device)
    runtime.launch(k.transpose_entries, (m, h), [neighbor_idx, keys, queries], device)
    if n:
        sort_pairs(keys, queries, n, max(1, int(num_supports)))
    bounds = torch.arange(num_supports + 1, dtype=torch.int32, device=device)
    offsets = torch.searchsorted(keys[:n], bounds)
    return offsets, queries


class KPConvFunction(torch.autograd.Function):
    """Autograd wrapper: gradients for ``features`` and ``weights``; none for coordinates or ``sigma``."""

    @staticmethod
    def forward(ctx, q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma: float):
        # autograd.Function.forward runs without grad recording: no detach needed
        kk, c_in, c_out = weights.shape
        m = q_points.shape[0]
        scale = _neighbor_scale(neighbor_idx, features)
        geo = _Geometry(q_points, s_points, neighbor_idx, kernel_points, sigma, features.dtype)
        w2 = weights.reshape(kk * c_in, c_out)
        out = torch.empty((m, c_out), dtype=features.dtype, device=features.device)
        rows = _chunk_rows(m, kk, c_in, features.dtype, features.device)
        buf = torch.empty((rows, kk, c_in), dtype=features.dtype, device=features.device)
        for q0, q1 in _chunks(m, rows):
            _aggregate_chunk(geo, features, scale, q0, q1, buf)
            torch.mm(buf[: q1 - q0].view(q1 - q0, kk * c_in), w2, out=out[q0:q1])
        ctx.sigma = sigma
        # scratch owned by this node, not a saved tensor (the backward overwrites it, which would trip the
        # version check); it holds the last chunk's aggregate until a backward overwrites it
        ctx.buf = buf
        ctx.last_chunk_in_buffer = True
        ctx.save_for_backward(q_points, s_points, neighbor_idx, features, kernel_points, weights, scale)
        return out

    @staticmethod
    @once_differentiable  # the backward launches Warp kernels: no graph for a second derivative
    def backward(ctx, grad_out):
        q_points, s_points, neighbor_idx, features, kernel_points, weights, scale = ctx.saved_tensors
        buf = ctx.buf
        kk, c_in, c_out = weights.shape
        m, s = q_points.shape[0], s_points.shape[0]
        grad_out = grad_out.contiguous()
        feats = features.detach()
        dtype, device = feats.dtype, feats.device
        need_f, need_w = ctx.needs_input_grad[3], ctx.needs_input_grad[5]
        geo = _Geometry(q_points, s_points, neighbor_idx, kernel_points, ctx.sigma, dtype)
        w2 = weights.detach().reshape(kk * c_in, c_out)
        grad_features = grad_weights = None
        if need_f:
            grad_features = torch.zeros((s, c_in), dtype=dtype, device=device)
            offsets, queries = _transpose_neighbors(neighbor_idx, s)  # before the chunk buffer: lower peak
        if need_w:
            grad_weights = torch.zeros((kk, c_in, c_out), dtype=dtype, device=device)
            gw2 = grad_weights.view(kk * c_in, c_out)
        rows = buf.shape[0]
        # last chunk first: its aggregate is still in the forward's buffer (unless a backward already ran)
        reuse = ctx.last_chunk_in_buffer
        ctx.last_chunk_in_buffer = False
        for q0, q1 in reversed(list(_chunks(m, rows))):
            flat = buf[: q1 - q0].view(q1 - q0, kk * c_in)
            g = grad_out[q0:q1]
            if need_w:
                if not reuse:
                    _aggregate_chunk(geo, feats, scale, q0, q1, buf)
                gw2.addmm_(flat.t(), g)
            reuse = False
            if need_f:
                torch.mm(g, w2.t(), out=flat)
                runtime.launch(
                    k.scatter_features_grad, (s, _blocks(c_in)),
                    [geo.q, geo.s, offsets, queries, q0, q1, geo.kp, geo.inv_sigma, scale, buf, grad_features],
                    device,
                )
        return None, None, None, grad_features, None, grad_weights, None


#: CPU tensors take the chunked BLAS form of :mod:`bindings.kpconv_blas` (vectorised, all cores) instead of the
#: one-thread Warp kernels; False runs the kernels on the CPU too.
CPU_BLAS = True


def kpconv(q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma: float):
    """Warp implementation of :func:`miretr_fast.ops.kpconv` (validated inputs)."""
    fn = KPConvBlasFunction if CPU_BLAS and features.device.type == "cpu" else KPConvFunction
    return fn.apply(
        q_points.detach().contiguous(), s_points.detach().contiguous(), neighbor_idx.contiguous(),
        features.contiguous(), kernel_points.detach().contiguous(), weights.contiguous(), sigma,
    )
