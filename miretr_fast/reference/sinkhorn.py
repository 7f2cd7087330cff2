"""Reference log-domain Sinkhorn with a dustbin row and column (pure torch; autograd gives its gradient).

This is the oracle the Warp backend must match, forward and backward: its gradient is that of the unrolled
iterations. Padded rows/columns never enter a log-sum-exp: they are excluded with ``torch.where`` so no
``-inf - -inf`` appears and no NaN can reach the gradient. Matrices with no valid row or no valid column are
iterated on safe, finite stand-in marginals and then overwritten by :data:`FILL`, so they cost nothing in
correctness and contribute zero gradient.
"""
from __future__ import annotations

import torch

# Value of padded entries (and of every entry of a matrix without valid rows or columns). Finite, so that
# ``out * 0`` stays 0, and far below any real log-probability; it carries no gradient.
FILL = -1.0e12


def dustbin_scores(scores: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """(B, M, N) scores + 0-d alpha -> (B, M+1, N+1) with an appended dustbin row and column of alpha."""
    b, m, n = scores.shape
    a = alpha.to(scores.dtype)
    top = torch.cat([scores, a.expand(b, m, 1)], dim=2)
    return torch.cat([top, a.expand(b, 1, n + 1)], dim=1)


def marginals(row_mask: torch.Tensor, col_mask: torch.Tensor, dtype: torch.dtype):
    """Validity and log marginals of the (M+1, N+1) problems.

    Returns ``(valid_rows (B, M+1) bool, valid_cols (B, N+1) bool, ok (B,) bool, log_mu (B, M+1),
    log_nu (B, N+1), log_total (B,))``. ``ok`` marks matrices with at least one valid row and one valid
    column; where it is False all rows/columns are invalid and the marginals are a finite stand-in (0).
    """
    b = row_mask.shape[0]
    ones = torch.ones((b, 1), dtype=torch.bool, device=row_mask.device)
    m = row_mask.sum(1).to(dtype)
    n = col_mask.sum(1).to(dtype)
    ok = (m > 0) & (n > 0)
    vr = torch.cat([row_mask, ones], 1) & ok[:, None]
    vc = torch.cat([col_mask, ones], 1) & ok[:, None]
    log_total = torch.log(torch.where(ok, m + n, torch.ones_like(m)))
    one = torch.ones_like(m)
    mu = torch.cat([(-log_total)[:, None].expand(-1, row_mask.shape[1]),
                    (torch.log(torch.where(ok, n, one)) - log_total)[:, None]], 1)
    nu = torch.cat([(-log_total)[:, None].expand(-1, col_mask.shape[1]),
                    (torch.log(torch.where(ok, m, one)) - log_total)[:, None]], 1)
    return vr, vc, ok, torch.where(vr, mu, 0.0), torch.where(vc, nu, 0.0), log_total


def log_sinkhorn(scores: torch.Tensor, alpha: torch.Tensor, num_iters: int, row_mask: torch.Tensor,
                 col_mask: torch.Tensor) -> torch.Tensor:
    """See :func:`miretr_fast.ops.log_sinkhorn` (validated inputs: masks given, alpha a 0-d tensor)."""
    z = dustbin_scores(scores, alpha)
    vr, vc, ok, log_mu, log_nu, log_total = marginals(row_mask, col_mask, scores.dtype)
    # Rows/columns that take part in the iteration: the valid ones, or all of them for a matrix that has
    # none (finite stand-in values, overwritten at the end).
    cr = vr | ~ok[:, None]
    cc = vc | ~ok[:, None]
    neg = torch.tensor(float("-inf"), dtype=z.dtype, device=z.device)
    u = z.new_zeros(z.shape[:2])
    v = z.new_zeros((z.shape[0], z.shape[2]))
    for _ in range(num_iters):
        u = torch.where(cr, log_mu - torch.logsumexp(torch.where(cc[:, None, :], z + v[:, None, :], neg), 2), 0.0)
        v = torch.where(cc, log_nu - torch.logsumexp(torch.where(cr[:, :, None], z + u[:, :, None], neg), 1), 0.0)
    out = z + u[:, :, None] + v[:, None, :] + log_total[:, None, None]
    return torch.where(vr[:, :, None] & vc[:, None, :], out, torch.full_like(out, FILL))
