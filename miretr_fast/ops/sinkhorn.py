"""Public ``log_sinkhorn``: validation and backend dispatch."""
from __future__ import annotations

from numbers import Real

import torch

from . import _validate as check
from ._dispatch import dispatch


def _alpha(alpha: object, like: torch.Tensor) -> torch.Tensor:
    """A 0-d tensor of ``like``'s dtype and device; a tensor keeps its autograd graph."""
    if isinstance(alpha, torch.Tensor):
        if alpha.numel() != 1 or alpha.dim() > 1:
            raise ValueError(f"alpha must be a scalar (0-d tensor or float), got shape {tuple(alpha.shape)}")
        if alpha.dtype not in check.FLOAT_DTYPES:
            raise TypeError(f"alpha must be float32 or float64, got {alpha.dtype}")
        if alpha.dtype != like.dtype:
            raise TypeError(f"alpha must have dtype {like.dtype} like scores, got {alpha.dtype}")
        if alpha.device != like.device:
            raise ValueError(f"alpha is on {alpha.device} but scores are on {like.device}")
        if check.values_checked() and not bool(torch.isfinite(alpha).all()):
            raise ValueError("alpha must be finite")
        return alpha.reshape(())
    if isinstance(alpha, bool) or not isinstance(alpha, Real):
        raise TypeError(f"alpha must be a float or a 0-d tensor, got {type(alpha).__name__}")
    if not torch.isfinite(torch.tensor(float(alpha))):
        raise ValueError(f"alpha must be finite, got {alpha}")
    return torch.tensor(float(alpha), dtype=like.dtype, device=like.device)


def log_sinkhorn(
    scores: torch.Tensor,
    alpha: float | torch.Tensor,
    num_iters: int,
    row_mask: torch.Tensor | None = None,
    col_mask: torch.Tensor | None = None,
    *,
    backend: str | None = None,
) -> torch.Tensor:
    """SuperGlue-style log-domain optimal transport with a learnable dustbin (MIRETR's point matching).

    Per matrix with ``m`` valid rows and ``n`` valid columns: Z = scores with an appended dustbin row and
    column of value ``alpha``; log marginals mu = -log(m+n) per valid row and log(n) - log(m+n) for the
    dustbin row, nu likewise with m; u = v = 0, then ``num_iters`` times u = log mu - LSE_j(Z + v), then
    v = log nu - LSE_i(Z + u) (over valid entries only). Output Z + u + v + log(m+n).

    Args:
        scores: (B, M, N) float32/float64, finite everywhere (padded entries are ignored). Differentiable.
        alpha: dustbin score, a float or a 0-d (or 1-element) tensor of the scores' dtype and device.
            Differentiable when it is a tensor that requires grad (e.g. an ``nn.Parameter``).
        num_iters: number of (u, v) updates, an integer >= 1.
        row_mask: (B, M) bool, True = valid row; None = all valid.
        col_mask: (B, N) bool, True = valid column; None = all valid.
        backend: ``"torch"``, ``"warp"`` or ``None`` (the current default).

    Returns:
        (B, M+1, N+1) log assignment, dtype of ``scores``. Entries in padded rows/columns are -1e12 and get
        no gradient; a matrix with no valid row or no valid column is -1e12 everywhere (never NaN). The
        gradient with respect to ``scores`` and ``alpha`` is that of the unrolled iterations.
    """
    scores = check.float_tensor(scores, "scores", (None, None, None))
    b, m, n = scores.shape
    alpha = _alpha(alpha, scores)
    num_iters = check.positive_int(num_iters, "num_iters")
    masks = []
    for mask, name, size in ((row_mask, "row_mask", m), (col_mask, "col_mask", n)):
        if mask is None:
            mask = torch.ones((b, size), dtype=torch.bool, device=scores.device)
        else:
            mask = check.bool_tensor(mask, name, (b, size))
            check.same_device(scores.device, **{name: mask})
        masks.append(mask)
    impl = dispatch(backend, scores.device, "sinkhorn", "log_sinkhorn")
    return impl(scores, alpha, num_iters, masks[0], masks[1])
