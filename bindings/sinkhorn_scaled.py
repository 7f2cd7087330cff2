"""``log_sinkhorn`` for CPU tensors in the scaling domain: batched matrix-vector products instead of log-sum-exps.

Warp runs a CPU launch on one thread, and the log-domain kernels evaluate an ``exp`` for every entry of every
half-step: a training-size problem (128 x 257 x 257, 100 iterations) took 7.3 s forward and 15 s backward on a
2-core Xeon, 70 % of a training step and most of an ``evaluate`` scene. The same iterations in the scaling
form need one ``exp`` per entry per call; each half-step is then a batched matrix-vector product that torch's
BLAS runs vectorised on all cores.

With per-row and per-column shifts ``r_i = max_j Z_ij`` and ``c_j = max_i (Z_ij - r_i)`` (over the entries
taking part), ``K = exp(Z - r - c)`` lies in ``[exp(-R), 1]`` with ``R`` the matrix's range of valid scores, and
the duals become scalings ``U_t = exp(u_t + r)``, ``V_t = exp(v_t + c)``:

    U_t = mu / (K V_{t-1}),    V_t = nu / (K^T U_t),    V_0 = exp(c),
    out = Z + log U_T - r + log V_T - c + log(m + n)

which is the log-domain recursion of :func:`miretr_fast.reference.sinkhorn.log_sinkhorn` rewritten exactly (same
masks, marginals and stand-ins for matrices without valid rows or columns). Everything is computed in float64,
where the scalings stay far from overflow while ``R <= MAX_RANGE``; a problem with a larger range goes to the
log-domain Warp kernels (:func:`applicable`).

Backward (the unrolled iterations, as the reference's autograd): with ``P_t = K U_t V_{t-1}^T / mu`` and
``Q_t = K U_t V_t^T / nu`` the transport matrices of the two half-steps, from t = T down to 1

    g_u += -U_t * (K (V_t g_v / nu)),    g_v <- -V_{t-1} * (K^T (U_t g_u / mu)),    g_u <- 0

and ``d Z = G - K * sum_t (U_t (V_t g_v,t / nu)^T + (U_t g_u,t / mu) V_{t-1}^T)``: the sum of rank-one terms is one
(M+1, 2T) x (2T, N+1) matrix product per matrix. The forward stores the scalings of every iteration
(``T (M + N + 3)`` float64 values per matrix); ``K`` is rebuilt from the scores in the backward instead of kept.
"""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from miretr_fast.reference.sinkhorn import FILL, dustbin_scores, marginals

#: Largest range (max - min) of a matrix's valid scores, dustbin included, that the scaling form takes:
#: ``K >= exp(-80)`` and the scalings of the first iterations stay below ~exp(2 * 80 + log sizes) in float64.
MAX_RANGE = 80.0


def applicable(scores: torch.Tensor, alpha: torch.Tensor, row_mask: torch.Tensor, col_mask: torch.Tensor) -> bool:
    """Whether every matrix with valid rows and columns has a valid-score range of at most :data:`MAX_RANGE`
    (one host read: this path is for CPU tensors)."""
    b, m, n = scores.shape
    if b == 0 or m == 0 or n == 0:
        return True
    valid = row_mask[:, :, None] & col_mask[:, None, :]
    lo = torch.where(valid, scores, torch.inf).amin((1, 2))
    hi = torch.where(valid, scores, -torch.inf).amax((1, 2))
    has = valid.flatten(1).any(1)
    a = alpha.detach().to(scores.dtype)
    rng = torch.maximum(hi, a) - torch.minimum(lo, a)
    return (~has | (rng <= MAX_RANGE)).all().tolist()  # tolist: a plain read, no dispatched op


