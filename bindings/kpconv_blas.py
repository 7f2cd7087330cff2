"""``kpconv`` for CPU tensors as chunked dense linear algebra that torch runs vectorised on all cores.

Warp runs a CPU launch on one thread with scalar code: the fused ``aggregate`` kernel took 1.3 s for a stage-0
layer of the bin model (31.7k queries, 38 neighbours, 15 kernel points, 32 -> 32 channels) on a 2-core EPYC,
and its backward 1.4 s more. The same sums as batched matrix products, per chunk of queries:

    h    = max(0, 1 - |s[idx] - q - kp| / sigma)             (rows, H, K) influences
    f    = features[idx]                                      (rows, H, C_in) gathered rows, 0 for padding
    agg  = scale * h^T f                                      (rows, K, C_in)   one bmm
    out  = agg.view(rows, K C_in) @ weights.view(K C_in, C_out)

Backward, per chunk with ``h`` and ``f`` recomputed: ``d weights += agg^T d out``; ``d agg = scale * d out @
weights^T``; ``d f = h d agg`` (bmm), added to ``d features`` rows with ``index_add_`` (sequential on the CPU:
deterministic). Chunks hold at most ``CHUNK_BYTES`` of the largest per-query temporary (the (H, K) influences, the (H, 3) offsets or the
(H, C_in) gathered features), so no (M, H, K) tensor exists.

Same math as :func:`miretr_fast.reference.kpconv.kpconv` and the Warp kernels (influences from exact
differences, the positive-row neighbour count); sums are grouped differently, so results agree to rounding.
"""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from miretr_fast.reference.kpconv import neighbor_count

#: Bytes of the largest per-chunk temporary.
CHUNK_BYTES = 8 << 20


def _rows_per_chunk(m: int, h: int, k: int, c_in: int, itemsize: int) -> int:
    per_query = max(1, h * max(k, 3, c_in) * itemsize)
    return max(1, min(m, CHUNK_BYTES // per_query))


def _chunks(m: int, rows: int):
    for q0 in range(0, m, rows):
        yield q0, min(m, q0 + rows)


class _Layer:
    """Padded supports and features, the neighbour scale and the flattened weights of one call."""

    def __init__(self, q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma):
        k, c_in, c_out = weights.shape
        self.q, self.idx, self.kp, self.sigma = q_points, neighbor_idx, kernel_points, sigma
        zero = features.new_zeros((1, c_in))
        # index S (padding) reads a zero feature row and an arbitrary finite support point
        self.s = torch.cat([s_points, s_points.new_zeros((1, 3))])
        self.f = torch.cat([features, zero])
        self.scale = 1.0 / neighbor_count(features, neighbor_idx).to(features.dtype)
        self.w2 = weights.reshape(k * c_in, c_out)
        m, h = neighbor_idx.shape
        self.rows = _rows_per_chunk(m, h, k, c_in, features.element_size())
        self.shape = (m, h, k, c_in, c_out)

    def influence(self, q0: int, q1: int) -> torch.Tensor:
        """(rows, H, K) influences of the chunk's queries."""
        idx = self.idx[q0:q1]
        rel = self.s[idx] - self.q[q0:q1, None, :]  # (rows, H, 3), s - q first: exact for nearby points
        # cdist without the matrix-product expansion: |rel - kp| from exact differences, one fused pass
        dist = torch.cdist(rel, self.kp.expand(q1 - q0, -1, -1), compute_mode="donot_use_mm_for_euclid_dist")
        return dist.mul_(-1.0 / self.sigma).add_(1.0).clamp_(min=0.0)

    def gathered(self, q0: int, q1: int) -> torch.Tensor:
        """(rows, H, C_in) feature rows of the chunk's neighbours (zeros for padding)."""
        idx = self.idx[q0:q1]
        return torch.index_select(self.f, 0, idx.reshape(-1)).view(idx.shape[0], idx.shape[1], self.f.shape[1])

    def aggregate(self, q0: int, q1: int, infl: torch.Tensor) -> torch.Tensor:
        """(rows, K, C_in) scaled aggregate."""
        agg = torch.bmm(infl.transpose(1, 2), self.gathered(q0, q1))
        return agg.mul_(self.scale[q0:q1, None, None])


class KPConvBlasFunction(torch.autograd.Function):
    """Autograd wrapper: gradients for ``features`` and ``weights``; none for coordinates or ``sigma``."""

    @staticmethod
    def forward(ctx, q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma: float):
        layer = _Layer(q_points, s_points, neighbor_idx, features, kernel_points, weights, sigma)
        m, h, k, c_in, c_out = layer.shape
        out = features.new_empty((m, c_out))
        for q0, q1 in _chunks(m, layer.rows):
            agg = layer.aggregate(q0, q1, layer.influence(q0, q1))
            torch.mm(agg.view(q1 - q0, k * c_in), layer.w2, out=out[q0:q1])
        ctx.sigma = sigma
        ctx.save_for_backward(q_points, s_points, neighbor_idx, features, kernel_points, weights)
        return out

    @staticmethod
    @once_differentiable  # the backward's torch ops use detached inputs: no second derivative through them
    def backward(ctx, grad_out):
        q_points, s_points, neighbor_idx, features, kernel_points, weights = ctx.saved_tensors
        layer = _Layer(q_points, s_points, neighbor_idx, features.detach(), kernel_points, weights.detach(),
                       ctx.sigma)
        m, h, k, c_in, c_out = layer.shape
        need_f, need_w = ctx.needs_input_grad[3], ctx.needs_input_grad[5]
        grad_out = grad_out.contiguous()
        grad_f = features.new_zeros((features.shape[0] + 1, c_in)) if need_f else None
        grad_w2 = weights.new_zeros((k * c_in, c_out)) if need_w else None
        for q0, q1 in _chunks(m, layer.rows):
            g = grad_out[q0:q1]
            infl = layer.influence(q0, q1)
            if need_w:
                grad_w2.addmm_(layer.aggregate(q0, q1, infl).view(q1 - q0, k * c_in).t(), g)
            if need_f:
                d_agg = torch.mm(g, layer.w2.t()).view(q1 - q0, k, c_in).mul_(layer.scale[q0:q1, None, None])
                d_rows = torch.bmm(infl, d_agg)  # (rows, H, C_in)
                grad_f.index_add_(0, neighbor_idx[q0:q1].reshape(-1), d_rows.view(-1, c_in))
        grad_features = grad_f[:-1] if need_f else None
        grad_weights = grad_w2.view(k, c_in, c_out) if need_w else None
        return None, None, None, grad_features, None, grad_weights, None