class _Problem:
    """The float64 kernel, shifts and marginals of one call. ``K`` and its transpose are (B, M+1, N+1) and
    (B, N+1, M+1) contiguous (a vector-matrix product reads rows: the faster BLAS path for both half-steps)."""

    def __init__(self, scores: torch.Tensor, alpha: torch.Tensor, row_mask: torch.Tensor, col_mask: torch.Tensor):
        z = dustbin_scores(scores.detach().double(), alpha.detach().double())
        vr, vc, ok, log_mu, log_nu, log_total = marginals(row_mask, col_mask, torch.float64)
        # rows/columns in the iteration: the valid ones, or all of a matrix that has none (stand-in values,
        # overwritten by FILL); such a matrix iterates on zeros, so its scalings stay finite whatever its scores
        rows = vr | ~ok[:, None]
        cols = vc | ~ok[:, None]
        z = torch.where(ok[:, None, None], z, 0.0)
        part = rows[:, :, None] & cols[:, None, :]
        zm = torch.where(part, z, -torch.inf)
        r = torch.where(rows, zm.amax(2), 0.0)
        c = torch.where(cols, (zm - r[:, :, None]).amax(1), 0.0)
        self.K = torch.exp(zm - r[:, :, None] - c[:, None, :])  # 0 outside the entries taking part
        self.KT = self.K.transpose(1, 2).contiguous()
        self.z, self.r, self.c = z, r, c
        self.rows, self.cols, self.valid_out = rows, cols, vr[:, :, None] & vc[:, None, :]
        self.mu = torch.where(rows, torch.exp(log_mu), 0.0)
        self.nu = torch.where(cols, torch.exp(log_nu), 0.0)
        self.inv_mu = torch.where(rows, 1.0 / torch.where(rows, self.mu, 1.0), 0.0)
        self.inv_nu = torch.where(cols, 1.0 / torch.where(cols, self.nu, 1.0), 0.0)
        # added to the denominators of rows/columns outside the iteration, whose products are 0 and whose
        # marginals are 0: their scalings come out 0 without a select per half-step
        self.row_pad = (~rows).double()
        self.col_pad = (~cols).double()
        self.log_total = log_total

    def k_times(self, v: torch.Tensor) -> torch.Tensor:
        """(B, N+1) -> (B, M+1): K v."""
        return torch.bmm(v.unsqueeze(1), self.KT).squeeze(1)

    def kt_times(self, u: torch.Tensor) -> torch.Tensor:
        """(B, M+1) -> (B, N+1): K^T u."""
        return torch.bmm(u.unsqueeze(1), self.K).squeeze(1)

    def row_update(self, v: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """U = mu / (K v), 0 outside the iteration; written to ``out`` when given."""
        return torch.div(self.mu, self.k_times(v).add_(self.row_pad), out=out)

    def col_update(self, u: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """V = nu / (K^T u), 0 outside the iteration."""
        return torch.div(self.nu, self.kt_times(u).add_(self.col_pad), out=out)


def forward(scores, alpha, num_iters: int, row_mask, col_mask, store: bool):
    """(out (B, M+1, N+1) in the scores' dtype, per-iteration scalings U (B, T, M+1) and V (B, T+1, N+1) in
    float64, or None without ``store``)."""
    p = _Problem(scores, alpha, row_mask, col_mask)
    b, m1, n1 = p.K.shape
    v = torch.where(p.cols, torch.exp(p.c), 0.0)
    if store:
        us = torch.empty((b, num_iters, m1), dtype=torch.float64)
        vs = torch.empty((b, num_iters + 1, n1), dtype=torch.float64)
        vs[:, 0] = v
    for t in range(num_iters):
        u = p.row_update(v, us[:, t] if store else None)
        v = p.col_update(u, vs[:, t + 1] if store else None)
    # log of the valid rows/columns only (the others hold 0 scalings and are FILL in the output)
    log_u = torch.log(torch.where(p.rows, u, 1.0)) - p.r
    log_v = torch.log(torch.where(p.cols, v, 1.0)) - p.c
    out = p.z + log_u[:, :, None] + log_v[:, None, :] + p.log_total[:, None, None]
    out = torch.where(p.valid_out, out, FILL).to(scores.dtype)
    return out, (us, vs) if store else None


def backward(scores, alpha, num_iters: int, row_mask, col_mask, us, vs, grad_out):
    """(grad_scores (B, M, N), grad_alpha 0-d), both in the scores' dtype."""
    p = _Problem(scores, alpha, row_mask, col_mask)
    b, m1, n1 = p.K.shape
    g = torch.where(p.valid_out, grad_out.double(), 0.0)
    gu_out, gv = g.sum(2), g.sum(1)  # the output's direct dependence on u_T and v_T
    # rank-one factors of d Z: (U_t, V_t g_v / nu) in the even slots, (U_t g_u / mu, V_{t-1}) in the odd ones
    left = torch.empty((b, 2 * num_iters, m1), dtype=torch.float64)
    right = torch.empty((b, 2 * num_iters, n1), dtype=torch.float64)
    left[:, 0::2] = us
    right[:, 1::2] = vs[:, :num_iters]
    for t in range(num_iters - 1, -1, -1):  # iteration t + 1 of the forward: u = us[:, t], v = vs[:, t + 1]
        u = us[:, t]
        col_term = torch.mul(vs[:, t + 1], gv, out=right[:, 2 * t]).mul_(p.inv_nu)
        through_v = p.k_times(col_term).mul_(u)  # what u_t reaches the output through v_t, negated
        gu = gu_out - through_v if t == num_iters - 1 else through_v.neg_()
        row_term = torch.mul(u, gu, out=left[:, 2 * t + 1]).mul_(p.inv_mu)
        gv = p.kt_times(row_term).mul_(vs[:, t]).neg_()
    dz = g - p.K * torch.bmm(left.transpose(1, 2), right)
    dz = torch.where(p.valid_out, dz, 0.0)
    m, n = m1 - 1, n1 - 1
    grad_alpha = dz[:, m, :].sum() + dz[:, :m, n].sum()
    return dz[:, :m, :n].to(scores.dtype), grad_alpha.to(scores.dtype)


class ScaledSinkhornFunction(torch.autograd.Function):
    """Autograd wrapper of the scaling-form iterations; backward through them from the stored scalings."""

    @staticmethod
    def forward(ctx, scores, alpha, num_iters, row_mask, col_mask):
        store = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        out, scalings = forward(scores, alpha, num_iters, row_mask, col_mask, store)
        if store:
            ctx.save_for_backward(scores, alpha, row_mask, col_mask, *scalings)
        ctx.num_iters = num_iters
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        scores, alpha, row_mask, col_mask, us, vs = ctx.saved_tensors
        grad_scores, grad_alpha = backward(scores, alpha, ctx.num_iters, row_mask, col_mask, us, vs, grad_out)
        return (grad_scores if ctx.needs_input_grad[0] else None,
                grad_alpha.reshape(alpha.shape) if ctx.needs_input_grad[1] else None,
                None, None, None)


def log_sinkhorn(scores, alpha, num_iters: int, row_mask, col_mask) -> torch.Tensor:
    """:func:`miretr_fast.ops.log_sinkhorn` on CPU tensors (validated inputs; see :func:`applicable`)."""
    return ScaledSinkhornFunction.apply(scores, alpha, num_iters, row_mask, col_mask)
